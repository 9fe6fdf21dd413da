"""The twin as a JaxMARL-style multi-agent environment (``MultiAgentEnv``), for JAX MARL trainers.

The interface is JaxMARL's (``jaxmarl.environments.multi_agent_env.MultiAgentEnv``): ``reset(key) ->
(obs, state)``, ``step(key, state, actions) -> (obs, state, rewards, dones, infos)`` with the automatic
reset of a finished episode, ``step_env`` without it, ``get_obs``, ``observation_space(agent)``,
``action_space(agent)``, ``agents``, ``num_agents``; ``obs``, ``actions``, ``rewards`` and ``dones`` are
dicts keyed by agent name (``agent_0`` ...), ``dones["__all__"]`` ends the episode. Each observation is
the agent's row in the :class:`~quatsync_env.layout.ObsLayout` order of the PettingZoo ParallelEnv;
each action a (3,) torque command in [-1, 1]. The infos hold per-agent (N,) arrays (the reward terms,
``clipped``, and the copy's metrics repeated per agent), as JaxMARL's IPPO reshapes them per actor.

When the ``jaxmarl`` package is importable, :class:`QuatSyncMARLEnv` subclasses its ``MultiAgentEnv``
and uses its ``Box`` space; otherwise it stands alone with the same interface. ``pip install jaxmarl``
(0.2.0) pulls gymnax 1.1.0, which requires gymnasium < 1.4 and so would replace our gymnasium 1.4: the
``jax`` extra does not install it.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from ..config import SyncConfig, apply_overrides
from ..core import agent_name
from . import twin

try:  # pragma: no cover - depends on the optional package
    from jaxmarl.environments.multi_agent_env import MultiAgentEnv as _Base
    from jaxmarl.environments.spaces import Box

    HAVE_JAXMARL = True
except ImportError:
    HAVE_JAXMARL = False

    class _Base:  # type: ignore[no-redef]  # the part of JaxMARL's base class the wrapper relies on
        def __init__(self, num_agents: int) -> None:
            self.num_agents = num_agents
            self.agents = [agent_name(i) for i in range(num_agents)]
            self.observation_spaces: dict[str, Any] = {}
            self.action_spaces: dict[str, Any] = {}

        def observation_space(self, agent: str):
            return self.observation_spaces[agent]

        def action_space(self, agent: str):
            return self.action_spaces[agent]

        @property
        def name(self) -> str:
            return type(self).__name__

    class Box:  # type: ignore[no-redef]  # stands in for the optional import above
        """JaxMARL's (gymnax's) jittable ``Box``: ``low``, ``high``, ``shape``, ``dtype``, ``sample``, ``contains``."""

        def __init__(self, low: Any, high: Any, shape: tuple[int, ...], dtype: Any = jnp.float32) -> None:
            self.low, self.high, self.shape, self.dtype = low, high, tuple(shape), dtype

        def sample(self, rng: Any):
            return jax.random.uniform(rng, self.shape, minval=self.low, maxval=self.high).astype(self.dtype)

        def contains(self, x: Any):
            return jnp.all(x >= self.low) & jnp.all(x <= self.high)


class QuatSyncMARLEnv(_Base):
    """JaxMARL-style ``MultiAgentEnv`` over :mod:`quatsync_env.jax.twin` (module docstring).

    Args:
        config: the scenario (None: the default), with ``overrides`` as :class:`SyncConfig` fields.
        dtype, substep_bound: as :meth:`~quatsync_env.jax.twin.TwinParams.from_config`.
    """

    def __init__(
        self, config: SyncConfig | None = None, dtype: Any = None, substep_bound: int | None = None, **overrides: Any
    ) -> None:
        self.config = apply_overrides(config, overrides)
        self.params = twin.TwinParams.from_config(self.config, dtype=dtype, substep_bound=substep_bound)
        super().__init__(num_agents=self.config.n_agents)
        self.agents = [agent_name(i) for i in range(self.num_agents)]
        self.layout = self.params.layout
        row = self.layout.space(self.config)
        dt = self.params.dtype
        obs_space = Box(jnp.asarray(row.low, dt), jnp.asarray(row.high, dt), (self.layout.dim,), dt)
        act_space = Box(-1.0, 1.0, (3,), dt)
        self.observation_spaces = dict.fromkeys(self.agents, obs_space)
        self.action_spaces = dict.fromkeys(self.agents, act_space)

    @property
    def agent_classes(self) -> dict[str, list[str]]:
        if self.config.leader_follower:
            return {"leader": self.agents[:1], "follower": self.agents[1:]}
        return {"agent": list(self.agents)}

    # ------------------------------------------------------------------------------------------
    def _obs_dict(self, obs: Any) -> dict[str, Any]:
        return {a: obs[i] for i, a in enumerate(self.agents)}

    def get_obs(self, state: twin.TwinState) -> dict[str, Any]:
        return self._obs_dict(state.obs)

    def reset(self, key: Any) -> tuple[dict[str, Any], twin.TwinState]:
        state, obs = twin.reset(key, self.params)
        return self._obs_dict(obs), state

    def _action_array(self, actions: dict[str, Any]):
        return jnp.stack([jnp.asarray(actions[a], self.params.dtype) for a in self.agents])

    def step_env(self, key: Any, state: twin.TwinState, actions: dict[str, Any]):
        """One step without the automatic reset: ``(obs, state, rewards, dones, infos)``."""
        state, obs, reward, done, info = twin.step(key, state, self._action_array(actions), self.params)
        rewards = {a: reward[i] for i, a in enumerate(self.agents)}
        dones = dict.fromkeys(self.agents, done)
        dones["__all__"] = done
        N = self.num_agents
        infos = {k: jnp.broadcast_to(v, (N,)) for k, v in info.items() if k not in ("substeps", "substeps_capped")}
        return obs, state, rewards, dones, infos

    def step(self, key: Any, state: twin.TwinState, actions: dict[str, Any], reset_state: Any = None):
        """One step; a copy whose episode ended (terminated or truncated) starts a new one, as JaxMARL's
        ``MultiAgentEnv.step`` does (``reset_state`` replaces the fresh draw when given)."""
        key, key_reset = jax.random.split(key)
        obs_st, state_st, rewards, dones, infos = self.step_env(key, state, actions)
        if reset_state is None:
            obs_re, state_re = self.reset(key_reset)
        else:
            state_re, obs_re = reset_state, self.get_obs(reset_state)
        done = dones["__all__"]
        new_state = jax.tree.map(lambda x, y: jnp.where(done, x, y), state_re, state_st)
        obs = jax.tree.map(lambda x, y: jnp.where(done, x, y), obs_re, self._obs_dict(obs_st))
        return obs, new_state, rewards, dones, infos

    def batch_obs(self, obs: dict[str, Any]):
        """The dict of observations as one (..., N, obs_dim) array (agents in index order)."""
        return jnp.stack([obs[a] for a in self.agents], axis=-2)
