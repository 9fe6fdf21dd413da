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
``step()`` raises ``ResetNeededError`` until ``reset()``. The registered spec has
``max_episode_steps = 4000`` (the default 40 s horizon), so ``gymnasium.make`` adds a ``TimeLimit`` at
4000 steps: for longer episodes (``max_steps`` above 4000 or a smaller ``dt``) pass ``max_episode_steps``
as well.

## Arguments
``gymnasium.make("QuatSync-v0", config=None, render_mode=None, state_dtype="float32", **SyncConfig fields)``;
``config`` is a ``SyncConfig`` or its ``to_dict()`` (``env.spec.to_json()`` stores that); each named scenario
has its own id, ``QuatSync-<Scenario>-v0`` (:func:`scenario_env_id`, e.g. ``QuatSync-Ring-v0``; the same as
``scenario="ring"``), registered with the scenario's horizon as ``max_episode_steps``. A ``frameskip``
keyword is refused with Python's "unexpected keyword argument" (TorchRL's ``GymEnv`` then skips frames
itself);
``render_mode`` ``"rgb_array"`` or ``"human"`` (a matplotlib window, every ``render_frame_interval``-th
state at real time); ``metadata["render_fps"] = 1 / dt``. ``gymnasium.make_vec("QuatSync-v0", num_envs)``
builds the batched :class:`~quatsync_env.vector_env.QuatSyncVectorEnv`. See
``docs/environment-conventions.md``.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from .checks import check_action
from .config import SyncConfig
from .core import TERMINATION_REASON, ResetNeededError, check_seed
from .front_end import RENDER_MODES, SimFrontEnd, json_spec, refuse_frameskip, resolve_config
from .parallel_env import observation_space_for


class QuatSyncEnv(SimFrontEnd, gymnasium.Env):
    __doc__ = __doc__

    metadata = {"render_modes": RENDER_MODES, "render_fps": 100}
    _spec = None

    def __init__(
        self,
        config: SyncConfig | dict[str, Any] | None = None,
        render_mode: str | None = None,
        state_dtype: str = "float32",
        scenario: str | None = None,
        **overrides: Any,
    ):
        refuse_frameskip(type(self), overrides)
        self._setup(resolve_config(config, scenario), render_mode, state_dtype, overrides)
        n = self.config.n_agents
        per = observation_space_for(self.sim)
        self.observation_space = gymnasium.spaces.Box(np.tile(per.low, n), np.tile(per.high, n), dtype=np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (3 * n,), dtype=np.float32)
        self._done = False

    @property
    def spec(self):
        """The ``EnvSpec`` ``gymnasium.make`` set, a ``config`` in its kwargs as its JSON-able ``to_dict()``."""
        return self._spec

    @spec.setter
    def spec(self, value) -> None:
        self._spec = json_spec(value)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=check_seed(seed))  # a ValueError naming the seed, as the other front ends
        obs = self.sim.reset(seed=seed, options=options)
        self._has_reset = True
        self._done = False
        self._human_frame()
        return obs[0].reshape(-1).astype(np.float32), {}

    def step(self, action):
        if not self._has_reset:
            raise ResetNeededError("step() called before reset()")
        if self._done:
            raise ResetNeededError("step() called after the episode ended (terminated or truncated); call reset()")
        n = self.config.n_agents
        a = check_action("action", action, (3 * n,), finite=False)  # the simulator names a non-finite agent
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
        self._human_frame()
        return obs[0].reshape(-1).astype(np.float32), float(reward[0].sum()), terminated, trunc, out_info


def scenario_env_id(name: str) -> str:
    """The Gymnasium id of a named scenario: ``QuatSync-v0`` for ``default``, else ``QuatSync-<CamelCase>-v0``
    (``paper_leaderless`` -> ``QuatSync-PaperLeaderless-v0``)."""
    if name == "default":
        return "QuatSync-v0"
    return "QuatSync-" + "".join(part.capitalize() for part in name.split("_")) + "-v0"
