"""Rendering: each body's frame as a triad (x red, y green, z blue) at its place in the tree, the tree's
edges, the leader and (leader-follower) the reference frame ``Q_d``. matplotlib is imported only here,
lazily.

The picture is 2-D: the graph is laid out as the tree it is (:func:`tree_layout`: agent 0 at the top,
children below, no crossing edges) and each triad is the orthographic projection of the body axes
``R_i e_k`` seen from a fixed camera (azimuth -60 deg, elevation 20 deg; inertial z is up on screen),
axes pointing towards the camera drawn thicker. The static part (edges, labels) is drawn once and
each frame only redraws the triads and the title onto a saved background (blitting), so a frame
costs a few milliseconds (the ``record a 40 s episode`` row of ``python -m benchmarks.benchmark``).

Two targets: an off-screen Agg canvas (``rgb_array``) and, for ``human``, a pyplot window, which
needs an interactive matplotlib backend (TkAgg, QtAgg, ...); with a non-interactive one (``agg``,
the default without a display) frames are drawn off-screen and a warning says so once.
"""

from __future__ import annotations

import time
from collections import deque
from typing import TYPE_CHECKING, Any

import gymnasium
import numpy as np
from numpy.typing import NDArray

from .config import SyncConfig
from .rewards import angles_to_reference, edge_angles
from .so3 import rotation_matrix

if TYPE_CHECKING:  # matplotlib is imported lazily
    from matplotlib.typing import LineStyleType

AXIS_COLOURS = ((0.84, 0.15, 0.16, 1.0), (0.17, 0.63, 0.17, 1.0), (0.12, 0.47, 0.71, 1.0))
VIDEO_FPS = 25
"""Frames per second of ``human`` rendering and of ``python -m train.video``: one frame every
:func:`frame_interval` control periods plays at real time."""


def frame_interval(dt: float, fps: float = VIDEO_FPS) -> int:
    """Control periods per frame so that frames at ``fps`` play at real time (4 for dt = 0.01 s, 25 fps)."""
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    return max(1, round(1.0 / (dt * fps)))


def tree_layout(n_agents: int, edges: NDArray | list, root: int = 0) -> NDArray:
    """(N, 2) positions of a tidy tree drawing: ``root`` at the top (y = 0), depth d at y = -d, leaves one
    unit apart in depth-first order, each parent centred over its children, so no two edges cross.

    A graph with cycles is drawn by its breadth-first spanning tree (the other edges are drawn too and
    may cross); further components are placed to the right of the first.
    """
    adj: list[list[int]] = [[] for _ in range(n_agents)]
    for u, v in np.asarray(edges, dtype=np.int64).reshape(-1, 2):
        adj[int(u)].append(int(v))
        adj[int(v)].append(int(u))
    children: list[list[int]] = [[] for _ in range(n_agents)]
    depth = np.zeros(n_agents)
    seen = np.zeros(n_agents, dtype=bool)
    roots = []
    for start in [root] + list(range(n_agents)):
        if seen[start]:
            continue
        roots.append(start)
        seen[start] = True
        queue = deque([start])
        while queue:
            u = queue.popleft()
            for v in sorted(adj[u]):
                if not seen[v]:
                    seen[v] = True
                    depth[v] = depth[u] + 1
                    children[u].append(v)
                    queue.append(v)
    x = np.zeros(n_agents)
    next_leaf = 0.0

    def place(u: int) -> None:  # iterative would be longer; depth <= N is small here
        nonlocal next_leaf
        if not children[u]:
            x[u] = next_leaf
            next_leaf += 1.0
            return
        for v in children[u]:
            place(v)
        x[u] = 0.5 * (x[children[u][0]] + x[children[u][-1]])

    for r in roots:
        place(r)
    return np.stack((x, -depth), axis=-1)


def _camera(azim_deg: float = -60.0, elev_deg: float = 20.0) -> tuple[NDArray, NDArray]:
    """(2, 3) orthographic projection onto the screen and the (3,) unit vector towards the camera."""
    az, el = np.deg2rad(azim_deg), np.deg2rad(elev_deg)
    towards = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    right = np.array([-np.sin(az), np.cos(az), 0.0])
    up = np.cross(towards, right)
    return np.stack((right, up)), towards


def non_interactive_backend() -> str | None:
    """The name of pyplot's backend if it cannot open a window (``agg``, ``pdf`` ...), else None."""
    import matplotlib.pyplot as plt
    from matplotlib.backends import BackendFilter, backend_registry

    name = plt.get_backend().lower()
    return name if name in backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE) else None


class Renderer:
    """Draws frames of one environment copy.

    Args:
        config: the scenario (graph, mode, ``dt``).
        size_px: image size (width, height) in pixels.
        window: open a pyplot window (``render_mode="human"``) instead of an off-screen canvas.
        label: a caption drawn above the picture (e.g. the policy's name).
    """

    def __init__(
        self,
        config: SyncConfig,
        size_px: tuple[int, int] = (480, 480),
        window: bool = False,
        label: str | None = None,
    ):
        from matplotlib.collections import LineCollection
        from matplotlib.patches import Circle, Rectangle

        self.config = config
        self.window = window
        self.frames_drawn = 0
        dpi = 80
        figsize = (size_px[0] / dpi, size_px[1] / dpi)
        if window:
            import matplotlib.pyplot as plt

            self.fig = plt.figure(figsize=figsize, dpi=dpi)  # a new window per environment
            if self.fig.canvas.manager is not None:
                self.fig.canvas.manager.set_window_title(f"QuatSync ({config.n_agents} agents)")
            backend = non_interactive_backend()
            if backend is not None:
                gymnasium.logger.warn(
                    f"render_mode='human' needs an interactive matplotlib backend (TkAgg, QtAgg, ...), but the "
                    f"backend is {backend!r} (no display?); frames are drawn off-screen. Set MPLBACKEND or use "
                    "render_mode='rgb_array'."
                )
            else:
                self.fig.show()
        else:
            # A Figure with its own Agg canvas: no pyplot, so the user's global backend is left alone
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            self.fig = Figure(figsize=figsize, dpi=dpi)
            FigureCanvasAgg(self.fig)
        # the backend's canvas: Agg-based ones (FigureCanvasAgg, TkAgg, QtAgg, ...) have buffer_rgba and, for
        # blitting, copy_from_bbox / restore_region, which matplotlib's FigureCanvasBase does not declare
        self.canvas: Any = self.fig.canvas
        self._blit = hasattr(self.canvas, "copy_from_bbox") and hasattr(self.canvas, "restore_region")
        self._proj, self._towards = _camera()
        graph = config.graph_obj
        self._src, self._dst = graph.src, graph.dst
        self.pos = tree_layout(config.n_agents, graph.edges)
        self.scale = 0.3  # triad arm length; leaves are 1 apart and levels 1 apart
        leader = config.leader_follower

        top = 0.86 if label else 0.92  # the axes' share of the height; title (and label) above
        ax = self.ax = self.fig.add_axes((0.0, 0.0, 1.0, top))
        ax.set_axis_off()
        lo, hi = self.pos.min(axis=0), self.pos.max(axis=0)
        pad = 0.55
        ref_at = np.array([lo[0] - 1.0, 0.0])  # where the reference triad Q_d sits (leader-follower)
        lo = lo - pad - np.array([1.0 if leader else 0.0, 0.0])
        hi = hi + pad
        # equal scale on both axes, the scene centred and filling the frame's longer side
        units_per_px = max((hi[0] - lo[0]) / size_px[0], (hi[1] - lo[1]) / (top * size_px[1]))
        half = 0.5 * units_per_px * np.array([size_px[0], top * size_px[1]])
        mid = 0.5 * (lo + hi)
        ax.set_xlim(mid[0] - half[0], mid[0] + half[0])
        ax.set_ylim(mid[1] - half[1], mid[1] + half[1])
        ax.add_collection(
            LineCollection([self.pos[[int(u), int(v)]] for u, v in graph.edges], colors="0.75", linewidths=1.5)
        )
        for i, (px, py) in enumerate(self.pos):
            ax.text(px + 0.08, py - 0.12, str(i), fontsize=8, color="0.35", ha="left", va="top")
        if leader:
            r = 1.25 * self.scale
            ax.add_patch(Circle(self.pos[0], r, fc=(1.0, 0.84, 0.0, 0.3), ec=(0.8, 0.6, 0.0), lw=1.5))
            ax.text(self.pos[0, 0], self.pos[0, 1] + r, "leader", fontsize=9, ha="center", va="bottom")
            corner = (float(ref_at[0] - r), float(ref_at[1] - r))
            ax.add_patch(Rectangle(corner, 2 * r, 2 * r, fc="none", ec="0.5", lw=1.0, ls=":"))
            ax.text(ref_at[0], ref_at[1] + r, "$Q_d$", fontsize=10, ha="center", va="bottom")
        n_triads = config.n_agents + (1 if leader else 0)
        self._centres = np.concatenate((self.pos, ref_at[None])) if leader else self.pos
        colours = np.tile(np.array(AXIS_COLOURS), (n_triads, 1))
        self._triads = LineCollection(
            np.zeros((3 * n_triads, 2, 2)),  # type: ignore[arg-type]  # (M, 2, 2) arrays are accepted; the stub says Sequence
            colors=colours,
            capstyle="round",
        )
        self._styles: list[LineStyleType] = ["solid" if k < 3 * config.n_agents else "--" for k in range(3 * n_triads)]
        self._triads.set_linestyle(self._styles)
        fontsize = min(10.0, size_px[0] / 48)
        self._title = self.fig.text(
            0.5, 0.5 * (1 + top), "", ha="center", va="center", fontsize=fontsize, family="monospace"
        )
        if label:
            self.fig.text(0.5, 0.965, label, ha="center", va="center", fontsize=1.2 * fontsize, weight="bold")
        self._dynamic = (self._triads, self._title)
        ax.add_collection(self._triads)
        self._background: object | None = None  # the static part, saved by the canvas (blitting)
        if self._blit:
            for a in self._dynamic:
                a.set_animated(True)
            self.canvas.mpl_connect("draw_event", self._on_draw)
        self._last_shown: float | None = None

    def _on_draw(self, event) -> None:
        """A full draw (first frame, window resized or exposed): save the static background."""
        self._background = self.canvas.copy_from_bbox(self.fig.bbox)
        self._draw_dynamic()

    def _draw_dynamic(self) -> None:
        for a in self._dynamic:
            self.fig.draw_artist(a)

    def update(self, quat: NDArray, quat_d: NDArray | None, t: float = 0.0) -> None:
        """Set the triads and the title to the state ``quat`` (N, 4), ``quat_d`` (4,) or None, at time ``t``."""
        rots = rotation_matrix(quat if quat_d is None else np.concatenate((quat, np.asarray(quat_d)[None])))
        axes = np.swapaxes(rots, -1, -2)  # (K, 3 axes, 3 inertial components)
        tips = self._centres[:, None, :] + self.scale * axes @ self._proj.T  # (K, 3, 2)
        segs = np.stack((np.broadcast_to(self._centres[:, None, :], tips.shape), tips), axis=2).reshape(-1, 2, 2)
        self._triads.set_segments(segs)  # type: ignore[arg-type]  # an (M, 2, 2) array, as above
        self._triads.set_linewidth((2.6 + 1.4 * (axes @ self._towards)).reshape(-1))
        text = f"t = {t:6.2f} s"
        if len(self._src):
            text += f"   max edge angle {np.rad2deg(edge_angles(quat, self._src, self._dst).max()):6.2f} deg"
        if quat_d is not None:
            text += f"   max to Q_d {np.rad2deg(angles_to_reference(quat, np.asarray(quat_d)).max()):6.2f} deg"
        self._title.set_text(text)

    def draw(self, quat: NDArray, quat_d: NDArray | None, t: float = 0.0, pace: float | None = None):
        """Draw one frame; returns the (H, W, 3) uint8 image, or None in a window.

        Args:
            pace: in a window, wait until ``pace`` seconds of wall time have passed since the previous
                frame (real-time playback), keeping the window responsive meanwhile.
        """
        self.update(quat, quat_d, t)
        canvas = self.canvas
        if self._blit and self._background is not None:
            canvas.restore_region(self._background)
            self._draw_dynamic()
        else:
            canvas.draw()  # the first frame, or a canvas without blitting: full draw (saves the background)
        self.frames_drawn += 1
        if not self.window:
            return np.asarray(canvas.buffer_rgba())[..., :3].copy()
        if self._blit:
            canvas.blit(self.fig.bbox)
        canvas.flush_events()
        if pace is not None and self._last_shown is not None:
            wait = self._last_shown + pace - time.perf_counter()
            if wait > 0:
                canvas.start_event_loop(wait)
        self._last_shown = time.perf_counter()
        return None

    def image(self) -> NDArray:
        """The canvas as an (H, W, 3) uint8 image (also in a window: what it shows)."""
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        if self.window:
            import matplotlib.pyplot as plt

            plt.close(self.fig)
        self.fig.clear()
