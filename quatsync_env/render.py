"""``rgb_array`` rendering: each body's frame as a 3-D triad at its graph position, the graph's edges,
and (leader-follower) the reference frame ``Q_d``. matplotlib is imported only here, lazily."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .config import SyncConfig
from .so3 import rotation_matrix

_AXIS_COLOURS = ("tab:red", "tab:green", "tab:blue")


def _layout(n: int) -> NDArray:
    """Agents on a circle in the horizontal plane (deterministic)."""
    if n == 1:
        return np.zeros((1, 3))
    t = 2.0 * np.pi * np.arange(n) / n
    return np.stack((np.cos(t), np.sin(t), np.zeros(n)), axis=-1) * max(1.0, n / 4.0)


class Renderer:
    def __init__(self, config: SyncConfig, size_px: tuple[int, int] = (480, 480)):
        # A Figure with its own Agg canvas: no pyplot, so the user's global backend is left alone
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.config = config
        self.pos = _layout(config.n_agents)
        self.fig = Figure(figsize=(size_px[0] / 80, size_px[1] / 80), dpi=80)
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_subplot(projection="3d")

    def draw(self, quat: NDArray, quat_d: NDArray | None, t: float = 0.0) -> NDArray:
        ax = self.ax
        ax.cla()
        scale = 0.35 * max(1.0, self.config.n_agents / 4.0)
        for u, v in self.config.edges:
            p = self.pos[[u, v]]
            ax.plot(p[:, 0], p[:, 1], p[:, 2], color="0.6", lw=1.0)
        rots = rotation_matrix(quat)
        for i in range(self.config.n_agents):
            for k in range(3):
                d = rots[i, :, k] * scale
                ax.plot(*(np.stack((self.pos[i], self.pos[i] + d)).T), color=_AXIS_COLOURS[k], lw=2.0)
            ax.text(*self.pos[i], f" {i}", fontsize=7)
        if quat_d is not None:
            ref = np.array([0.0, 0.0, 1.5 * scale + self.pos[:, 2].max() + scale])
            rd = rotation_matrix(quat_d)
            for k in range(3):
                d = rd[:, k] * scale
                ax.plot(*(np.stack((ref, ref + d)).T), color=_AXIS_COLOURS[k], lw=3.0, ls="--")
            ax.text(*ref, " Q_d", fontsize=8)
        r = float(np.abs(self.pos).max()) + 2 * scale
        ax.set_xlim(-r, r)
        ax.set_ylim(-r, r)
        ax.set_zlim(-r, r)
        ax.set_axis_off()
        ax.set_title(f"t = {t:.2f} s", fontsize=9)
        self.canvas.draw()
        img = np.asarray(self.canvas.buffer_rgba())[..., :3]
        return img.copy()

    def close(self) -> None:
        self.fig.clear()
