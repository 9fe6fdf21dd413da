"""Synchronisation metrics in TensorBoard during SB3 training: :func:`sync_metric_callbacks`.

SB3 logs returns and losses; these callbacks add, for every finished episode of the training env
(``sync_train/...``) and of each periodic evaluation (``sync_eval/...``, the episodes ``EvalCallback``
runs on the evaluation env):

- ``final_error_deg``: the synchronisation error of :mod:`train.evaluate` at the episode end (the largest
  edge angle; leader-follower: also the largest angle to ``Q_d``), and ``final_max_edge_deg``;
- ``success_1deg``: the fraction of episodes that end in the desired set at 1 deg (``threshold_deg``),
  attitudes and rates, by the final-window rule of :func:`train.evaluate.desired_set_time`;
- ``time_to_1deg_s``: that time, over the successful episodes (not logged when none succeeded);
- ``saturation``: the fraction of torque components at the action bound over the episode (``|a| = 1``, or
  ``|a| = action_scale`` for a run trained with a reduced torque authority);
- ``final_max_angle_to_ref_deg`` (leader-follower): the largest angle to ``Q_d`` at the episode end.

They are the definitions of :mod:`train.evaluate` (``tests/test_tb_metrics.py`` checks them equal).
The numbers come from the simulator itself (``QuatSyncVecEnv.listeners``), so frame stacking,
VecNormalize and VecMonitor wrappers change nothing. Training metrics are written with the algorithm's
own log dumps (means over the episodes since the previous dump); evaluation metrics are written at the
step of the evaluation.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.callbacks import BaseCallback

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


def quatsync_vec_env(env: Any) -> Any:
    """The ``QuatSyncVecEnv`` under SB3 wrappers (``.venv`` chain); TypeError if there is none."""
    from .vec_env import QuatSyncVecEnv

    inner = env
    while not isinstance(inner, QuatSyncVecEnv):
        if not hasattr(inner, "venv"):
            raise TypeError(f"{type(env).__name__} does not wrap a train.vec_env.QuatSyncVecEnv")
        inner = inner.venv
    return inner


def attach_tracker(env: Any, threshold_deg: float = 1.0) -> SyncEpisodeTracker:
    """A :class:`SyncEpisodeTracker` listening to the ``QuatSyncVecEnv`` inside ``env``."""
    vec = quatsync_vec_env(env)
    tracker = SyncEpisodeTracker(vec.n_copies, vec.n_agents, vec.config.dt, threshold_deg, vec.action_scale)
    tracker._sim = vec.sim  # the episodes under way when it is attached are tracked from here on
    vec.listeners.append(tracker)
    return tracker


class SyncMetricsCallback(BaseCallback):
    """Logs :class:`SyncEpisodeTracker` episodes of ``env`` under ``prefix/``.

    Args:
        env: a (wrapped) ``QuatSyncVecEnv``: the training env or the evaluation env of an ``EvalCallback``.
        prefix: ``sync_train`` or ``sync_eval``.
        dump: write the logger at once when episodes finished (evaluations, which happen between the
            algorithm's own dumps); otherwise record means that the algorithm's next dump writes.
    """

    def __init__(self, env: Any, prefix: str, dump: bool = False, threshold_deg: float = 1.0, verbose: int = 0):
        super().__init__(verbose)
        self.prefix, self.dump, self.threshold_deg = prefix, dump, threshold_deg
        self._vec = quatsync_vec_env(env)
        self.tracker: SyncEpisodeTracker | None = None
        self.last_summary: dict[str, float] = {}
        """The means over the episodes of the last batch that finished (the last evaluation, for ``sync_eval``)."""

    def _init_callback(self) -> None:  # at each learn(): listen from here on
        self.tracker = attach_tracker(self._vec, self.threshold_deg)

    def _on_step(self) -> bool:
        assert self.tracker is not None
        episodes = self.tracker.pop_finished()
        if not episodes:
            return True
        summary = summarize_episodes(episodes)
        self.last_summary = summary
        if self.dump:
            for key, value in summary.items():
                self.logger.record(f"{self.prefix}/{key}", value)
            self.logger.record(f"{self.prefix}/episodes", len(episodes))
            self.logger.dump(self.num_timesteps)
        else:  # one record_mean per episode: the next dump writes the mean over the episodes since the last
            for ep in episodes:
                for key, value in ep.items():
                    if np.isfinite(value):
                        self.logger.record_mean(f"{self.prefix}/{key}", value)
        if self.verbose:
            print(f"[{self.prefix}] {len(episodes)} episodes: {summary}")
        return True

    def _on_training_end(self) -> None:
        if self.tracker in self._vec.listeners:
            self._vec.listeners.remove(self.tracker)
        self.tracker = None


def sync_metric_callbacks(
    env: Any, eval_env: Any | None = None, threshold_deg: float = 1.0, verbose: int = 0
) -> list[BaseCallback]:
    """Callbacks logging the synchronisation metrics of the training ``env`` (``sync_train/``) and, if
    given, of the evaluation env of an ``EvalCallback`` (``sync_eval/``, one dump per evaluation).

    Put them in the callback list with the ``EvalCallback``; the order does not matter (the evaluation
    metrics are written at the step after the evaluation if they come first).
    """
    cbs: list[BaseCallback] = [SyncMetricsCallback(env, "sync_train", threshold_deg=threshold_deg, verbose=verbose)]
    if eval_env is not None:
        cbs.append(SyncMetricsCallback(eval_env, "sync_eval", dump=True, threshold_deg=threshold_deg, verbose=verbose))
    return cbs
