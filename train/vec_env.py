"""An SB3 ``VecEnv`` over the batched :class:`quatsync_env.core.Simulator`: one slot per (copy, agent).

Parameter sharing: every agent of every copy is one slot of the same vectorised environment, so a
single SB3 policy controls all of them. Slot ``k = copy * N + agent``. Observations are the
per-agent vectors of ``core.ObsLayout`` (float32, shape (n_copies * N, obs_dim)); actions are
normalised torques in [-1, 1] (3,) per slot; the reward of a slot is its agent's reward (the
``-dt * cost`` of ``quatsync_env.rewards``, per agent).

All N slots of a copy truncate together at the time limit (``config.horizon`` control periods):
``dones`` is True there, ``infos[k]["TimeLimit.truncated"] = True`` and
``infos[k]["terminal_observation"]`` holds the last observation, so PPO/SAC bootstrap the value
of the truncated state. A copy in which a body exceeds ``config.max_rate`` terminates:
``dones`` True, ``infos[k]["termination_reason"] = "max_rate"`` and no ``TimeLimit.truncated``.
The copy is then reset automatically (SB3 convention) and the returned observation is the first
of the next episode.

Seeding: ``seed(s)`` (what SB3 calls from ``PPO(..., seed=s)``) makes the next ``reset()`` reseed
copy ``b`` with ``s + b``; ``reset()`` without a prior ``seed()`` draws fresh entropy the first
time and otherwise continues each copy's generator (later auto-resets continue it too), so a run
is a deterministic function of its seed.

SuperSuit's ``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1`` is the usual alternative;
with SB3 2.9 it loses ``TimeLimit.truncated`` and cannot be seeded (checked), hence this adapter.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import gymnasium
import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn, VecEnvWrapper

from quatsync_env.checks import check_action
from quatsync_env.config import SyncConfig
from quatsync_env.core import TERMINATION_REASON, Simulator, check_seed
from quatsync_env.parallel_env import observation_space_for

from .features import error_scaled, feature_dim, frame_delta_space, scaled_action, with_frame_delta

_FLOAT32_MAX = float(np.finfo(np.float32).max)


class QuatSyncVecEnv(VecEnv):
    """SB3 VecEnv with ``n_copies * N`` slots over ``Simulator(config, n_envs=n_copies)``.

    Args:
        config: the scenario.
        n_copies: number B of independent environment copies (episodes run in lock step).
        seed: if given, the first ``reset()`` seeds copy ``b`` with ``seed + b``.
        render_mode: None or ``"rgb_array"`` (``get_images()`` returns one image per copy).
        action_scale: the slot action in [-1, 1] is multiplied by this before the simulator
            (torque = ``max_torque * action_scale * action``): a learner's torque authority.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        config: SyncConfig,
        n_copies: int,
        seed: int | None = None,
        render_mode: str | None = None,
        action_scale: float = 1.0,
    ) -> None:
        if not isinstance(config, SyncConfig):
            raise TypeError(f"config must be a SyncConfig, got {type(config).__name__}")
        if isinstance(n_copies, bool) or not isinstance(n_copies, (int, np.integer)) or n_copies < 1:
            raise ValueError(f"n_copies must be a positive integer, got {n_copies!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if not (isinstance(action_scale, (int, float, np.floating)) and 0 < action_scale <= 1):
            raise ValueError(f"action_scale must be in (0, 1], got {action_scale!r}")
        self.action_scale = float(action_scale)
        self.config = config
        self.sim = Simulator(config, n_envs=int(n_copies))
        self.n_copies = int(n_copies)
        self.n_agents = config.n_agents
        self.layout = self.sim.layout
        self.render_mode = render_mode
        obs_space = observation_space_for(self.sim)
        act_space = gymnasium.spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
        super().__init__(self.n_copies * self.n_agents, obs_space, act_space)
        self._base_seed: int | None = check_seed(seed)
        self._actions: NDArray | None = None
        self._renderers: dict[int, Any] = {}
        self._empty_infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        self.listeners: list[Any] = []
        """Objects told about every episode (``train.tb_metrics.SyncEpisodeTracker``): ``on_reset(sim, idx)``
        when copies ``idx`` (None: all) start an episode, ``on_step(action, info, ended)`` after each
        simulator step, before the ended copies are reset (``action`` (B, N, 3) as the simulator got it,
        ``info`` its batched info arrays, ``ended`` (B,) truncated or terminated)."""

    # ------------------------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Make the next ``reset()`` seed copy ``b`` with ``seed + b`` (None: fresh entropy)."""
        if seed is None:
            self._base_seed = None
            self.sim.seed(None)
            return [None] * self.num_envs
        self._base_seed = check_seed(seed)
        return [self._base_seed + k // self.n_agents for k in range(self.num_envs)]

    def _copy_options(self) -> dict[str, Any] | None:
        """Reset options set by ``set_options``; all N slots of a copy share one episode, so the
        options of slot ``copy * N`` apply (one dict for every copy is the usual case)."""
        opts = self._options[0] if self._options else {}
        return dict(opts) if opts else None

    def reset(self) -> NDArray:
        obs = self.sim.reset(seed=self._base_seed, options=self._copy_options())
        self._base_seed = None
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        for listener in self.listeners:
            listener.on_reset(self.sim, None)
        return self._flat(obs)

    def step_async(self, actions: NDArray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        B, N = self.n_copies, self.n_agents
        actions, self._actions = self._actions, None
        # exactly (slots, 3), real numbers: a transposed (3, slots) array of the same size is refused
        action = check_action("actions", actions, (self.num_envs, 3), finite=False).reshape(B, N, 3)
        if self.action_scale != 1.0:
            action = with_authority(action, self.action_scale)
        obs, reward, truncated, info = self.sim.step(action)
        terminated = self.sim.terminated.copy()  # sim.reset() below clears the reset copies' flags
        ended = truncated | terminated
        for listener in self.listeners:
            listener.on_step(action, info, ended)
        if reward.min() < -_FLOAT32_MAX or reward.max() > _FLOAT32_MAX:
            self._refuse_rewards(reward)
        rewards = reward.reshape(-1).astype(np.float32)  # as SB3's own VecEnvs and its buffers hold them
        dones = np.repeat(ended, N)
        # Building num_envs fresh dicts every step was most of the adapter's overhead over the bare core;
        # hand out shared empty dicts instead and rebuild them if anyone wrote into one (any() is cheap).
        if any(self._empty_infos):
            self._empty_infos = [{} for _ in range(self.num_envs)]
        infos: list[dict[str, Any]] = list(self._empty_infos)
        if ended.any():
            done_copies = np.flatnonzero(ended)
            terminal = obs[done_copies].astype(np.float32)  # (b', N, d), a copy: reset overwrites sim.obs
            for j, b in enumerate(done_copies):
                # a termination (max_rate) is a true end: no TimeLimit.truncated, so SB3 does not bootstrap
                extra = {"termination_reason": TERMINATION_REASON} if terminated[b] else {"TimeLimit.truncated": True}
                for i in range(N):
                    infos[b * N + i] = {"terminal_observation": terminal[j, i], **extra}
            obs = self.sim.reset(env_indices=done_copies)
            for listener in self.listeners:
                listener.on_reset(self.sim, done_copies)
        return self._flat(obs), rewards, dones, infos

    def _flat(self, obs: NDArray) -> NDArray:
        return obs.reshape(self.num_envs, -1).astype(np.float32)

    def _refuse_rewards(self, reward: NDArray) -> None:
        """A reward beyond float32 (SB3 stores rewards as float32: it would become +-inf there) is an error
        naming the reward weights, not a silent infinity."""
        cfg = self.config
        big = np.abs(reward).max()
        weights = {k: getattr(cfg, k) for k in ("w_attitude", "w_leader", "w_kinetic", "w_effort", "w_precision")}
        raise ValueError(
            f"a reward of magnitude {big:.3g} is beyond float32 range ({_FLOAT32_MAX:.3g}), in which "
            f"SB3 stores rewards; scale the reward weights down ({', '.join(f'{k}={v:g}' for k, v in weights.items())})"
        )

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    # ------------------------------------------------------------------------------------
    def get_images(self) -> Sequence[NDArray | None]:
        """One ``rgb_array`` image per copy (its N slots share one scene)."""
        if self.render_mode != "rgb_array":
            return [None] * self.n_copies
        from quatsync_env.render import Renderer

        out = []
        for b in range(self.n_copies):
            if b not in self._renderers:
                self._renderers[b] = Renderer(self.config)
            qd = self.sim.quat_d[b] if self.config.leader_follower else None
            out.append(self._renderers[b].draw(self.sim.quat[b], qd, t=float(self.sim.steps[b] * self.config.dt)))
        return out

    # ------------------------------------------------------------------------------------
    def _indices(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, (int, np.integer)):
            return [int(indices)]
        assert isinstance(indices, Iterable)
        return [int(i) for i in indices]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of this adapter (shared by every slot), or else of its Simulator."""
        idx = self._indices(indices)
        if attr_name in self.__dict__ or hasattr(type(self), attr_name):
            value = getattr(self, attr_name)
        elif hasattr(self.sim, attr_name):
            value = getattr(self.sim, attr_name)
        else:
            raise AttributeError(f"QuatSyncVecEnv has no attribute {attr_name!r}")
        return [value for _ in idx]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute shared by all slots (per-slot values are not meaningful: slots share
        one simulator); ``indices`` must be None or cover every slot."""
        idx = self._indices(indices)
        if sorted(idx) != list(range(self.num_envs)):
            raise ValueError(f"set_attr({attr_name!r}) must address every slot (slots share one Simulator), got {idx}")
        target = self.sim if (attr_name not in self.__dict__ and hasattr(self.sim, attr_name)) else self
        setattr(target, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any):
        """Call a method of the Simulator once and return its result for each addressed slot."""
        idx = self._indices(indices)
        method = getattr(self.sim, method_name, None)
        if method is None or not callable(method):
            raise AttributeError(f"Simulator has no method {method_name!r}")
        result = method(*method_args, **method_kwargs)
        return [result for _ in idx]

    def env_is_wrapped(self, wrapper_class: type[gymnasium.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._indices(indices)]


def with_authority(action: NDArray, action_scale: float) -> NDArray:
    """The action the simulator gets from a learner with torque authority ``action_scale``:
    ``action_scale * clip(action, -1, 1)`` (torque = ``max_torque * action_scale * action``)."""
    return action_scale * np.clip(action, -1.0, 1.0)


def residual_action(base: NDArray, correction: NDArray) -> NDArray:
    """Residual control: ``clip(base + correction, -1, 1)`` in float64 (the analytic law plus the learner's action)."""
    return np.clip(base + np.asarray(correction, dtype=np.float64), -1.0, 1.0)


def make_vec_env(
    config: SyncConfig,
    n_copies: int,
    seed: int | None = None,
    render_mode: str | None = None,
    action_scale: float = 1.0,
):
    """The parameter-sharing SB3 VecEnv: ``n_copies * config.n_agents`` slots, slot = copy * N + agent."""
    return QuatSyncVecEnv(config, n_copies, seed=seed, render_mode=render_mode, action_scale=action_scale)


class VecFrameDelta(VecEnvWrapper):
    """Append the finite difference ``(o_t - o_{t-1}) / dt`` to each observation: ``[o_t, delta_t]``.

    A fixed linear transform of a 2-frame stack (the same information, measurements only: still
    velocity-free), which spares the MLP learning to difference two nearly equal frames. The body
    vectors move at ``|omega x b| <= |omega|`` [rad/s], so the difference of the measurement parts
    is of the order of the body rate. ``delta = 0`` on the first step of an episode.
    """

    def __init__(self, venv: VecEnv, dt: float) -> None:
        space = venv.observation_space
        assert isinstance(space, gymnasium.spaces.Box)
        super().__init__(venv, observation_space=frame_delta_space(space, dt))
        self.dt = float(dt)
        self._prev: NDArray | None = None

    def reset(self) -> NDArray:
        obs = self.venv.reset()
        self._prev = obs.copy()
        return np.concatenate((obs, np.zeros_like(obs)), axis=-1)

    def step_wait(self) -> VecEnvStepReturn:
        obs, rew, done, infos = self.venv.step_wait()
        assert self._prev is not None, "reset() first"
        out = with_frame_delta(obs, self._prev, self.dt)
        for k in np.flatnonzero(done):
            term = infos[k].get("terminal_observation")
            if term is not None:
                infos[k]["terminal_observation"] = with_frame_delta(term, self._prev[k], self.dt)
            out[k, obs.shape[-1] :] = 0.0
        self._prev = obs.copy()
        return out, rew, done, infos


class VecErrorScaling(VecEnvWrapper):
    """Error-scaled features and actions (:mod:`train.features`) over a :class:`VecFrameDelta` stack.

    Observations become :func:`train.features.error_scaled` features; the policy's action ``a`` in
    [-1, 1] is applied as ``clip(gain * s * a, -1, 1)`` with the scale ``s`` of the observation it was
    chosen from. Terminal observations are transformed the same way.
    """

    def __init__(self, venv: VecEnv, layout: Any, params: Any) -> None:
        self.layout = layout
        self.params = params
        n = feature_dim(layout)
        space = gymnasium.spaces.Box(-1.0, 1.0, (n,), dtype=np.float32)  # every feature is in [-1, 1]
        super().__init__(venv, observation_space=space)
        self._scale: NDArray | None = None

    def _transform(self, aug: NDArray) -> tuple[NDArray, NDArray]:
        return error_scaled(aug, self.layout, self.params)

    def reset(self) -> NDArray:
        feats, self._scale = self._transform(self.venv.reset())
        return feats

    def step_async(self, actions: NDArray) -> None:
        assert self._scale is not None, "reset() first"
        a = check_action("actions", actions, (self.num_envs, 3), finite=False)  # not coerced by the scaling
        self.venv.step_async(scaled_action(a, self._scale, self.params))

    def step_wait(self) -> VecEnvStepReturn:
        obs, rew, done, infos = self.venv.step_wait()
        feats, self._scale = self._transform(obs)
        for k in np.flatnonzero(done):
            term = infos[k].get("terminal_observation")
            if term is not None:
                infos[k]["terminal_observation"] = self._transform(term)[0]
        return feats, rew, done, infos


class VecResidual(VecEnvWrapper):
    """Residual control: the applied action is ``clip(base(obs) + a, -1, 1)``, where ``base`` is an analytic
    policy (``act_batch``/``reset``, e.g. :class:`baselines.VelocityFreeController`) run on the simulator's
    raw observations and ``a`` the learner's action (a learned correction of the analytic law).

    Wraps a :class:`QuatSyncVecEnv` (optionally under :class:`VecMonitor`); the base policy's internal
    state (the paper's auxiliary quaternions) restarts with each copy's episode.
    """

    def __init__(self, venv: VecEnv, base: Any) -> None:
        super().__init__(venv)
        self.base = base
        self._sim = venv.unwrapped.sim

    def reset(self) -> NDArray:
        obs = self.venv.reset()
        self.base.reset()
        return obs

    def step_async(self, actions: NDArray) -> None:
        B, N = self._sim.n_envs, self._sim.n_agents
        correction = check_action("actions", actions, (B * N, 3), finite=False)  # exactly (slots, 3)
        base = self.base.act_batch(self._sim.obs).reshape(B * N, 3)
        self.venv.step_async(residual_action(base, correction))

    def step_wait(self) -> VecEnvStepReturn:
        obs, rew, done, infos = self.venv.step_wait()
        if done.any():
            N = self._sim.n_agents
            self.base.reset(np.flatnonzero(done.reshape(-1, N).any(axis=1)))
        return obs, rew, done, infos
