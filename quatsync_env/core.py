"""The batched simulator: ``B`` environments x ``N`` agents, shared by every front end.

State arrays: ``quat`` (B, N, 4) scalar-last, ``omega`` (B, N, 3) [rad/s], ``quat_d`` (B, 4) (the
leader's reference; identity and unused in leaderless mode), ``steps`` (B,). Each environment copy
owns its own ``np.random.Generator`` (seeded ``seed + b`` like SB3's ``VecEnv.seed``), so copy ``b``
of a batch is bit-identical to a single environment seeded ``seed + b``.

Observation of agent i (float64 here; front ends cast to float32), ``m`` reference vectors and
``D = graph.max_degree`` neighbour slots, see :class:`ObsLayout`::

    [ b_i (m*3) | b_{n_1} ... b_{n_D} (D*m*3) | mask (D) | leader flag (1) | b_d (m*3) | omega_i (3)? ]
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import _fast, so3
from .config import SyncConfig, as_real_array, check_omega, check_quaternions
from .dynamics import integrate, integrate_adaptive, kinetic_energy, substep_counts
from .measurements import add_noise, body_vectors
from .rewards import angles_to_reference, edge_angles, edge_terms, leader_term, precision_term

RESET_OPTION_KEYS = ("quat", "omega", "quat_d")
TERMINATION_REASON = "max_rate"
"""``infos[...]["termination_reason"]`` of an episode ended because a body exceeded ``config.max_rate``."""
BACKENDS = ("auto", "numba", "numpy")
MAX_OBS_ENTRIES = 2**29
"""Largest ``n_envs * n_agents * obs_dim``: each float64 observation array is then 4 GiB."""


@dataclass(frozen=True)
class ObsLayout:
    """Slices of the flat per-agent observation vector; see :meth:`decode`."""

    n_vectors: int
    max_degree: int
    include_angular_velocity: bool

    @classmethod
    def from_config(cls, config: SyncConfig) -> ObsLayout:
        """The layout every agent's observation has under ``config``."""
        return cls(config.n_vectors, config.graph_obj.max_degree, config.include_angular_velocity)

    @property
    def own(self) -> slice:
        return slice(0, 3 * self.n_vectors)

    @property
    def neighbors(self) -> slice:
        s = self.own.stop
        return slice(s, s + 3 * self.n_vectors * self.max_degree)

    @property
    def mask(self) -> slice:
        s = self.neighbors.stop
        return slice(s, s + self.max_degree)

    @property
    def leader_flag(self) -> slice:
        s = self.mask.stop
        return slice(s, s + 1)

    @property
    def reference(self) -> slice:
        s = self.leader_flag.stop
        return slice(s, s + 3 * self.n_vectors)

    @property
    def omega(self) -> slice:
        s = self.reference.stop
        return slice(s, s + (3 if self.include_angular_velocity else 0))

    @property
    def dim(self) -> int:
        return self.omega.stop

    def decode(self, obs: NDArray) -> dict[str, NDArray]:
        """Split flat observations (..., dim) into named parts.

        Returns a dict with ``own`` (..., m, 3), ``neighbors`` (..., D, m, 3), ``mask`` (..., D),
        ``leader_flag`` (...), ``reference`` (..., m, 3) and, when observed, ``omega`` (..., 3).
        """
        obs = np.asarray(obs)
        if obs.shape[-1] != self.dim:
            raise ValueError(f"observation has last dimension {obs.shape[-1]}, expected {self.dim}")
        lead = obs.shape[:-1]
        m, d = self.n_vectors, self.max_degree
        out = {
            "own": obs[..., self.own].reshape(lead + (m, 3)),
            "neighbors": obs[..., self.neighbors].reshape(lead + (d, m, 3)),
            "mask": obs[..., self.mask],
            "leader_flag": obs[..., self.leader_flag][..., 0],
            "reference": obs[..., self.reference].reshape(lead + (m, 3)),
        }
        if self.include_angular_velocity:
            out["omega"] = obs[..., self.omega]
        return out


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
        backend: how :meth:`step` computes: ``"numba"`` (the fused compiled kernel of
            :mod:`quatsync_env._fast`), ``"numpy"`` (the plain reference path built from
            ``dynamics.integrate``, ``rewards`` and ``_observe``) or ``"auto"`` (numba when importable).
            Both give the same results to rounding (``tests/test_fast_path.py``: 1e-12).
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
        self.config = config
        self.n_envs = int(n_envs)
        self.graph = config.graph_obj
        self.n_agents = config.n_agents
        self.layout = ObsLayout.from_config(config)
        self.obs_dim = self.layout.dim
        self.horizon = config.horizon
        self.inertia = np.ascontiguousarray(config.inertia)
        self.inertia_inv = np.linalg.inv(self.inertia)
        self._src, self._dst = self.graph.src.copy(), self.graph.dst.copy()
        # (M, N) edge-to-agent share: each edge's term split evenly between its two ends
        self._edge_share = 0.5 * np.abs(self.graph.incidence_matrix()).T
        # (N, D) index of the edge behind each neighbour slot, M (a zero column) for an empty slot
        edge_id = {frozenset((int(u), int(v))): k for k, (u, v) in enumerate(self.graph.edges)}
        self._slot_edge = np.array(
            [
                [edge_id[frozenset((i, int(j)))] if j >= 0 else self.graph.n_edges for j in row]
                for i, row in enumerate(self.graph.neighbor_index)
            ],
            dtype=np.int64,
        ).reshape(self.graph.n_agents, self.graph.max_degree)
        self._nbr_index = np.where(self.graph.neighbor_index >= 0, self.graph.neighbor_index, 0)
        self._nbr_mask = self.graph.neighbor_mask
        self._leader_flag = np.zeros(self.n_agents)
        if config.leader_follower:
            self._leader_flag[0] = 1.0
        B, N = self.n_envs, self.n_agents
        self.quat = np.tile(so3.IDENTITY, (B, N, 1))
        self.omega = np.zeros((B, N, 3))
        self.quat_d = np.tile(so3.IDENTITY, (B, 1))
        self.steps = np.zeros(B, dtype=np.int64)
        self.terminated = np.zeros(B, dtype=bool)
        """(B,) True for a copy in which some body exceeded ``config.max_rate``; it coasts torque-free
        (its actions are ignored) until it is reset."""
        self._any_terminated = False
        self._peak_rate = 0.0  # largest |omega_i| over all copies after the last step
        self.obs = np.zeros((B, N, self.obs_dim))
        self._rngs: list[np.random.Generator] | None = None
        self._has_reset = np.zeros(B, dtype=bool)
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if backend == "numba" and not _fast.AVAILABLE:
            raise ValueError("backend='numba' needs the numba package, which is not importable")
        if backend == "auto":
            backend = "numba" if _fast.AVAILABLE else "numpy"
        self.backend = backend
        # constant inputs of the fused kernel, packed once
        self._fast_params = _fast.params_vector(config)
        # (writable C-contiguous copies, so that the kernel compiles for one signature only)
        self._fast_edges = np.array(self.graph.edges, dtype=np.int64).reshape(-1, 2)
        self._fast_nbr = np.array(self.graph.neighbor_index, dtype=np.int64)
        self._fast_mask = np.array(self._nbr_mask, dtype=np.float64)
        self._fast_slot_edge = _fast.slot_edges(self.graph)
        self._fast_weights = np.array(config.reward_vector_weights, dtype=np.float64)
        self._fast_ref = np.array(config.ref_vectors, dtype=np.float64)
        self._fast_inertia = np.array(self.inertia, dtype=np.float64)
        self._fast_inertia_inv = np.array(self.inertia_inv, dtype=np.float64)
        self._fast_leader_flag = np.array(self._leader_flag, dtype=np.float64)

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
        self.steps[idx] = 0
        self.terminated[idx] = False
        self._any_terminated = bool(self.terminated.any())
        self._has_reset[idx] = True
        self.obs[idx] = self._observe(idx)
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
        """Overwrite the state of selected copies (for analysis and tests); returns fresh observations."""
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
        self.obs[idx] = self._observe(idx)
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
        out = self._step_fast(action) if self.backend == "numba" else self._step_plain(action)
        if self.config.w_precision > 0.0:
            self._add_precision(out[1], out[3])
        # eq. (2) has no bound on the rate: above max_rate the episode ends (docs/reliability.md)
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

    def _step_plain(self, action: NDArray) -> tuple[NDArray, NDArray, NDArray, dict[str, NDArray]]:
        """:meth:`step` through the plain numpy stages (``dynamics``, ``rewards``, ``_observe``; the reference path)."""
        clipped_mask = np.abs(action) > 1.0
        if clipped_mask.any():
            action = np.clip(action, -1.0, 1.0)
        torque = self.config.max_torque * action
        cfg = self.config
        w = self.omega
        if (w * w).sum(axis=-1).max() > cfg.substep_rule[2] * (1.0 - 1e-12):  # some body may need more substeps
            counts = substep_counts(w, torque, *cfg.substep_rule, cfg.substeps)
            self.quat, self.omega = integrate_adaptive(
                self.quat, self.omega, torque, self.inertia, self.inertia_inv, cfg.dt, counts, cfg.substeps
            )
        else:
            self.quat, self.omega = integrate(
                self.quat, self.omega, torque, self.inertia, self.inertia_inv, cfg.dt, cfg.substeps
            )
        self.steps += 1
        b = body_vectors(self.quat, cfg.ref_vectors)
        self.obs = self._observe(None, b)
        reward, info = self._reward(b, torque)
        info["clipped"] = clipped_mask.sum(axis=-1)
        self._peak_rate = float(info["max_omega"].max())
        truncated = self.steps >= self.horizon
        return self.obs, reward, truncated, info

    def _step_fast(self, action: NDArray) -> tuple[NDArray, NDArray, NDArray, dict[str, NDArray]]:
        """:meth:`step` through the fused kernel; same outputs, same info keys in the same order."""
        cfg = self.config
        B, N, m = self.n_envs, self.n_agents, cfg.n_vectors
        quat, omega = np.empty_like(self.quat), np.empty_like(self.omega)
        bvec = np.empty((B, N, m, 3))
        obs = np.empty((B, N, self.obs_dim))
        agent_out = np.empty((_fast.N_AGENT_OUT, B, N))
        copy_out = np.zeros((_fast.N_COPY_OUT, B))
        clipped = np.empty((B, N), dtype=np.int64)
        self._peak_rate = _fast.step_kernel(
            _writable_c(self.quat),
            _writable_c(self.omega),
            _writable_c(action),
            self._fast_inertia,
            self._fast_inertia_inv,
            self._fast_params,
            self._fast_edges,
            self._fast_nbr,
            self._fast_mask,
            self._fast_slot_edge,
            self._fast_leader_flag,
            self._fast_ref,
            self._fast_weights,
            _writable_c(self.quat_d),
            quat,
            omega,
            bvec,
            obs,
            agent_out,
            copy_out,
            clipped,
        )
        self.quat, self.omega = quat, omega
        self.steps += 1
        if cfg.measurement_noise_std > 0.0:
            obs = self._observe(None, bvec)  # noise drawn from each copy's generator, as the plain path does
        self.obs = obs
        info: dict[str, NDArray] = {}
        if cfg.leader_follower:
            info["leader_angle_deg"] = copy_out[_fast.C_LEADER_ANGLE]
            info["max_angle_to_ref_deg"] = copy_out[_fast.C_MAX_REF]
        info["reward_attitude"] = agent_out[_fast.A_ATT]
        info["reward_leader"] = agent_out[_fast.A_LEAD]
        info["reward_kinetic"] = agent_out[_fast.A_KIN]
        info["reward_effort"] = agent_out[_fast.A_EFF]
        info["max_edge_angle_deg"] = copy_out[_fast.C_MAX_EDGE]
        info["max_omega"] = copy_out[_fast.C_MAX_OMEGA]
        info["clipped"] = clipped
        truncated = self.steps >= self.horizon
        return obs, agent_out[_fast.A_REWARD], truncated, info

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
        a = as_real_array("action", action)
        expected = (self.n_envs, self.n_agents, 3)
        if a.shape != expected:
            raise ValueError(f"action must have shape {expected}, got {a.shape}")
        finite = np.isfinite(a)
        if not finite.all():
            b, i, _ = np.argwhere(~finite)[0]
            where = f"{agent_name(int(i))}" + (f" of environment copy {b}" if self.n_envs > 1 else "")
            raise ValueError(f"action for {where} is not finite: {a[b, i].tolist()}")
        return a

    # ----------------------------------------------------------------------------------------
    def measurements(self, env_indices: NDArray | None = None) -> NDArray:
        """Exact body vectors ``b_i^l = R_i^T a_l``, shape (B', N, m, 3)."""
        q = self.quat if env_indices is None else self.quat[env_indices]
        return body_vectors(q, self.config.ref_vectors)

    def reference_vectors(self, env_indices: NDArray | None = None) -> NDArray:
        """The leader's reference vectors ``b_d^l = R_d^T a_l`` (eq. 4), shape (B', m, 3)."""
        qd = self.quat_d if env_indices is None else self.quat_d[env_indices]
        return body_vectors(qd, self.config.ref_vectors)

    def _observe(self, env_indices: NDArray | None, b: NDArray | None = None) -> NDArray:
        cfg = self.config
        lay = self.layout
        if b is None:
            b = self.measurements(env_indices)
        if cfg.measurement_noise_std > 0.0:
            idx = range(self.n_envs) if env_indices is None else env_indices
            b = np.stack([add_noise(b[k], cfg.measurement_noise_std, self.rngs[e]) for k, e in enumerate(idx)])
        nb = b.shape[0]
        N, m = self.n_agents, cfg.n_vectors
        obs = np.empty((nb, N, lay.dim))
        flat = b.reshape(nb, N, 3 * m)
        obs[..., lay.own] = flat
        slots = flat[:, self._nbr_index] * self._nbr_mask[None, :, :, None]  # (nb, N, D, 3m)
        obs[..., lay.neighbors] = slots.reshape(nb, N, -1)
        obs[..., lay.mask] = self._nbr_mask
        obs[..., lay.leader_flag] = self._leader_flag[:, None]
        obs[..., lay.reference] = 0.0
        if cfg.leader_follower:
            obs[:, 0, lay.reference] = self.reference_vectors(env_indices).reshape(nb, 3 * m)
        if cfg.include_angular_velocity:
            om = self.omega if env_indices is None else self.omega[env_indices]
            obs[..., lay.omega] = np.clip(om, -cfg.omega_obs_bound, cfg.omega_obs_bound)
        return obs

    def _reward(self, b: NDArray, torque: NDArray) -> tuple[NDArray, dict[str, NDArray]]:
        cfg = self.config
        c = cfg.reward_vector_weights
        e_edges = edge_terms(b, self._src, self._dst, c)  # (B, M)
        # each edge's term split evenly between its two ends, added slot by slot in neighbour order:
        # only elementwise adds, so copy b of a batch stays bit-identical to a single environment
        # seeded seed + b (a BLAS matmul e_edges @ share, or np.sum over the edge axis, sums in an
        # order that depends on the batch size)
        half = np.concatenate((0.5 * e_edges, np.zeros((e_edges.shape[0], 1))), axis=-1)  # (B, M + 1)
        att = np.zeros((e_edges.shape[0], self.n_agents))  # (B, N)
        for s_ in range(self._slot_edge.shape[1]):
            att = att + half[:, self._slot_edge[:, s_]]
        bad = ~np.isfinite(e_edges).all(axis=-1)
        if bad.any():  # a diverged copy: like the dense product (0 * inf = NaN), NaN for every agent
            att[bad] = e_edges[bad] @ self._edge_share
        lead = np.zeros_like(att)
        info: dict[str, NDArray] = {}
        if cfg.leader_follower:
            b_d = self.reference_vectors()
            lead[:, 0] = leader_term(b[:, 0], b_d, c)
            ang_ref = np.rad2deg(angles_to_reference(self.quat, self.quat_d))
            info["leader_angle_deg"] = ang_ref[:, 0]
            info["max_angle_to_ref_deg"] = ang_ref.max(axis=-1)
        kin = kinetic_energy(self.omega, self.inertia)
        eff = np.sum(torque * torque, axis=-1)
        s = -cfg.dt
        info["reward_attitude"] = s * cfg.w_attitude * att
        info["reward_leader"] = s * cfg.w_leader * lead
        info["reward_kinetic"] = s * cfg.w_kinetic * kin
        info["reward_effort"] = s * cfg.w_effort * eff
        reward = info["reward_attitude"] + info["reward_leader"] + info["reward_kinetic"] + info["reward_effort"]
        if cfg.shared_reward:
            reward = np.broadcast_to(reward.mean(axis=-1, keepdims=True), reward.shape).copy()
        if self.graph.n_edges:
            info["max_edge_angle_deg"] = np.rad2deg(edge_angles(self.quat, self._src, self._dst).max(axis=-1))
        else:
            info["max_edge_angle_deg"] = np.zeros(self.n_envs)
        info["max_omega"] = np.linalg.norm(self.omega, axis=-1).max(axis=-1)
        return reward, info

    # ----------------------------------------------------------------------------------------
    def state(self) -> NDArray:
        """True global state per copy: ``[quat (N*4), omega (N*3)]``, shape (B, 7N), float64."""
        B = self.n_envs
        return np.concatenate((self.quat.reshape(B, -1), self.omega.reshape(B, -1)), axis=-1)
