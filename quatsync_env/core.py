"""The batched simulator: ``B`` environments x ``N`` agents, shared by every front end.

The state is :class:`~quatsync_env.pipeline.State`, one array per field of
:data:`~quatsync_env.pipeline.STATE_FIELDS` (:mod:`quatsync_env.state`): ``quat`` (B, N, 4) scalar-last,
``omega`` (B, N, 3) [rad/s], ``quat_d`` (B, 4) (the leader's reference; identity and unused in
leaderless mode), and whatever field a stage registers; allocation, reset, reset options and the
global :meth:`Simulator.state` follow from those descriptions. ``steps`` (B,). Each environment copy
owns its own ``np.random.Generator`` (seeded ``seed + b`` like SB3's ``VecEnv.seed``), so copy ``b``
of a batch is bit-identical to a single environment seeded ``seed + b``.

The step itself is :mod:`quatsync_env.pipeline` (the stages in order, written once, compiled); this
class holds the state, draws each copy's random inputs, validates what users pass in, and keeps the
tables the stages read (all linear in agents + edges). The observation layout is
:class:`~quatsync_env.layout.ObsLayout`.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import _jit, pipeline, so3
from .channel import Channel
from .checks import as_real_array, check_action, check_omega, check_quaternions
from .config import SyncConfig
from .layout import ObsLayout
from .measurements import body_vectors
from .pipeline import LEADER_METRICS, STATE_FIELDS, Frame, Inputs, Metrics, Outputs, Rewards, State, Static, Work
from .plant import Plant
from .rewards import precision_term

__all__ = ["ObsLayout", "ResetNeededError", "Simulator", "agent_name", "check_seed"]

RESET_OPTION_KEYS = tuple(STATE_FIELDS)
"""The reset options: one per state field (refused for a field the scenario does not have)."""
TERMINATION_REASON = "max_rate"
"""``infos[...]["termination_reason"]`` of an episode ended because a body exceeded ``config.max_rate``."""
MAX_OBS_ENTRIES = 2**29
"""Largest ``n_envs * n_agents * obs_dim``: each float64 observation array is then 4 GiB."""


class ResetNeededError(RuntimeError, ValueError):
    """``step()`` before ``reset()`` (or after the episode ended).

    A ``RuntimeError`` as in Gymnasium's wrappers, and a ``ValueError`` like every other bad input here,
    so either ``except`` clause catches it.
    """


def check_seed(seed: Any) -> int | None:
    """A seed is None or a non-negative int (numpy integers too); 1.5, "7" and True are refused."""
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be None or a non-negative integer, got {seed!r}")
    return int(seed)


def agent_name(i: int) -> str:
    return f"agent_{i}"


class Simulator:
    """Batched rigid-body network with the paper's measurement model.

    Args:
        config: the scenario.
        n_envs: number B of independent environment copies.

    The stages run compiled (numba is a dependency; :attr:`backend` ``"numba"``); the same stage
    functions run as plain Python when numba is missing or ``NUMBA_DISABLE_JIT=1`` (``"python"``).
    """

    def __init__(self, config: SyncConfig, n_envs: int = 1) -> None:
        if not isinstance(config, SyncConfig):
            raise TypeError(f"config must be a SyncConfig, got {type(config).__name__}")
        if isinstance(n_envs, (bool, np.bool_)) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
        size = int(n_envs) * config.n_agents * ObsLayout.from_config(config).dim
        if size > MAX_OBS_ENTRIES:
            raise ValueError(
                f"n_envs = {n_envs} x {config.n_agents} agents x {ObsLayout.from_config(config).dim} observation "
                f"entries = {size:.3g} exceeds {MAX_OBS_ENTRIES:.3g} ({8 * MAX_OBS_ENTRIES / 2**30:.0f} GiB per array)"
            )
        self.backend = "numba" if _jit.COMPILED else "python"
        """How the stages run: ``"numba"`` (compiled) or ``"python"``."""
        self.config = config
        self.n_envs = int(n_envs)
        self.graph = config.graph_obj
        self.n_agents = config.n_agents
        self.layout = ObsLayout.from_config(config)
        self.obs_dim = self.layout.dim
        self.horizon = config.horizon
        B, N, m = self.n_envs, self.n_agents, config.n_vectors
        self._params = pipeline.parameters(config)
        self._offsets = pipeline.offsets(config)
        self.inertia = self._params.inertia
        self.inertia_inv = self._params.inertia_inv
        self.channel = Channel(config, B)
        self.plant = Plant(config, B)
        self._active = {name: f.active(config) for name, f in STATE_FIELDS.items()}
        self._state = State(**{name: f.at_rest(B, config) for name, f in STATE_FIELDS.items()})
        # the fields the step writes into fresh arrays (an inactive one stays at rest, in place)
        self._fresh = tuple(f.stepped and self._active[name] for name, f in STATE_FIELDS.items())
        self._quat_d0 = self.quat_d.copy()  # Q_d at the start of each copy's episode (moving reference)
        self.steps = np.zeros(B, dtype=np.int64)
        self.terminated = np.zeros(B, dtype=bool)
        """(B,) True for a copy in which some body exceeded ``config.max_rate``; it coasts torque-free
        (its actions are ignored, no disturbance acts) until it is reset."""
        self._any_terminated = False
        self._peak_rate = 0.0  # largest |omega_i| over all copies after the last step
        self.obs: NDArray = np.zeros((B, N, self.obs_dim))
        self._rngs: list[np.random.Generator] | None = None
        self._has_reset = np.zeros(B, dtype=bool)
        self._all_reset = False
        self._noisy = config.measurement_noise_std > 0.0
        self._biased = config.measurement_bias_std > 0.0
        self._noise = np.zeros((B, N, m, 3) if self._noisy else (1, 1, 1, 3))
        self.bias = np.zeros((B, N, m, 3) if self._biased else (1, 1, 1, 3))
        """(B, N, m, 3) this episode's sensor bias per agent and vector (a zero (1, 1, 1, 3) array without
        ``measurement_bias_std``)."""
        exact = np.zeros((B, N, m, 3))
        measured = np.zeros((B, N, m, 3)) if (self._noisy or self._biased) else exact
        work = Work(exact=exact, measured=measured, ref_b=np.zeros((B, 1, m, 3)))
        self._action = np.zeros((B, N, 3))  # the action of the step being taken (validated, copied in)
        inputs = Inputs(
            action=self._action, steps=self.steps, coast=self.terminated, disturbance=self.plant.torque,
            noise=self._noise, bias=self.bias,
        )  # fmt: skip
        # every array the step reads besides the state is updated in place, so this is built once
        self._static = pipeline.plain(
            Static(params=self._params, layout=self._offsets, inputs=inputs, links=self.channel.links, work=work)
        )
        self._n_rewards, self._n_metrics = len(Rewards._fields), len(Metrics._fields)
        self._reward_row = Rewards._fields.index("reward")
        self._out_specs = pipeline.output_specs(B, N, self.obs_dim)
        self._obs_row, self._clipped_row = Outputs._fields.index("obs"), Outputs._fields.index("clipped")
        # info's entries: (key, 0 for a Rewards row or 1 for a Metrics row, the row), in the order of step()'s doc
        leader = [(k, 1, Metrics._fields.index(k)) for k in LEADER_METRICS] if config.leader_follower else []
        terms = [(k, 0, i) for i, k in enumerate(Rewards._fields) if k != "reward"]
        copy = [(k, 1, i) for i, k in enumerate(Metrics._fields) if k not in LEADER_METRICS]
        self._info_rows = leader + terms + copy
        # draws per step come from the copies' generators only when some stage needs them
        self._draws = self._noisy or config.disturbance_std > 0.0 or self.channel.active
        self._draws = self._draws or (config.switching_edges is not None and config.switch_mode == "random")

    # ----------------------------------------------------------------------------------------
    @property
    def fields(self) -> State:
        """The current state, one array per field of :data:`~quatsync_env.pipeline.STATE_FIELDS`
        (the arrays themselves: writing into them changes the state)."""
        return self._state

    @property
    def quat(self) -> NDArray:
        """(B, N, 4) each body's attitude ``Q_i``, scalar last."""
        return self._state.quat

    @property
    def omega(self) -> NDArray:
        """(B, N, 3) each body's rate [rad/s]."""
        return self._state.omega

    @property
    def quat_d(self) -> NDArray:
        """(B, 4) the leader's reference ``Q_d`` (identity in leaderless mode)."""
        return self._state.quat_d

    # ----------------------------------------------------------------------------------------
    # seeding and reset
    def seed(self, seed: int | None) -> None:
        """Re-create every copy's generator: copy ``b`` gets ``seed + b`` (``None``: fresh entropy)."""
        seed = check_seed(seed)
        if seed is None:
            self._rngs = [np.random.default_rng(s) for s in np.random.SeedSequence().spawn(self.n_envs)]
        else:
            self._rngs = [np.random.default_rng(int(seed) + b) for b in range(self.n_envs)]

    @property
    def rngs(self) -> list[np.random.Generator]:
        if self._rngs is None:
            self.seed(None)
        assert self._rngs is not None
        return self._rngs

    def reset(
        self,
        seed: int | None = None,
        env_indices: NDArray | list[int] | None = None,
        options: dict[str, Any] | None = None,
    ) -> NDArray:
        """Draw new initial conditions for the selected copies (all by default).

        Args:
            seed: if given, reseed before drawing (all copies: ``seed + b``; with ``env_indices``
                only those copies, ``seed + k`` for the k-th listed index).
            env_indices: copies to reset.
            options: a value per state field (:data:`RESET_OPTION_KEYS`) overrides this episode's draw
                for every selected copy: ``quat`` (N, 4), ``omega`` (N, 3) [rad/s], ``quat_d`` (4,) (in
                leader-follower mode), and each registered field's (:mod:`quatsync_env.state`).
        Returns:
            the observations of all copies, shape (B, N, obs_dim).
        """
        cfg = self.config
        idx = self.check_env_indices(env_indices)
        seed = check_seed(seed)
        if idx.size == 0:  # nothing to reset (e.g. no copy ended this step)
            self._check_options(options)
            return self.obs
        if seed is not None:
            if env_indices is None:
                self.seed(seed)
            else:
                rngs = self.rngs
                for k, b in enumerate(idx):
                    rngs[b] = np.random.default_rng(int(seed) + k)
        opts = self._check_options(options)
        rngs = self.rngs
        N = self.n_agents
        for b in idx:
            rng = rngs[b]
            for (name, f), arr in zip(STATE_FIELDS.items(), self._state, strict=True):
                value = f.initial(cfg, rng)  # drawn even when an option overrides it (the same stream)
                arr[b] = opts.get(name, value)
            if self._biased:
                self.bias[b] = cfg.measurement_bias_std * rng.standard_normal((N, cfg.n_vectors, 3))
        self._quat_d0[idx] = self.quat_d[idx]
        self.steps[idx] = 0
        self.terminated[idx] = False
        self._any_terminated = bool(self.terminated.any())
        self._has_reset[idx] = True
        self._all_reset = bool(self._has_reset.all())
        self.channel.schedule(self.steps, self.rngs, idx)
        self._observe(idx)
        return self.obs

    def _check_options(self, options: dict[str, Any] | None) -> dict[str, NDArray]:
        if options is None:
            return {}
        if not isinstance(options, dict):
            raise ValueError(f"reset options must be a dict, got {type(options).__name__}")
        unknown = sorted(set(options) - set(RESET_OPTION_KEYS))
        if unknown:
            # Not an error: PettingZoo's own api test passes arbitrary options, and Gymnasium treats
            # options as env-specific. A typo should still be visible.
            warnings.warn(
                f"ignoring unknown reset option(s) {unknown}; known options are {list(RESET_OPTION_KEYS)}",
                stacklevel=3,
            )
        out: dict[str, NDArray] = {}
        for name, f in STATE_FIELDS.items():
            if options.get(name) is None:
                continue
            if not self._active[name]:
                raise ValueError(f"options[{name!r}] is only meaningful {f.needs}")
            out[name] = f.check(f"options[{name!r}]", options[name], self.config)
        return out

    def set_state(
        self,
        quat: NDArray | None = None,
        omega: NDArray | None = None,
        quat_d: NDArray | None = None,
        env_indices: NDArray | list[int] | None = None,
    ) -> NDArray:
        """Overwrite the state of selected copies (for analysis and tests); returns fresh observations.

        With a delaying or lossy channel the selected copies' channels restart: every slot then holds
        its neighbour's current report."""
        idx = self.check_env_indices(env_indices)
        if idx.size == 0:
            return self.obs
        N = self.n_agents
        if quat is not None:
            q = np.broadcast_to(as_real_array("quat", quat), (len(idx), N, 4))
            self.quat[idx] = [check_quaternions("quat", x, (N, 4)) for x in q]
        if omega is not None:
            w = np.broadcast_to(as_real_array("omega", omega), (len(idx), N, 3))
            self.omega[idx] = [check_omega("omega", x, N, self.config.max_rate) for x in w]
        if quat_d is not None:
            self.quat_d[idx] = quat_d
            if self.plant.moving_reference:  # the episode's Q_d(0) that gives this Q_d now
                back = so3.exp_map(-0.5 * (self.steps[idx] * self.config.dt)[:, None] * self.config.quat_d_rate)
                self._quat_d0[idx] = so3.quat_mul(self.quat_d[idx], back)
            else:
                self._quat_d0[idx] = self.quat_d[idx]
        self._observe(idx)
        return self.obs

    # ----------------------------------------------------------------------------------------
    # stepping
    def step(self, action: NDArray) -> tuple[NDArray, NDArray, NDArray, dict[str, NDArray]]:
        """Apply normalised actions in [-1, 1] (scaled by ``max_torque``) for one control period.

        Args:
            action: (B, N, 3); values outside [-1, 1] are clipped and counted in ``info["clipped"]``.
        Returns:
            ``obs`` (B, N, obs_dim), ``reward`` (B, N), ``truncated`` (B,) bool and ``info``: a dict
            of arrays, per agent (B, N): ``reward_attitude``, ``reward_leader``, ``reward_kinetic``,
            ``reward_effort`` (they sum to the reward), ``reward_precision`` when ``w_precision > 0`` (then
            added to the reward too), ``clipped``; per copy (B,):
            ``max_edge_angle_deg``, ``max_omega`` [rad/s] and, in leader-follower mode,
            ``leader_angle_deg`` and ``max_angle_to_ref_deg``.

        Termination: afterwards :attr:`terminated` (B,) is True for each copy in which some body's rate
        ``|omega_i|`` exceeds ``config.max_rate``; such a copy coasts torque-free (its actions are
        ignored, its state stays finite) until it is reset. The front ends end its episode.
        """
        if not self._all_reset:
            missing = np.flatnonzero(~self._has_reset)
            raise ResetNeededError(f"step() called before reset() (environment copies {missing.tolist()})")
        np.copyto(self._action, self.check_action(action))
        if self._any_terminated:
            self._action[self.terminated] = 0.0
        out = self._step()
        if self.config.w_precision > 0.0:
            self._add_precision(out[1], out[3])
        # eq:followersb has no bound on the rate: above max_rate the episode ends (docs/reliability.md)
        if self._peak_rate > self.config.max_rate:
            self.terminated |= out[3]["max_omega"] > self.config.max_rate
            self._any_terminated = True
        return out

    def _add_precision(self, reward: NDArray, info: dict[str, NDArray]) -> None:
        """The optional precision stage (``w_precision > 0``, :func:`~quatsync_env.rewards.precision_term`):
        adds ``info["reward_precision"]`` (B, N) to ``info`` and to ``reward`` in place (the team mean of it
        with ``shared_reward``)."""
        cfg = self.config
        cost = (info["reward_attitude"] + info["reward_leader"] + info["reward_kinetic"]) / -cfg.dt
        prec = cfg.dt * cfg.w_precision * precision_term(np.maximum(cost, 0.0), cfg.precision_eps)
        info["reward_precision"] = prec
        reward += prec.mean(axis=-1, keepdims=True) if cfg.shared_reward else prec

    def _draw_noise(self, idx: NDArray | range) -> None:
        if self._noisy:
            shape = self._noise.shape[1:]
            rngs = self.rngs
            for b in idx:
                self._noise[b] = rngs[b].standard_normal(shape)

    def _step(self) -> tuple[NDArray, NDArray, NDArray, dict[str, NDArray]]:
        """:meth:`step` after validation (the action in ``self._action``): the random inputs of the stages,
        then the pipeline.

        Per copy the draws come in this order: disturbance, measurement noise, link jitter, losses,
        random switching (each only when configured)."""
        B = self.n_envs
        rngs = self.rngs if self._draws else []
        if self.plant.disturbed:
            self.plant.draw(rngs)  # into plant.torque, which the stages read
        self.steps += 1
        before = self._state
        after = State._make([np.empty(a.shape) if fresh else a for a, fresh in zip(before, self._fresh, strict=True)])
        if self.plant.moving_reference:
            after = after._replace(quat_d=self.plant.reference(self._quat_d0, self.steps))
        self._draw_noise(range(B))
        ch = self.channel
        if ch.active:
            ch.draw(rngs)
        ch.schedule(self.steps, rngs)
        # fresh outputs every step (a caller may keep the last step's): the reward terms and the metrics
        # as rows of one array each, as plain tuples in their containers' field order
        rewards = np.empty((self._n_rewards, B, self.n_agents))
        metrics = np.zeros((self._n_metrics, B))
        out: tuple[NDArray, ...] = tuple([np.empty(shape, dt) for shape, dt in self._out_specs])  # Outputs' fields
        frame = Frame(before=tuple(before), after=tuple(after), rewards=rewards, metrics=metrics, out=out)
        self._peak_rate = pipeline.step(self._static, frame)
        self._state = after
        self.obs = obs = out[self._obs_row]
        parts = (rewards, metrics)
        info = {key: parts[c][row] for key, c, row in self._info_rows}
        info["clipped"] = out[self._clipped_row]
        truncated = self.steps >= self.horizon
        return obs, rewards[self._reward_row], truncated, info

    def check_env_indices(self, env_indices: Any) -> NDArray:
        """``env_indices`` as an int64 array of distinct copies in [0, B); None means all copies."""
        if env_indices is None:
            return np.arange(self.n_envs)
        idx = np.asarray(env_indices)
        if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
            raise ValueError(f"env_indices must be a 1-D sequence of integer copy indices, got {env_indices!r}")
        idx = idx.astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self.n_envs):
            raise ValueError(f"env_indices must lie in [0, {self.n_envs - 1}], got {env_indices!r}")
        if np.unique(idx).size != idx.size:
            raise ValueError(f"env_indices must be distinct, got {env_indices!r}")
        return idx

    def check_action(self, action: Any) -> NDArray:
        """Validate a (B, N, 3) action array: shape, real numbers, finite (naming the bad agent)."""
        multi = self.n_envs > 1

        def where(bi: tuple[int, ...]) -> str:
            return f" for {agent_name(bi[1])}" + (f" of environment copy {bi[0]}" if multi else "")

        return check_action("action", action, (self.n_envs, self.n_agents, 3), where)

    # ----------------------------------------------------------------------------------------
    def measurements(self, env_indices: NDArray | None = None) -> NDArray:
        """Exact body vectors ``b_i^l = R_i^T a_l``, shape (B', N, m, 3)."""
        q = self.quat if env_indices is None else self.quat[env_indices]
        return body_vectors(q, self.config.ref_vectors)

    def reference_vectors(self, env_indices: NDArray | None = None) -> NDArray:
        """The leader's reference vectors ``b_d^l = R_d^T a_l`` (``l2``), shape (B', m, 3)."""
        qd = self.quat_d if env_indices is None else self.quat_d[env_indices]
        return body_vectors(qd, self.config.ref_vectors)

    def _observe(self, idx: NDArray) -> None:
        """Fresh observations of the copies ``idx`` into :attr:`obs` (measure, reference, the channel's
        restart, observe; noise drawn from each copy's generator)."""
        self._draw_noise(idx)
        pipeline.observe(np.asarray(idx, dtype=np.int64), self._static, self._state, self.obs)

    # ----------------------------------------------------------------------------------------
    def state(self) -> NDArray:
        """True global state per copy: the fields of :data:`~quatsync_env.pipeline.STATE_FIELDS` in the
        global state, flattened per copy in order: ``[quat (N*4), omega (N*3)]`` (and a registered field's
        entries when its option is on), shape (B, state_dim), float64."""
        B = self.n_envs
        return np.concatenate([a.reshape(B, -1) for a in self.global_fields()], axis=-1)

    def global_fields(self) -> list[NDArray]:
        """The arrays of the fields in the global state (active, ``in_global_state``), in order."""
        return [
            a
            for (name, f), a in zip(STATE_FIELDS.items(), self._state, strict=True)
            if f.in_global_state and self._active[name]
        ]
