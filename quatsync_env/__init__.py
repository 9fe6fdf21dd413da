"""quatsync_env: multi-agent velocity-free attitude synchronisation environments.

Public entry points: :class:`SyncConfig`, :mod:`scenarios`, :func:`parallel_env` (PettingZoo),
:func:`env` (AEC), ``gymnasium.make("QuatSync-v0", **overrides)`` and the batched
:class:`~quatsync_env.core.Simulator` they all wrap.
"""

from __future__ import annotations

from importlib import metadata
from typing import Any

import gymnasium

from . import graph, scenarios, so3
from .config import SyncConfig, apply_overrides
from .core import ObsLayout, ResetNeededError, Simulator
from .gym_env import QuatSyncEnv
from .parallel_env import QuatSyncParallelEnv

__all__ = [
    "SyncConfig",
    "apply_overrides",
    "Simulator",
    "ResetNeededError",
    "ObsLayout",
    "QuatSyncParallelEnv",
    "QuatSyncEnv",
    "parallel_env",
    "env",
    "raw_env",
    "scenarios",
    "graph",
    "so3",
]
try:  # the version is written once, in pyproject.toml
    __version__ = metadata.version("quatsync")
except metadata.PackageNotFoundError:  # pragma: no cover - a source tree that was never installed
    __version__ = "0+unknown"


def parallel_env(
    config: SyncConfig | None = None, render_mode: str | None = None, **overrides: Any
) -> QuatSyncParallelEnv:
    """The PettingZoo ParallelEnv; ``overrides`` are :class:`SyncConfig` fields."""
    return QuatSyncParallelEnv(config=config, render_mode=render_mode, **overrides)


def env(config: SyncConfig | None = None, render_mode: str | None = None, **overrides: Any):
    """The AEC form of :func:`parallel_env` (``pettingzoo.utils.parallel_to_aec``, each action checked when
    it is given: :mod:`quatsync_env.aec_env`)."""
    from .aec_env import aec_env

    return aec_env(parallel_env(config=config, render_mode=render_mode, **overrides))


raw_env = env

DEFAULT_HORIZON = SyncConfig().horizon
"""Steps of a default episode (40 s at dt = 0.01 s): ``max_episode_steps`` of the registered spec."""

if "QuatSync-v0" not in gymnasium.registry:
    gymnasium.register(
        id="QuatSync-v0",
        entry_point="quatsync_env.gym_env:QuatSyncEnv",
        vector_entry_point="quatsync_env.vector_env:QuatSyncVectorEnv",
        max_episode_steps=DEFAULT_HORIZON,
    )


def _register_scenarios() -> None:
    """One id per named scenario (``QuatSync-<Scenario>-v0``, :func:`~quatsync_env.gym_env.scenario_env_id`),
    with the scenario's horizon as ``max_episode_steps``."""
    import warnings

    from .gym_env import scenario_env_id

    for name, make in scenarios.SCENARIOS.items():
        env_id = scenario_env_id(name)
        if name != "default" and env_id not in gymnasium.registry:
            with warnings.catch_warnings():  # e.g. the ring's NotATreeWarning: it is shown when the env is made
                warnings.simplefilter("ignore")
                horizon = make().horizon
            gymnasium.register(
                id=env_id,
                entry_point="quatsync_env.gym_env:QuatSyncEnv",
                vector_entry_point="quatsync_env.vector_env:QuatSyncVectorEnv",
                max_episode_steps=horizon,
                kwargs={"scenario": name},
            )


_register_scenarios()
