"""# QuatSync: velocity-free multi-agent attitude synchronisation (PettingZoo ParallelEnv)

| | |
|---|---|
| Agents | ``N`` (default 10): ``agent_0 ... agent_{N-1}``; ``agent_0`` is the leader |
| Action shape | (3,) per agent, ``Box(-1, 1)`` |
| Observation shape | ``(3m(2 + D) + D + 1,)`` per agent, +3 with ``include_angular_velocity`` |
| State shape | ``(7N,)``: all quaternions then all rates (clipped to ``+-omega_obs_bound``), float32 |
| Import | ``quatsync_env.parallel_env(config=None, render_mode=None, **overrides)`` |

A network of rigid bodies (``eq:followersa``-``eq:followersb``) must reach a common attitude (leaderless) or the
attitude ``Q_d`` known only to ``agent_0`` (leader-follower), sharing body-frame measurements
``b_i^l = R_i^T a_l`` of known inertial directions with neighbours on a tree graph.

## Action Space
``Box(-1, 1, (3,), float32)`` per agent: the body torque divided by ``max_torque`` [N m]. Values
outside [-1, 1] are clipped and counted in ``infos[agent]["clipped"]``; NaN or inf raises.

## Observation Space
``Box(-1, 1)`` per agent (``omega_obs_bound`` for the rate part), float32, laid out as
``[b_i | b_j for each neighbour slot | slot mask | leader flag | b_d | omega_i?]``: own
measurements (m x 3), ``D = max degree`` neighbour slots (m x 3 each, neighbours in ascending
index, zero-padded, mask 1 for a used slot), a flag that is 1 for the leader in leader-follower
mode, the leader's reference vectors ``b_d^l = R_d^T a_l`` (zeros otherwise), and the body rate
only when ``include_angular_velocity=True``. ``env.layout.decode(obs)`` splits it into named parts.

## Rewards
Minus the weighted sum, times ``dt``, of: each incident edge's ``1/2 sum_l c_l |b_i^l - b_j^l|^2``,
the leader's ``sum_l c_l |b_0^l - b_d^l|^2``, ``1/2 w_i^T J_i w_i`` and ``|tau_i|^2``; 0 means
synchronised at rest. Every term is in ``infos[agent]`` (``reward_attitude`` ...). With
``shared_reward=True`` every agent gets the team mean.

## Starting State
Attitudes uniform on SO(3) (or within ``init_max_angle_deg`` of a random common attitude), rates
uniform in a ball of radius ``init_max_rate``; ``Q_d`` random or given. ``reset(options=...)``
takes ``quat`` (N, 4), ``omega`` (N, 3), ``quat_d`` (4,).

## Episode End
Truncation after ``max_steps`` control periods (default 40 s); PettingZoo's ``max_cycles`` keyword
is accepted as the same thing. Termination when some body's rate exceeds ``max_rate`` (default
100 rad/s; ``infos[agent]["termination_reason"] == "max_rate"``): up to it the integration is
accurate to 1e-6 rad per second (``docs/reliability.md``).

## Arguments
Any :class:`quatsync_env.SyncConfig` field as a keyword; ``max_cycles`` (= ``max_steps``);
``render_mode="rgb_array"`` or ``"human"`` (a matplotlib window showing every
``render_frame_interval``-th state at real time); ``state_dtype="float32"`` (default) or ``"float64"``
for :meth:`state` and ``state_space``. ``metadata["render_fps"]`` is ``1 / dt``: one frame per step
plays at real time. See ``docs/environment-conventions.md``.

## Version History
* v0: initial release.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from numpy.typing import NDArray
from pettingzoo import ParallelEnv

from .checks import check_action
from .config import SyncConfig
from .core import TERMINATION_REASON, ResetNeededError, Simulator, agent_name
from .front_end import RENDER_MODES, SimFrontEnd, state_space_for


def merge_max_cycles(max_cycles: Any, config: SyncConfig | None, overrides: dict[str, Any]) -> int:
    """PettingZoo's ``max_cycles`` keyword is the episode length ``max_steps``; both given must agree."""
    if isinstance(max_cycles, bool) or not isinstance(max_cycles, (int, np.integer)) or max_cycles < 1:
        raise ValueError(f"max_cycles must be a positive integer, got {max_cycles!r}")
    given = overrides.get("max_steps", config.max_steps if config is not None else None)
    if given is not None and given != max_cycles:
        raise ValueError(f"max_cycles={max_cycles} and max_steps={given} disagree; max_cycles is max_steps, give one")
    return int(max_cycles)


def observation_space_for(sim: Simulator) -> gymnasium.spaces.Box:
    """Per-agent observation Box (:meth:`quatsync_env.layout.ObsLayout.space`)."""
    return sim.layout.space(sim.config)


def per_agent_info(info: dict[str, NDArray], b: int, i: int) -> dict[str, Any]:
    """The info dict of agent ``i`` in copy ``b`` from the simulator's batched info arrays."""
    out: dict[str, Any] = {}
    for k, v in info.items():
        out[k] = (int(v[b, i]) if v.dtype.kind in "iu" else float(v[b, i])) if v.ndim == 2 else float(v[b])
    return out


def per_agent_infos(info: dict[str, NDArray], b: int) -> list[dict[str, Any]]:
    """``[per_agent_info(info, b, i) for i in range(N)]``, converting each array once (the step's hot path)."""
    keys = list(info)
    columns = []
    n = None
    for v in info.values():
        if v.ndim == 2:
            row = v[b]
            n = row.shape[0]
            columns.append(row.tolist() if v.dtype.kind in "iuf" else [float(x) for x in row.tolist()])
        else:
            columns.append(float(v[b]))
    if n is None:
        raise ValueError("info holds no per-agent (B, N) array")
    columns = [c if isinstance(c, list) else [c] * n for c in columns]
    return [dict(zip(keys, vals, strict=True)) for vals in zip(*columns, strict=True)]


class QuatSyncParallelEnv(SimFrontEnd, ParallelEnv):
    __doc__ = __doc__

    metadata = {"render_modes": RENDER_MODES, "name": "quatsync_v0", "render_fps": 100, "is_parallelizable": True}

    def __init__(
        self,
        config: SyncConfig | None = None,
        render_mode: str | None = None,
        state_dtype: str = "float32",
        max_cycles: int | None = None,
        **overrides: Any,
    ):
        if max_cycles is not None:
            overrides = {**overrides, "max_steps": merge_max_cycles(max_cycles, config, overrides)}
        self._setup(config, render_mode, state_dtype, overrides)
        self.possible_agents = [agent_name(i) for i in range(self.config.n_agents)]
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        obs_space = observation_space_for(self.sim)
        act_space = gymnasium.spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: act_space for a in self.possible_agents}
        self.state_space = state_space_for(self.config, self._state_dtype)

    # PettingZoo asks that these return the same object every call: the dicts hold one object per agent
    # (no functools.cache, which would keep every env ever asked alive)
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs = self.sim.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        self._has_reset = True
        self._human_frame()
        return self._obs_dict(obs), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]):
        if not self._has_reset:
            raise ResetNeededError("step() called before reset()")
        if not self.agents:
            raise ResetNeededError("step() called after the episode ended; call reset()")
        action = self._action_array(actions)
        obs, reward, truncated, info = self.sim.step(action)
        term = bool(self.sim.terminated[0])
        trunc = bool(truncated[0]) and not term
        observations = self._obs_dict(obs)
        # possible_agents is in index order, so zip replaces the per-agent indexing of _index
        rewards = dict(zip(self.possible_agents, reward[0].tolist(), strict=True))
        terminations = dict.fromkeys(self.agents, term)
        truncations = dict.fromkeys(self.agents, trunc)
        infos = dict(zip(self.possible_agents, per_agent_infos(info, 0), strict=True))
        if term:
            for d in infos.values():
                d["termination_reason"] = TERMINATION_REASON
        if trunc or term:
            self.agents = []
        self._human_frame()
        return observations, rewards, terminations, truncations, infos

    def _action_array(self, actions: dict[str, Any]) -> NDArray:
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict {{agent: action}}, got {type(actions).__name__}")
        unknown = sorted(set(actions) - set(self._index), key=str)
        if unknown:
            raise ValueError(f"actions for unknown agent(s) {unknown}; agents are {self.possible_agents}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions missing for agent(s) {missing}")
        if len(actions) == len(self.possible_agents):
            # fast path: one conversion for all agents; anything unusual falls through to the
            # per-agent loop below, which validates each action and names the bad one
            vals = [actions[a] for a in self.possible_agents]
            try:
                # arrays only: numpy would turn a list [0.5, True] into floats without a word
                arr = np.array(vals) if all(type(v) is np.ndarray for v in vals) else None
            except (TypeError, ValueError):
                arr = None
            if (
                arr is not None
                and arr.dtype.kind in "iuf"
                and arr.shape == (self.config.n_agents, 3)
                and np.isfinite(arr).all()
            ):
                return arr.astype(np.float64)[None]
        out = np.zeros((1, self.config.n_agents, 3))
        for a, act in actions.items():
            out[0, self._index[a]] = check_action(f"action for {a}", act, (3,))
        return out

    def _obs_dict(self, obs: NDArray) -> dict[str, NDArray]:
        return dict(zip(self.possible_agents, obs[0].astype(np.float32), strict=True))
