"""The batched simulator: ``B`` environments x ``N`` agents, shared by every front end.

State arrays: ``quat`` (B, N, 4) scalar-last, ``omega`` (B, N, 3) [rad/s], ``quat_d`` (B, 4) (the
leader's reference; identity and unused in leaderless mode), ``steps`` (B,). Each environment copy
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
from .plant import Plant
from .rewards import precision_term

__all__ = ["ObsLayout", "ResetNeededError", "Simulator", "agent_name", "check_seed"]

RESET_OPTION_KEYS = ("quat", "omega", "quat_d")
TERMINATION_REASON = "max_rate"
"""``infos[...]["termination_reason"]`` of an episode ended because a body exceeded ``config.max_rate``."""
BACKENDS = ("auto", "numba")
MAX_OBS_ENTRIES = 2**29
"""Largest ``n_envs * n_agents * obs_dim``: each float64 observation array is then 4 GiB."""


def _writable_c(a: NDArray) -> NDArray:
    """``a`` itself if it is a writable C-contiguous float64 array, else such a copy (one kernel signature)."""
    f = a.flags
    if a.dtype == np.float64 and f.c_contiguous and f.writeable:
        return a
    return np.array(a, dtype=np.float64, order="C")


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
        backend: ``"auto"`` or ``"numba"``: the stages run compiled (numba is a dependency). The same
            stage functions run as plain Python when numba is missing or ``NUMBA_DISABLE_JIT=1``
            (:attr:`backend` is then ``"python"``).
    """

    def __init__(self, config: SyncConfig, n_envs: int = 1, backend: str = "auto") -> None:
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
        if backend == "numpy":
            raise ValueError(
                "backend='numpy' no longer exists: the step has a single implementation (quatsync_env.pipeline); "
                "set NUMBA_DISABLE_JIT=1 to run it as plain Python"
            )
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if backend == "numba" and not _jit.AVAILABLE:
            raise ValueError("backend='numba' needs the numba package, which is not importable")
        self.backend = "numba" if _jit.COMPILED else "python"
        self.config = config
        self.n_envs = int(n_envs)
        self.graph = config.graph_obj
        self.n_agents = config.n_agents
        self.layout = ObsLayout.from_config(config)
        self.obs_dim = self.layout.dim
        self.horizon = config.horizon
        B, N, m = self.n_envs, self.n_agents, config.n_vectors
        self.inertia = np.ascontiguousarray(config.inertia)
        self.inertia_inv = np.ascontiguousarray(np.linalg.inv(self.inertia))
        # the tables the stages read (writable C-contiguous copies: one compiled signature)
        self._edges = np.array(self.graph.edges, dtype=np.int64).reshape(-1, 2)
        self._nbr = np.array(self.graph.neighbor_index, dtype=np.int64)
        self._leader_flag = np.zeros(N)
        if config.leader_follower:
            self._leader_flag[0] = 1.0
        self._ref = np.array(config.ref_vectors, dtype=np.float64)
        self._weights = np.array(config.reward_vector_weights, dtype=np.float64)
        self._rule = np.array(config.substep_rule, dtype=np.float64)
        self._fp, self._fl = pipeline.parameters(config)
        self.channel = Channel(config, B)
        self.plant = Plant(config, B)
        self.quat = np.tile(so3.IDENTITY, (B, N, 1))
        self.omega = np.zeros((B, N, 3))
        self.quat_d = np.tile(so3.IDENTITY, (B, 1))
        self._quat_d0 = self.quat_d.copy()  # Q_d at the start of each copy's episode (moving reference)
        self.steps = np.zeros(B, dtype=np.int64)
        self.terminated = np.zeros(B, dtype=bool)
        """(B,) True for a copy in which some body exceeded ``config.max_rate``; it coasts torque-free
        (its actions are ignored, no disturbance acts) until it is reset."""
        self._any_terminated = False
        self._peak_rate = 0.0  # largest |omega_i| over all copies after the last step
        self.obs = np.zeros((B, N, self.obs_dim))
        self._rngs: list[np.random.Generator] | None = None
        self._has_reset = np.zeros(B, dtype=bool)
        self._noisy = config.measurement_noise_std > 0.0
        self._biased = config.measurement_bias_std > 0.0
        self._noise = np.zeros((B, N, m, 3) if self._noisy else (1, 1, 1, 3))
        self.bias = np.zeros((B, N, m, 3) if self._biased else (1, 1, 1, 3))
        """(B, N, m, 3) this episode's sensor bias per agent and vector (a zero (1, 1, 1, 3) array without
        ``measurement_bias_std``)."""
        self._exact = np.zeros((B, N, m, 3))
        self._measured = np.zeros((B, N, m, 3)) if (self._noisy or self._biased) else self._exact
        self._ref_b = np.zeros((B, 1, m, 3))
        # draws per step come from the copies' generators only when some stage needs them
        self._draws = self._noisy or config.disturbance_std > 0.0 or self.channel.active
        self._draws = self._draws or (config.switching_edges is not None and config.switch_mode == "random")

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
            options: ``quat`` (N, 4), ``omega`` (N, 3), ``quat_d`` (4,) override this episode's
                draw for every selected copy.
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
            if cfg.init_quat is not None:
                quat = np.array(cfg.init_quat)
            elif cfg.init_attitude == "uniform":
                quat = so3.random_quat(rng, N)
            else:
                common = so3.random_quat(rng)
                offsets = so3.random_quat_within(rng, np.deg2rad(cfg.init_max_angle_deg), N)
                quat = so3.quat_mul(offsets, common)
            if cfg.init_omega is not None:
                omega = np.array(cfg.init_omega)
            else:
                direction = rng.standard_normal((N, 3))
                direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
                omega = direction * (cfg.init_max_rate * rng.random((N, 1)) ** (1.0 / 3.0))
            if not cfg.leader_follower:
                quat_d = so3.IDENTITY
            elif cfg.quat_d is not None:
                quat_d = cfg.quat_d
            else:
                quat_d = so3.random_quat(rng)
            self.quat[b] = opts.get("quat", quat)
            self.omega[b] = opts.get("omega", omega)
            self.quat_d[b] = opts.get("quat_d", quat_d)
            if self._biased:
                self.bias[b] = cfg.measurement_bias_std * rng.standard_normal((N, cfg.n_vectors, 3))
        self._quat_d0[idx] = self.quat_d[idx]
        self.steps[idx] = 0
        self.terminated[idx] = False
        self._any_terminated = bool(self.terminated.any())
        self._has_reset[idx] = True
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
        N = self.n_agents
        if options.get("quat") is not None:
            out["quat"] = check_quaternions("options['quat']", options["quat"], (N, 4))
        if options.get("omega") is not None:
            out["omega"] = check_omega("options['omega']", options["omega"], N, self.config.max_rate)
        if options.get("quat_d") is not None:
            if not self.config.leader_follower:
                raise ValueError("options['quat_d'] is only meaningful in mode='leader_follower'")
            out["quat_d"] = check_quaternions("options['quat_d']", options["quat_d"], (4,))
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
        if not self._has_reset.all():
            missing = np.flatnonzero(~self._has_reset)
            raise ResetNeededError(f"step() called before reset() (environment copies {missing.tolist()})")
        action = self.check_action(action)
        if self._any_terminated:
            action = action.copy()
            action[self.terminated] = 0.0
        out = self._step(action)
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

    def _step(self, action: NDArray) -> tuple[NDArray, NDArray, NDArray, dict[str, NDArray]]:
        """:meth:`step` after validation: the random inputs of the stages, then the pipeline.

        Per copy the draws come in this order: disturbance, measurement noise, link jitter, losses,
        random switching (each only when configured)."""
        cfg = self.config
        B, N = self.n_envs, self.n_agents
        rngs = self.rngs if self._draws else []
        coasting = self.terminated if self._any_terminated else None  # torque-free: no disturbance either
        disturbance = self.plant.draw(rngs, coasting) if self.plant.disturbed else self.plant.torque
        self.steps += 1
        if self.plant.moving_reference:
            self.quat_d = self.plant.reference(self._quat_d0, self.steps)
        self._draw_noise(range(B))
        ch = self.channel
        if ch.active:
            ch.draw(rngs)
        ch.schedule(self.steps, rngs)
        quat, omega = np.empty_like(self.quat), np.empty_like(self.omega)
        torque_ctrl, torque = np.empty((B, N, 3)), np.empty((B, N, 3))
        obs = np.empty((B, N, self.obs_dim))
        agent_out = np.empty((5, B, N))
        copy_out = np.zeros((4, B))
        clipped = np.empty((B, N), dtype=np.int64)
        self._peak_rate = pipeline.step_kernel(
            _writable_c(self.quat), _writable_c(self.omega), _writable_c(action), disturbance,
            _writable_c(self.quat_d), self.steps, self._noise, self.bias,
            self.inertia, self.inertia_inv, self._rule, self._ref, self._weights, self._nbr, self._edges,
            self._leader_flag, self._fp, self._fl,
            ch.hist, ch.delay, ch.lost, ch.slot_mask, ch.received, ch.sent_time, ch.age,
            quat, omega, torque_ctrl, torque, self._exact, self._measured, self._ref_b, obs, agent_out, copy_out,
            clipped,
        )  # fmt: skip
        self.quat, self.omega = quat, omega
        self.obs = obs
        info: dict[str, NDArray] = {}
        if cfg.leader_follower:
            info["leader_angle_deg"] = copy_out[pipeline.C_LEADER_ANGLE]
            info["max_angle_to_ref_deg"] = copy_out[pipeline.C_MAX_REF]
        info["reward_attitude"] = agent_out[pipeline.A_ATT]
        info["reward_leader"] = agent_out[pipeline.A_LEAD]
        info["reward_kinetic"] = agent_out[pipeline.A_KIN]
        info["reward_effort"] = agent_out[pipeline.A_EFF]
        info["max_edge_angle_deg"] = copy_out[pipeline.C_MAX_EDGE]
        info["max_omega"] = copy_out[pipeline.C_MAX_OMEGA]
        info["clipped"] = clipped
        truncated = self.steps >= self.horizon
        return obs, agent_out[pipeline.A_REWARD], truncated, info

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
        ch = self.channel
        pipeline.observe_kernel(
            np.asarray(idx, dtype=np.int64), _writable_c(self.quat), _writable_c(self.omega),
            _writable_c(self.quat_d), self._noise, self.bias, self._ref, self._nbr, self._leader_flag,
            self._fp, self._fl, ch.hist, ch.slot_mask, ch.received, ch.sent_time, ch.age,
            self._exact, self._measured, self._ref_b, self.obs,
        )  # fmt: skip

    # ----------------------------------------------------------------------------------------
    def state(self) -> NDArray:
        """True global state per copy: ``[quat (N*4), omega (N*3)]``, shape (B, 7N), float64."""
        B = self.n_envs
        return np.concatenate((self.quat.reshape(B, -1), self.omega.reshape(B, -1)), axis=-1)
