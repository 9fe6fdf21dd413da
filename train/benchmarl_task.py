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

The environment is :func:`train.torchrl_env.make_torchrl_env`: continuous actions in [-1, 1], one group
``"agents"``, and the global state (float32) for centralised critics (MAPPO, MASAC, ...). ``max_steps``
(the evaluation rollout length) is the scenario's horizon, 40 s unless ``max_steps`` is overridden.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from benchmarl.environments.common import Task, TaskClass
from torchrl.envs import EnvBase

from quatsync_env.config import SyncConfig

from .common import make_config
from .torchrl_env import GROUP, make_torchrl_env


def _only(spec: Any, key: str) -> Any:
    """The group's ``key`` entry of a composite observation spec, without the state."""
    spec = spec.clone()
    group = spec[GROUP]
    for k in list(group.keys()):
        if k != key:
            del group[k]
    if "state" in spec.keys():
        del spec["state"]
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
        return lambda: make_torchrl_env(config, seed=seed, device=device, return_state=True)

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

    def observation_spec(self, env: EnvBase):
        return _only(env.observation_spec, "observation")

    def info_spec(self, env: EnvBase):
        return None

    def state_spec(self, env: EnvBase):
        from torchrl.data import Composite

        return Composite({"state": env.observation_spec["state"].clone()})

    def action_spec(self, env: EnvBase):
        return env.full_action_spec

    def action_mask_spec(self, env: EnvBase):
        return None

    @staticmethod
    def env_name() -> str:
        return "quatsync"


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
