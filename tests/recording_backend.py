"""A matplotlib backend for tests of ``render_mode="human"`` without a display: an Agg canvas behind a
window manager that records what a GUI backend would do (``show``, ``blit``, event processing), so
pyplot treats it as interactive and a test can check that frames really reached the window.

Use with ``matplotlib.pyplot.switch_backend("module://recording_backend")`` (``tests/`` on sys.path).
"""

from __future__ import annotations

from matplotlib.backend_bases import FigureManagerBase, _Backend
from matplotlib.backends.backend_agg import FigureCanvasAgg

EVENTS: list[tuple[str, int]] = []
"""(event, figure number) in order: ``show``, ``blit``, ``flush``."""


class RecordingManager(FigureManagerBase):
    def show(self) -> None:
        EVENTS.append(("show", self.num))


class RecordingCanvas(FigureCanvasAgg):
    manager_class = RecordingManager

    def blit(self, bbox=None) -> None:
        EVENTS.append(("blit", self.manager.num if self.manager else -1))

    def flush_events(self) -> None:
        EVENTS.append(("flush", self.manager.num if self.manager else -1))


@_Backend.export
class _BackendRecording(_Backend):
    FigureCanvas = RecordingCanvas
    FigureManager = RecordingManager

    @staticmethod
    def mainloop() -> None:
        pass
