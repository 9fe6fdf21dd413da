"""The synchronisation metrics of each finished episode, tracked on the batched simulator: :class:`SyncEpisodeTracker`.

Shared by the SB3 callbacks (:mod:`train.tb_metrics`), the TorchRL/BenchMARL env (:mod:`train.torchrl_env`)
and RLlib; it needs numpy only. The definitions are those of :mod:`train.evaluate`: per episode
``final_error_deg`` (the synchronisation error at the end), ``final_max_edge_deg``, ``success_1deg``
(1.0 if the copy ends in the desired set at ``threshold_deg``, by the final-window rule of
:func:`train.evaluate.desired_set_time`), ``time_to_1deg_s`` (``inf`` without success), ``saturation``
(fraction of torque components at the action bound) and, in leader-follower mode,
``final_max_angle_to_ref_deg``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from .evaluate import SATURATED, desired_set_time, rate_error_deg_s, step_error_deg, sync_error_deg


class SyncEpisodeTracker:
    """Accumulates the metrics of each copy's current episode from a ``QuatSyncVecEnv`` (a listener:
    ``on_reset``/``on_step``) and keeps the finished episodes until :meth:`pop_finished`."""

    def __init__(
        self, n_copies: int, n_agents: int, dt: float, threshold_deg: float = 1.0, action_bound: float = 1.0
    ) -> None:
        if not threshold_deg > 0:
            raise ValueError(f"threshold_deg must be positive, got {threshold_deg!r}")
        if not 0 < action_bound <= 1:
            raise ValueError(f"action_bound must be in (0, 1], got {action_bound!r}")
        self.n_agents, self.dt, self.threshold_deg = n_agents, dt, float(threshold_deg)
        self.action_bound = float(action_bound)  # the largest |action| the simulator gets (the env's action_scale)
        self._steps = np.zeros(n_copies, dtype=np.int64)
        # each copy's error and rate-error series of its current episode (row b, samples 0 .. steps)
        self._err = np.zeros((n_copies, 1024))
        self._rate = np.zeros((n_copies, 1024))
        self._saturated = np.zeros(n_copies, dtype=np.int64)
        self._sim: Any = None
        self.finished: list[dict[str, float]] = []

    def _record(self, idx: NDArray, err: NDArray, rate: NDArray) -> None:
        k = self._steps[idx]
        if k.size and k.max() >= self._err.shape[1]:  # a longer episode: double the buffers
            grow = np.zeros((self._err.shape[0], self._err.shape[1]))
            self._err, self._rate = np.hstack((self._err, grow)), np.hstack((self._rate, grow))
        self._err[idx, k] = err
        self._rate[idx, k] = rate

    def on_reset(self, sim: Any, env_indices: NDArray | None = None) -> None:
        """The given copies (all by default) start a new episode in ``sim``'s current state (sample 0)."""
        idx = np.arange(self._steps.size) if env_indices is None else np.asarray(env_indices)
        self._sim = sim
        self._steps[idx] = 0
        self._record(idx, sync_error_deg(sim)[idx], rate_error_deg_s(sim)[idx])
        self._saturated[idx] = 0

    def on_step(self, action: NDArray, info: dict[str, NDArray], ended: NDArray) -> None:
        """One simulator step (the simulator of :meth:`on_reset`, in its state after the step); the copies
        flagged in ``ended`` (B,) (truncated or terminated at ``max_rate``) finish their episode here."""
        lf = "max_angle_to_ref_deg" in info
        err = step_error_deg(info, lf)
        self._steps += 1
        every = np.arange(self._steps.size)
        self._record(every, err, rate_error_deg_s(self._sim))
        self._saturated += np.count_nonzero(np.abs(action) >= SATURATED * self.action_bound, axis=(1, 2))
        for b in np.flatnonzero(ended):
            steps = int(self._steps[b])
            # samples k = 0 .. steps at k dt (k = 0: the initial state)
            t = self.dt * np.arange(steps + 1)
            series = self._err[b : b + 1, : steps + 1], self._rate[b : b + 1, : steps + 1]
            t_settle = float(desired_set_time(*series, t, self.threshold_deg)[0])
            ep = {
                "final_error_deg": float(err[b]),
                "final_max_edge_deg": float(info["max_edge_angle_deg"][b]),
                "success_1deg": float(np.isfinite(t_settle)),
                "time_to_1deg_s": t_settle,
                "saturation": self._saturated[b] / (steps * self.n_agents * 3),
            }
            if lf:
                ep["final_max_angle_to_ref_deg"] = float(info["max_angle_to_ref_deg"][b])
            self.finished.append(ep)

    def pop_finished(self) -> list[dict[str, float]]:
        out, self.finished = self.finished, []
        return out


def summarize_episodes(episodes: list[dict[str, float]]) -> dict[str, float]:
    """Means over the episodes; ``time_to_1deg_s`` over the successful ones only (absent if none)."""
    out: dict[str, float] = {}
    for key in episodes[0]:
        vals = [e[key] for e in episodes if np.isfinite(e[key])]
        if vals:
            out[key] = float(np.mean(vals))
    return out
