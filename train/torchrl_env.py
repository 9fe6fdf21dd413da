"""quatsync as a TorchRL environment: ``PettingZooWrapper`` over :func:`quatsync_env.parallel_env`.

Used by :mod:`train.torchrl_mappo` and the BenchMARL task (:mod:`train.benchmarl_task`). Needs the
``torchrl`` extra. All agents form one group ``"agents"`` (one shared policy); the global state
``[quat (N x 4), omega (N x 3)]`` is the root key ``"state"``, float32 (TorchRL and BenchMARL critics
are float32: a float64 state crashes them with "expected scalar type Float but found Double").
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

import quatsync_env
from quatsync_env.config import SyncConfig

GROUP = "agents"


class Float32State(BaseParallelWrapper):
    """``state()`` and ``state_space`` as float32 (the env's own are float64 until it changes)."""

    def __init__(self, env: Any):
        super().__init__(env)
        space = env.state_space
        self.state_space = gymnasium.spaces.Box(
            space.low.astype(np.float32), space.high.astype(np.float32), space.shape, dtype=np.float32
        )

    def state(self) -> np.ndarray:
        return np.asarray(self.env.state(), dtype=np.float32)


def float32_state_env(config: SyncConfig, render_mode: str | None = None) -> Any:
    """``quatsync_env.parallel_env(config)``, wrapped in :class:`Float32State` if its state is not float32."""
    env = quatsync_env.parallel_env(config, render_mode=render_mode)
    return env if env.state_space.dtype == np.float32 else Float32State(env)


def make_torchrl_env(
    config: SyncConfig,
    seed: int | None = None,
    device: str = "cpu",
    return_state: bool = True,
    render_mode: str | None = None,
):
    """The TorchRL env: keys ``("agents", "observation")`` (N, obs_dim), ``("agents", "action")`` (N, 3) in
    [-1, 1], ``("agents", "reward")`` (N, 1), ``("agents", "done")``, and ``"state"`` (7N,) if ``return_state``."""
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    env = float32_state_env(config, render_mode=render_mode)
    return PettingZooWrapper(
        env,
        return_state=return_state,
        group_map={GROUP: list(env.possible_agents)},
        categorical_actions=False,
        use_mask=False,
        seed=seed,
        device=device,
    )
