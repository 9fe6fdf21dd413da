"""A trained SB3 policy from a run folder, acting on raw simulator observations: :class:`LoadedPolicy`.

It is called exactly as the analytic baselines are (:mod:`baselines.controllers`): ``policy(obs_dict)``
(``{agent: obs}`` -> ``{agent: action}``, the PettingZoo loop), ``policy.act_batch(obs)`` ((B, N, obs_dim) ->
(B, N, 3)) and ``policy.reset()``. The model is named by a run folder and a model spec, ``RUN``,
``RUN::best``, ``RUN::final`` or ``RUN::pretrained`` (:func:`train.common.model_spec`).

The observation transforms are the training ones, not copies: the raw observations are fed into the
same wrapper stack :func:`train.common.build_env` builds (:class:`train.vec_env.VecFrameDelta`,
:class:`train.vec_env.VecErrorScaling`, SB3's ``VecFrameStack`` and the run's frozen ``VecNormalize``),
standing on an :class:`ObservationFeed` instead of the simulator; the policy's action goes back down the
same stack (the error scaling's action map) before the run's torque authority is applied.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from baselines.controllers import check_observation_dict, observation_rows
from quatsync_env.config import SyncConfig
from quatsync_env.core import ObsLayout, agent_name

from .common import (
    SPEC_SEP,
    error_scaling_of,
    model_files,
    model_spec,
    read_config_json,
    residual_base,
    set_torch_threads,
    subnormals_flushed,
)
from .vec_env import VecErrorScaling, VecFrameDelta, residual_action, with_authority


class ObservationFeed(VecEnv):
    """The bottom of a :class:`LoadedPolicy`'s wrapper stack: a VecEnv whose observations are handed in.

    Set :attr:`obs` (n_slots, obs_dim) float32 before ``reset()``/``step_wait()``; slots marked in
    :attr:`starts` begin a new episode at the next ``step_wait()`` (reported as done, with the
    observation as their ``terminal_observation`` so the wrappers restart them without a warning).
    The action that reaches the feed (after the wrappers' action maps) is kept in :attr:`action`.
    """

    def __init__(self, n_slots: int, obs_dim: int) -> None:
        space = gymnasium.spaces.Box(-np.inf, np.inf, (obs_dim,), dtype=np.float32)
        self.render_mode = None
        super().__init__(n_slots, space, gymnasium.spaces.Box(-1.0, 1.0, (3,), dtype=np.float32))
        self.obs = np.zeros((n_slots, obs_dim), dtype=np.float32)
        self.starts = np.zeros(n_slots, dtype=bool)
        self.action: NDArray | None = None
        self._rewards = np.zeros(n_slots, dtype=np.float32)

    def reset(self) -> NDArray:
        self.starts[:] = False
        return self.obs

    def step_async(self, actions: NDArray) -> None:
        self.action = actions

    def step_wait(self) -> VecEnvStepReturn:
        dones = self.starts.copy()
        self.starts[:] = False
        empty: dict[str, Any] = {}
        infos = [empty] * self.num_envs  # only the done slots' dicts are read or written by the wrappers
        for k in np.flatnonzero(dones):
            infos[k] = {"terminal_observation": self.obs[k]}
        return self.obs, self._rewards, dones, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any):
        raise AttributeError(f"ObservationFeed has no environment method {method_name!r}")

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


class LoadedPolicy:
    """A trained SB3 policy from a run folder, acting on raw simulator observations, with the baselines' interface.

    - ``policy(observations)``: dict ``{agent_name: obs (obs_dim,)}`` -> dict ``{agent_name: action (3,)}``, one
      control period (needs ``n_envs == 1`` and every agent: the frame difference and stack are per agent);
    - ``policy.act_batch(obs)``: ``obs`` (B, N, obs_dim) -> actions (B, N, 3) in ``[-action_bound, action_bound]``;
    - ``policy.reset(env_indices=None)``: start new episodes (the frame stack, the frame difference, the LSTM
      state and a residual law's state).

    ``run_dir`` is a run folder or a model spec ``RUN::best|final|pretrained`` (:func:`train.common.model_spec`;
    ``which`` names the model instead, and must agree with a spec's). ``which`` None (the default): the best model,
    or the final one for a run trained without periodic evaluation; a named model that is missing or cannot be
    loaded is a ``ValueError`` naming the file (:func:`train.common.model_files`). :attr:`model_path` is the file
    loaded and :attr:`spec` says it in one line.

    Applies the run's frame difference, error scaling (:mod:`train.features`), frame stack and observation
    normalisation (frozen VecNormalize statistics) through the training wrappers themselves (see the module
    docstring), and carries the LSTM state of a recurrent policy. Deterministic actions (the Gaussian mean,
    clipped to [-1, 1]); a residual run adds its analytic law (``train.common.RESIDUAL_BASES``), and the
    result is scaled by the run's ``action_scale`` (:attr:`action_bound`). :attr:`last_features` is the
    policy's input of the last step.

    ``torch_threads`` (default 1) is applied with :func:`train.common.set_torch_threads` (None leaves torch's
    thread count alone). Subnormals are flushed while the model loads and acts only
    (:func:`train.common.subnormals_flushed`): the caller's numpy and physics round as before.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        which: str | None = None,
        n_envs: int = 1,
        device: str = "cpu",
        n_agents: int | None = None,
        torch_threads: int | None = 1,
    ):
        path, spec_which = model_spec(run_dir)
        if spec_which is not None and which is not None and spec_which != which:
            raise ValueError(f"model {str(run_dir)!r} names {spec_which!r}, which={which!r} another model")
        which = spec_which if spec_which is not None else which
        if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
        self.run_dir = Path(path)
        model_path, vn_path = model_files(self.run_dir, which)  # checked before anything is built
        self.which = which if which is not None else ("best" if model_path.name.startswith("best") else "final")
        self.model_path = model_path
        """The model zip loaded."""
        if torch_threads is not None:
            # one thread: a small MLP on a few hundred rows is fastest so, and on a loaded 2-core machine
            # torch's default (one thread per core) made each linear/tanh call 10-20x slower (spinning threads)
            set_torch_threads(int(torch_threads), flush=False)
        meta = read_config_json(self.run_dir)
        self.meta = meta
        self.algo = meta["algo"]
        args = meta["args"]
        self.frame_stack = int(args.get("frame_stack", 1))
        self.recurrent = bool(args.get("recurrent", False))
        self.frame_diff = bool(args.get("frame_diff", False))
        self.action_scale = float(args.get("action_scale", 1.0))
        self.error_scaling = error_scaling_of(args)
        self.config = SyncConfig.from_dict(meta["sync_config"])
        self.layout = ObsLayout.from_config(self.config)
        self.residual = args.get("residual")
        # one shared per-agent policy: it can drive another network size with the same observation layout
        self.n_agents = self.config.n_agents if n_agents is None else int(n_agents)
        self.n_envs = int(n_envs)
        self.agent_names = [agent_name(i) for i in range(self.n_agents)]
        self._index = {a: i for i, a in enumerate(self.agent_names)}
        self._base = None
        if self.residual is not None:
            if self.n_agents != self.config.n_agents:
                raise ValueError(
                    f"residual model {str(self.run_dir)!r} drives its analytic law ({self.residual}) on its own "
                    f"{self.config.n_agents}-agent scenario, not {self.n_agents} agents"
                )
            self._base = residual_base(
                self.residual, self.config, n_envs, args.get("scenario"), meta.get("residual_params")
            )
        cls = self._algo_class()
        with subnormals_flushed():
            self.model = cls.load(str(model_path), device=device)
        self._build_stack(vn_path)
        self.last_features: NDArray | None = None
        self.reset()

    @property
    def spec(self) -> str:
        """``RUN::which -> RUN/<model>.zip``: which model this is and the file it came from."""
        return f"{self.run_dir}{SPEC_SEP}{self.which} -> {self.model_path}"

    def __repr__(self) -> str:
        return f"LoadedPolicy({self.spec}, n_envs={self.n_envs}, n_agents={self.n_agents})"

    @property
    def action_bound(self) -> float:
        """The largest ``|action|`` this policy outputs: the run's ``action_scale`` (saturation is counted there)."""
        return self.action_scale

    def _build_stack(self, vn_path: Path | None) -> None:
        """The run's observation wrappers over an :class:`ObservationFeed` (as :func:`train.common.build_env`)."""
        from stable_baselines3.common.vec_env import VecFrameStack, VecNormalize

        frame = self.model.observation_space.shape[0] // self.frame_stack  # one (delta-augmented) frame
        self.obs_dim = frame // 2 if self.frame_diff else frame
        if self.error_scaling is not None:
            self.obs_dim = self.layout.dim
        self._feed = ObservationFeed(self.n_envs * self.n_agents, self.obs_dim)
        stack: VecEnv = self._feed
        if self.frame_diff:
            stack = VecFrameDelta(stack, self.config.dt)
        self._scaling = None
        if self.error_scaling is not None:
            stack = self._scaling = VecErrorScaling(stack, self.layout, self.error_scaling)
        if self.frame_stack > 1:
            stack = VecFrameStack(stack, n_stack=self.frame_stack)
        self.obs_rms = None
        if vn_path is not None:
            vn = VecNormalize.load(str(vn_path), stack)
            if vn.norm_obs:
                vn.training = False
                vn.norm_reward = False
                stack = vn
                self.obs_rms = vn.obs_rms
        self._stack = stack

    def _algo_class(self):
        if self.algo == "ppo" and self.recurrent:
            from sb3_contrib import RecurrentPPO

            return RecurrentPPO
        if self.algo == "ppo":
            from stable_baselines3 import PPO

            return PPO
        if self.algo == "sac":
            from stable_baselines3 import SAC

            return SAC
        raise ValueError(f"unknown algo {self.algo!r} in {self.run_dir}/config.json")

    def reset(self, env_indices: NDArray | None = None) -> None:
        """Start new episodes (all copies by default): clears the frame stack, the frame difference and
        the LSTM state of those copies (and the residual law's state)."""
        if self._base is not None:
            self._base.reset(env_indices)
        n = self.n_envs * self.n_agents
        if env_indices is None:
            self._fresh = True  # the next act_batch resets the whole stack
            self._starts = np.ones(n, dtype=bool)
            self._lstm = None
        else:
            slots = (np.asarray(env_indices)[:, None] * self.n_agents + np.arange(self.n_agents)).ravel()
            self._feed.starts[slots] = True
            self._starts[slots] = True

    def __call__(self, observations: dict[str, Any]) -> dict[str, NDArray]:
        """Dict form, as a baseline's: ``{agent_name: obs (obs_dim,)}`` -> ``{agent_name: action (3,)}`` (float64,
        one control period) for the one environment copy (``n_envs == 1``); every agent's observation is needed
        (the frame difference and stack are per agent, so no agent may skip a step)."""
        check_observation_dict(observations, self.n_envs, self.agent_names)
        rows = observation_rows(observations, self.agent_names, self.obs_dim)
        act = np.asarray(self.act_batch(rows[None]), dtype=np.float64)
        return {a: act[0, k] for k, a in enumerate(self.agent_names)}

    def act_batch(self, obs: NDArray) -> NDArray:
        """(B, N, obs_dim) raw observations -> (B, N, 3) actions in [-action_bound, action_bound]."""
        obs = np.asarray(obs)
        if obs.shape != (self.n_envs, self.n_agents, self.obs_dim):
            raise ValueError(f"obs must have shape ({self.n_envs}, {self.n_agents}, {self.obs_dim}), got {obs.shape}")
        if not np.all(np.isfinite(obs)):
            raise ValueError("observations must be finite")
        B, N, d = obs.shape
        self._feed.obs = obs.reshape(B * N, d).astype(np.float32)
        if self._fresh:
            x = self._stack.reset()
            self._fresh = False
        else:
            x = self._stack.step_wait()[0]
        self.last_features = x
        with subnormals_flushed():  # fast near synchronisation; the caller's numpy rounds as before after
            if self.recurrent:
                act, self._lstm = self.model.predict(
                    x, state=self._lstm, episode_start=self._starts, deterministic=True
                )
            else:
                act, _ = self.model.predict(x, deterministic=True)
        self._starts[:] = False
        act = np.clip(act, -1.0, 1.0)
        self._stack.step_async(act)  # down the stack: the error scaling's action map, if any
        act = np.asarray(self._feed.action).reshape(B, N, 3)
        if self._base is not None:
            act = residual_action(self._base.act_batch(obs), act)
        return with_authority(act, self.action_scale)
