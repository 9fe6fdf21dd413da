"""The twin as a Gymnasium functional environment (``gymnasium.experimental.functional.FuncEnv``).

One environment copy with the whole team as one "agent": the action is the joint (N, 3) torque
command in [-1, 1] and the observation the (N, obs_dim) array of every agent's observation row, in
the :class:`~quatsync_env.layout.ObsLayout` order of the ParallelEnv. The reward is the team's (the
sum of the agents' rewards, :mod:`quatsync_env.rewards`). :meth:`QuatSyncFuncEnv.terminal` is the
termination above ``max_rate``; the episode's time limit (``config.horizon`` steps) is a truncation,
as in Gymnasium's ``TimeLimit``: pass ``max_episode_steps=env.horizon`` to
``gymnasium.envs.functional_jax_env.FunctionalJaxVectorEnv`` (or wrap ``FunctionalJaxEnv`` in ``TimeLimit``).

Every method is pure in ``(state, action, rng, params)``; ``params`` (a
:class:`~quatsync_env.jax.twin.TwinParams`) defaults to :attr:`default_params`.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import jax.numpy as jnp
import numpy as np
from gymnasium.experimental.functional import FuncEnv

from ..config import SyncConfig, apply_overrides
from . import twin


class QuatSyncFuncEnv(FuncEnv):
    """``FuncEnv`` over :mod:`quatsync_env.jax.twin`.

    Args:
        config: the scenario (None: the default), with ``overrides`` as :class:`SyncConfig` fields.
        dtype: float dtype of the state (``TwinParams.from_config``).
        substep_bound: None (exact adaptive substeps) or a fixed bound (differentiable).
    """

    default_params: twin.TwinParams  # set by FuncEnv.__init__ from get_default_params

    def __init__(
        self, config: SyncConfig | None = None, dtype: Any = None, substep_bound: int | None = None, **overrides: Any
    ) -> None:
        self.config = apply_overrides(config, overrides)
        self._params = twin.TwinParams.from_config(self.config, dtype=dtype, substep_bound=substep_bound)
        super().__init__()
        p = self._params
        N = self.config.n_agents
        row = p.layout.space(self.config)
        np_dtype = np.dtype(str(p.dtype))
        self.observation_space = gymnasium.spaces.Box(
            np.tile(row.low, (N, 1)), np.tile(row.high, (N, 1)), dtype=np_dtype
        )
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (N, 3), dtype=np_dtype)
        self.horizon = self.config.horizon

    def get_default_params(self, **kwargs: Any) -> twin.TwinParams:
        return self._params

    def _p(self, params: twin.TwinParams | None) -> twin.TwinParams:
        return self.default_params if params is None else params

    def initial(self, rng: Any, params: twin.TwinParams | None = None) -> twin.TwinState:
        return twin.reset(rng, self._p(params))[0]

    def transition(self, state: twin.TwinState, action: Any, rng: Any, params: twin.TwinParams | None = None):
        return twin.step(rng, state, action, self._p(params))[0]

    def observation(self, state: twin.TwinState, rng: Any, params: twin.TwinParams | None = None):
        return state.obs

    def reward(self, state, action, next_state, rng: Any, params: twin.TwinParams | None = None):
        """The team's reward of the transition, recomputed from ``next_state`` and ``action`` (the reward
        stage reads only the state after the step and the commanded torque)."""
        return jnp.sum(self.agent_rewards(state, action, next_state, params))

    def agent_rewards(self, state, action, next_state, params: twin.TwinParams | None = None):
        """Each agent's reward (N,) of the transition (:func:`~quatsync_env.jax.twin.reward_stage`)."""
        p = self._p(params)
        action = jnp.where(state.terminated, 0.0, jnp.asarray(action, p.dtype))
        torque_ctrl = p.max_torque * jnp.clip(action, -1.0, 1.0)
        exact = twin._body_vectors(next_state.quat, p.ref_vectors)
        ref_b = twin._body_vectors(next_state.quat_d, p.ref_vectors)
        return twin.reward_stage(exact, ref_b, next_state.omega, torque_ctrl, p)[0]

    def terminal(self, state: twin.TwinState, rng: Any, params: twin.TwinParams | None = None):
        """True once some body exceeded ``max_rate`` (the time limit is a truncation: module docstring)."""
        return state.terminated

    def state_info(self, state: twin.TwinState, params: twin.TwinParams | None = None) -> dict:
        return {}

    def transition_info(self, state, action, next_state, params: twin.TwinParams | None = None) -> dict:
        """The metrics of the state after the step, each agent's reward and whether the time limit is reached."""
        p = self._p(params)
        info = twin.metrics_stage(next_state.quat, next_state.omega, next_state.quat_d, p)
        info["agent_rewards"] = self.agent_rewards(state, action, next_state, params)
        info["truncated"] = next_state.steps >= p.horizon
        return info
