"""Centralised single-agent Gymnasium env ``QuatSync-v0`` over the same batched core (B = 1).

## Action Space
``Box(-1, 1, (3N,), float32)``: all agents' normalised torques, agent 0 first.

## Observation Space
``Box(-1, 1, (N * obs_dim,), float32)``: all agents' observations (see ``QuatSyncParallelEnv``)
concatenated in agent order.

## Rewards
The sum of the agents' rewards; the summed reward terms and the episode metrics are in ``info``.

## Starting State / Episode End
As the ParallelEnv: random or given initial conditions; truncation after ``max_steps``, termination
when a body's rate exceeds ``max_rate`` (``info["termination_reason"] == "max_rate"``). After either,
``step()`` raises ``ResetNeededError`` until ``reset()``.

## Arguments
``gymnasium.make("QuatSync-v0", config=None, render_mode=None, **SyncConfig fields)``.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from .config import SyncConfig, apply_overrides, as_real_array
from .core import TERMINATION_REASON, ResetNeededError, Simulator, check_seed
from .parallel_env import observation_space_for


class QuatSyncEnv(gymnasium.Env):
    __doc__ = __doc__

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(self, config: SyncConfig | None = None, render_mode: str | None = None, **overrides: Any):
        self.config = apply_overrides(config, overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.sim = Simulator(self.config, n_envs=1)
        self.layout = self.sim.layout
        n = self.config.n_agents
        per = observation_space_for(self.sim)
        self.observation_space = gymnasium.spaces.Box(np.tile(per.low, n), np.tile(per.high, n), dtype=np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (3 * n,), dtype=np.float32)
        self._renderer = None
        self._has_reset = False
        self._done = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=check_seed(seed))  # a ValueError naming the seed, as the other front ends
        obs = self.sim.reset(seed=seed, options=options)
        self._has_reset = True
        self._done = False
        return obs[0].reshape(-1).astype(np.float32), {}

    def step(self, action):
        if not self._has_reset:
            raise ResetNeededError("step() called before reset()")
        if self._done:
            raise ResetNeededError("step() called after the episode ended (terminated or truncated); call reset()")
        a = as_real_array("action", action)
        n = self.config.n_agents
        if a.shape != (3 * n,):
            raise ValueError(f"action must have shape ({3 * n},), got {a.shape}")
        obs, reward, truncated, info = self.sim.step(a.reshape(1, n, 3))
        out_info: dict[str, Any] = {}
        for k, v in info.items():
            out_info[k] = (
                (float(v[0].sum()) if v.dtype.kind == "f" else int(v[0].sum())) if v.ndim == 2 else float(v[0])
            )
        terminated = bool(self.sim.terminated[0])
        trunc = bool(truncated[0]) and not terminated
        if terminated:
            out_info["termination_reason"] = TERMINATION_REASON
        self._done = terminated or trunc
        return obs[0].reshape(-1).astype(np.float32), float(reward[0].sum()), terminated, trunc, out_info

    def state(self) -> np.ndarray:
        """The true global state ``[quat (N x 4), omega (N x 3)]``, float64."""
        return self.sim.state()[0].copy()

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without render_mode; pass render_mode='rgb_array'")
            return None
        from .render import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.config)
        qd = self.sim.quat_d[0] if self.config.leader_follower else None
        return self._renderer.draw(self.sim.quat[0], qd, t=self.sim.steps[0] * self.config.dt)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
