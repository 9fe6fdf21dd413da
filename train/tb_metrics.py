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
from stable_baselines3.common.callbacks import BaseCallback

from .sync_episodes import SyncEpisodeTracker, summarize_episodes

__all__ = [
    "SyncEpisodeTracker",
    "SyncMetricsCallback",
    "attach_tracker",
    "summarize_episodes",
    "sync_metric_callbacks",
]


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
