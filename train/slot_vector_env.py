"""``QuatSyncSlotVectorEnv``: a Gymnasium ``VectorEnv`` of ``B * N`` single-agent slots over one batched
:class:`~quatsync_env.core.Simulator` (B copies of N agents), for libraries that train one policy on a
single-agent vector env (RLlib's ``SingleAgentEnvRunner``, :mod:`train.rllib`).

Parameter sharing, as the SB3 adapter :mod:`train.vec_env`: every agent of every copy is one slot, so one
policy controls all of them. Slot ``k = copy * N + agent``. Per slot:

- observation: the agent's own vector of ``core.ObsLayout`` (float32), with the frame difference
  ``(o_t - o_{t-1}) / dt`` appended when ``frame_diff`` (:func:`train.features.with_frame_delta`; zero at the
  first step of an episode), shape ``(B * N, obs_dim)`` or ``(B * N, 2 * obs_dim)``;
- action: normalised torque in [-1, 1], ``(B * N, 3)``; reward: the agent's own reward (float64, the
  ``-dt * cost`` of :mod:`quatsync_env.rewards`);
- terminated: the copy's body rate exceeded ``config.max_rate`` (all N slots of that copy); truncated: the
  copy reached ``config.horizon`` control periods (all N slots, unless terminated).

Autoreset ``NEXT_STEP`` (Gymnasium's default, what RLlib's ``SingleAgentEnvRunner`` expects): the step after
a copy ended resets it instead of stepping it, returning its first observation with reward 0, no flags, and
ignoring its actions. Seeding: ``reset(seed=s)`` seeds copy ``b`` with ``s + b`` (as every front end does),
or with ``s * n_copies + b`` when ``seed_blocks``: RLlib seeds env runner ``k`` with ``seed + k``, and blocks
of ``n_copies`` keep the copies of different runners on different seeds (``s + b`` would give runner 1's
copy 1 the seed of runner 2's copy 0). Later resets continue each copy's generator. ``infos`` is ``{}``.

Synchronisation metrics: :attr:`tracker`, a :class:`train.sync_episodes.SyncEpisodeTracker`, holds one entry
per finished copy episode (final error, final max edge angle, success at 1 deg, time to 1 deg, saturation;
the definitions of :mod:`train.evaluate`) until :meth:`pop_finished_episodes`.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from quatsync_env.checks import check_action
from quatsync_env.config import SyncConfig
from quatsync_env.core import Simulator, check_seed
from quatsync_env.parallel_env import observation_space_for

from .features import frame_delta_space, with_frame_delta
from .sync_episodes import SyncEpisodeTracker


class QuatSyncSlotVectorEnv(VectorEnv):
    """``n_copies * N`` single-agent slots over ``Simulator(config, n_envs=n_copies)`` (see the module docstring).

    Args:
        config: the scenario.
        n_copies: number B of environment copies, stepped together.
        frame_diff: append ``(o_t - o_{t-1}) / dt`` to each slot's observation.
        threshold_deg: the success threshold of the synchronisation metrics [deg].
        seed_blocks: ``reset(seed=s)`` seeds copy ``b`` with ``s * n_copies + b`` instead of ``s + b``.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        config: SyncConfig,
        n_copies: int,
        frame_diff: bool = True,
        threshold_deg: float = 1.0,
        seed_blocks: bool = False,
    ):
        if not isinstance(config, SyncConfig):
            raise TypeError(f"config must be a SyncConfig, got {type(config).__name__}")
        if isinstance(n_copies, bool) or not isinstance(n_copies, (int, np.integer)) or n_copies < 1:
            raise ValueError(f"n_copies must be a positive integer, got {n_copies!r}")
        self.config = config
        self.n_copies, self.n_agents = int(n_copies), config.n_agents
        self.num_envs = self.n_copies * self.n_agents
        self.frame_diff = bool(frame_diff)
        self.seed_blocks = bool(seed_blocks)
        self.sim = Simulator(config, n_envs=self.n_copies)
        base = observation_space_for(self.sim)
        self.single_observation_space = frame_delta_space(base, config.dt) if self.frame_diff else base
        self.single_action_space = gymnasium.spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.tracker = SyncEpisodeTracker(self.n_copies, self.n_agents, config.dt, threshold_deg)
        self._prev: NDArray | None = None
        self._pending = np.zeros(self.n_copies, dtype=bool)  # copies that ended: reset at the next step
        self._zeros = np.zeros(self.num_envs, dtype=bool)
        self._has_reset = False

    def _obs(self, obs: NDArray, fresh: NDArray | None) -> NDArray:
        """Slot observations from the simulator's (B, N, d); ``fresh`` (B,) copies (None: all) start an episode
        (zero frame difference)."""
        o = obs.astype(np.float32)
        if not self.frame_diff:
            return o.reshape(self.num_envs, -1)
        prev = self._prev
        if fresh is None or prev is None:
            prev = o
        elif fresh.any():
            prev = np.where(fresh[:, None, None], o, prev)
        self._prev = o
        return with_frame_delta(o, prev, self.config.dt).reshape(self.num_envs, -1)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset every copy; ``seed`` (an int) seeds copy ``b`` with ``seed + b`` (``seed * n_copies + b`` with
        ``seed_blocks``); ``options`` as the simulator's (``quat``, ``omega``, ``quat_d``) for every copy."""
        if isinstance(seed, bool) or not (seed is None or isinstance(seed, (int, np.integer))):
            raise TypeError(f"seed must be an int or None (copy b gets seed + b), got {seed!r}")
        seed = check_seed(seed)
        if seed is not None and self.seed_blocks:
            seed = check_seed(int(seed) * self.n_copies)
        obs = self.sim.reset(seed=seed, options=options)
        self._pending[:] = False
        self._has_reset = True
        self.tracker.on_reset(self.sim, None)
        return self._obs(obs, None), {}

    def step(self, actions: Any):
        if not self._has_reset:
            raise RuntimeError("step() called before reset()")
        B, N = self.n_copies, self.n_agents
        # exactly (slots, 3) real numbers (a transposed array is refused); the simulator checks them finite,
        # naming the copy and agent, before anything changes
        a = check_action("actions", actions, (self.num_envs, 3), finite=False).reshape(B, N, 3)
        pending = self._pending
        if pending.all():  # the usual case: every copy ended at the shared horizon
            obs = self.sim.reset()
            self._pending = np.zeros(B, dtype=bool)
            self.tracker.on_reset(self.sim, None)
            return self._obs(obs, None), np.zeros(self.num_envs), self._zeros.copy(), self._zeros.copy(), {}
        idx = np.flatnonzero(pending)
        # the copies that reset instead of stepping draw as if never stepped (the step draws measurement noise)
        rng_states = [self.sim.rngs[b].bit_generator.state for b in idx]
        obs, reward, truncated, info = self.sim.step(a)
        terminated = self.sim.terminated.copy()  # the simulator clears it when a copy is reset
        truncated = truncated & ~terminated
        ended = (terminated | truncated) & ~pending
        self.tracker.on_step(a, info, ended)
        if idx.size:
            for b, st in zip(idx, rng_states, strict=True):
                self.sim.rngs[b].bit_generator.state = st
            obs = self.sim.reset(env_indices=idx)
            self.tracker.on_reset(self.sim, idx)
            reward = reward.copy()
            reward[idx] = 0.0
            terminated[idx] = False
            truncated[idx] = False
        self._pending = ended
        rewards = reward.reshape(-1)
        return self._obs(obs, pending), rewards, np.repeat(terminated, N), np.repeat(truncated, N), {}

    def pop_finished_episodes(self) -> list[dict[str, float]]:
        """The synchronisation metrics of the copy episodes that finished since the last call."""
        return self.tracker.pop_finished()
