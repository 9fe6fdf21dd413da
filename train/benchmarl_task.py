"""quatsync as a BenchMARL task (BenchMARL's custom-task pattern: a ``Task`` enum and its ``TaskClass``).

Needs the ``benchmarl`` extra. One task per scenario of :mod:`quatsync_env.scenarios`; the task config
is a dict of :class:`quatsync_env.SyncConfig` overrides (``{}`` = the scenario as it is)::

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig
    from train.benchmarl_task import QuatSyncTask

    task = QuatSyncTask.DEFAULT.get_task({"max_steps": 1000})
    Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(), model_config=MlpConfig.get_from_yaml(),
               critic_model_config=MlpConfig.get_from_yaml(), seed=0, config=ExperimentConfig.get_from_yaml()).run()

The environment is the batched :class:`train.torchrl_env.QuatSyncTorchEnv`: BenchMARL's
``n_envs_per_worker`` copies (and ``evaluation_episodes`` copies for evaluation) are one env of
``batch_size = (num_envs,)`` stepped by one simulator, so BenchMARL uses it as it is (no ``SerialEnv``), as
it does VMAS. Continuous actions in [-1, 1], one group ``"agents"``, the global state (float32) for
centralised critics (MAPPO, MASAC, ...). ``max_steps`` (the evaluation rollout length) is the scenario's
horizon, 40 s unless ``max_steps`` is overridden.

Synchronisation metrics (:mod:`train.evaluate`'s definitions): :meth:`QuatSyncClass.log_info` adds
``collection/sync/...`` to every collection log (``error_deg``, ``max_edge_angle_deg`` averaged over the
collected steps; ``final_error_deg``, ``success_1deg``, ``time_to_1deg_s``, ``saturation`` over the episodes
that ended in the batch), and the :class:`SyncEvalMetrics` callback (``Experiment(..., callbacks=
[SyncEvalMetrics()])``) logs ``eval/sync/...`` of each evaluation's episodes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from benchmarl.environments.common import Task, TaskClass
from benchmarl.experiment.callback import Callback
from torchrl.envs import EnvBase

from quatsync_env.config import SyncConfig

from .common import make_config
from .torchrl_env import GROUP, make_pettingzoo_torchrl_env, make_torchrl_env, sync_episode_metrics


def _only(spec: Any, key: str) -> Any:
    """The group's ``key`` entry of a composite observation spec, without the root entries (state, sync)."""
    spec = spec.clone()
    group = spec[GROUP]
    for k in list(group.keys()):
        if k != key:
            del group[k]
    for k in list(spec.keys()):
        if k != GROUP:
            del spec[k]
    return spec


class QuatSyncClass(TaskClass):
    """The BenchMARL ``TaskClass`` of a quatsync scenario; ``self.config`` holds SyncConfig overrides."""

    def sync_config(self) -> SyncConfig:
        return make_config(self.name.lower(), dict(self.config))

    def get_env_fun(
        self, num_envs: int, continuous_actions: bool, seed: int | None, device: Any
    ) -> Callable[[], EnvBase]:
        if not continuous_actions:
            raise ValueError("quatsync has continuous actions only; use a continuous-action algorithm")
        config = self.sync_config()
        return lambda: make_torchrl_env(config, seed=seed, device=device, return_state=True, num_envs=num_envs)

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env: EnvBase) -> bool:
        return False  # rgb_array rendering exists, but costs ~80 ms a frame: not in every evaluation

    def max_steps(self, env: EnvBase) -> int:
        return self.sync_config().horizon

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return env.group_map

    # BenchMARL reads the specs of one copy (as its VMAS tasks do): the unbatched ones
    def observation_spec(self, env: EnvBase):
        return _only(env.full_observation_spec_unbatched, "observation")

    def info_spec(self, env: EnvBase):
        return None

    def state_spec(self, env: EnvBase):
        from torchrl.data import Composite

        return Composite({"state": env.full_observation_spec_unbatched["state"].clone()})

    def action_spec(self, env: EnvBase):
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env: EnvBase):
        return None

    def log_info(self, batch: Any) -> dict[str, float]:
        """``collection/sync/...``: the synchronisation metrics of the collected batch
        (:func:`train.torchrl_env.sync_episode_metrics`)."""
        return sync_episode_metrics(batch, prefix="collection/sync/")

    @staticmethod
    def env_name() -> str:
        return "quatsync"


class PettingZooWrapperClass(QuatSyncClass):
    """The same task on the former env, TorchRL's ``PettingZooWrapper`` over one parallel env (one copy, so
    BenchMARL steps ``n_envs_per_worker`` of them in a ``SerialEnv``), without the ``"sync"`` metrics: the
    reference of ``benchmarks/libraries.py``. ``PettingZooWrapperClass(name="DEFAULT", config={...})``."""

    def get_env_fun(
        self, num_envs: int, continuous_actions: bool, seed: int | None, device: Any
    ) -> Callable[[], EnvBase]:
        if not continuous_actions:
            raise ValueError("quatsync has continuous actions only; use a continuous-action algorithm")
        config = self.sync_config()
        return lambda: make_pettingzoo_torchrl_env(config, seed=seed, device=device, return_state=True)

    def log_info(self, batch: Any) -> dict[str, float]:
        return {}


class QuatSyncTask(Task):
    """quatsync scenarios as BenchMARL tasks (``QuatSyncTask.DEFAULT.get_task({...overrides})``)."""

    DEFAULT = None
    PAPER_LEADERLESS = None
    PAPER_LEADER_FOLLOWER = None

    @staticmethod
    def associated_class():
        return QuatSyncClass

    def get_task(self, config: dict[str, Any] | None = None) -> TaskClass:
        """The task with these SyncConfig overrides (``None`` = none: no yaml is shipped; a yaml of overrides
        can be loaded with ``get_from_yaml(path)``)."""
        return self.associated_class()(name=self.name, config=dict(config or {}))


class SyncEvalMetrics(Callback):
    """Logs ``eval/sync/...`` after each evaluation: the synchronisation metrics of its episodes (each
    rollout cut at its first end, as BenchMARL's logger cuts them), at the evaluation's iteration."""

    def on_evaluation_end(self, rollouts: list[Any]) -> None:
        import torch

        batch = torch.cat([r[-1:] for r in rollouts], dim=0)  # each episode's last step (its end or the cut)
        metrics = sync_episode_metrics(batch, prefix="eval/sync/")
        metrics.pop("eval/sync/error_deg"), metrics.pop("eval/sync/max_edge_angle_deg")
        self.experiment.logger.log(metrics, step=self.experiment.n_iters_performed)
