"""``SyncConfig``: every parameter of the simulator in one frozen dataclass, validated on creation.

Array-valued fields (inertia, reference vectors, initial conditions) are stored as read-only
float64 arrays. Front ends take ``config=None, **overrides`` and apply :func:`dataclasses.replace`,
so a misspelled key raises ``TypeError`` and a bad value raises ``ValueError`` naming it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import graph as graph_mod

MODES = ("leaderless", "leader_follower")
INIT_ATTITUDES = ("uniform", "near")

DEFAULT_INERTIA = ((0.021, 0.0, 0.0), (0.0, 0.018, 0.0), (0.0, 0.0, 0.032))
DEFAULT_REF_VECTORS = ((0.0, 1.0, 0.0), (1.0 / math.sqrt(2.0), 0.0, 1.0 / math.sqrt(2.0)))


def _readonly(a: NDArray) -> NDArray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


def _is_real(v: Any) -> bool:
    """A real scalar, but not a bool (``dt=True`` would otherwise pass as 1.0)."""
    return isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, (bool, np.bool_))


def _as_float_array(name: str, value: Any) -> NDArray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numeric, got {value!r}") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return arr


def check_quaternions(name: str, value: Any, shape: tuple[int, ...], tol: float = 1e-6) -> NDArray:
    """Validate quaternions of a given shape (last axis 4) and return them renormalised.

    Entries must have norm 1 within ``tol``; those off by more than rounding are divided by their norm.
    """
    arr = _as_float_array(name, value)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    norms = np.linalg.norm(arr, axis=-1)
    bad = np.abs(norms - 1.0) > tol
    if np.any(bad):
        idx = np.argwhere(np.atleast_1d(bad))[0]
        raise ValueError(
            f"{name} must hold unit quaternions [q, eta] (scalar last); entry {tuple(int(i) for i in idx)} "
            f"has norm {np.atleast_1d(norms)[tuple(idx)]:.6g}"
        )
    # entries already unit to rounding are kept bit for bit, so explicit initial conditions are exact
    keep = np.abs(norms - 1.0) <= 4.0 * np.finfo(np.float64).eps
    return np.where(keep[..., None], arr, arr / norms[..., None])


def check_omega(name: str, value: Any, n_agents: int) -> NDArray:
    arr = _as_float_array(name, value)
    if arr.shape != (n_agents, 3):
        raise ValueError(f"{name} must have shape ({n_agents}, 3), got {arr.shape}")
    return arr


@dataclass(frozen=True, eq=False)
class SyncConfig:
    """All parameters of a quatsync scenario.

    Units: seconds, radians, N m, kg m^2. Quaternions are scalar-last ``[q, eta]``.
    """

    # --- network -------------------------------------------------------------------------
    n_agents: int = 10
    """Number of rigid bodies N; agent 0 is the leader in leader-follower mode."""
    mode: str = "leaderless"
    """``"leaderless"`` (Problem 1) or ``"leader_follower"`` (Problem 2)."""
    graph: str = "default"
    """Named graph when ``edges`` is None: ``default`` (the paper tree for N = 10, a path
    otherwise), ``paper_tree``, ``path``, ``star``, ``random_tree``."""
    edges: tuple[tuple[int, int], ...] | None = None
    """Explicit undirected edges ``(src, dst)``; overrides ``graph``."""
    graph_seed: int = 0
    """Seed of ``graph="random_tree"``."""

    # --- plant and sensors ----------------------------------------------------------------
    inertia: Any = DEFAULT_INERTIA
    """Inertia ``J_i`` [kg m^2]: one SPD (3, 3) matrix for all agents or one per agent (N, 3, 3)."""
    ref_vectors: Any = DEFAULT_REF_VECTORS
    """Known inertial unit vectors ``a_l``, shape (m, 3), m >= 2, two non-collinear (Assumption 1)."""
    measurement_noise_std: float = 0.0
    """Std of Gaussian noise added to each measured vector before renormalisation (0 = exact)."""

    # --- time -----------------------------------------------------------------------------
    dt: float = 0.01
    """Control period [s]: the torque is held over it (zero-order hold)."""
    substeps: int = 1
    """RK4 physics substeps per control period."""
    max_steps: int | None = None
    """Episode length in control periods; None means 40 s of simulated time (``round(40 / dt)``)."""

    # --- actions --------------------------------------------------------------------------
    max_torque: float = 1.0
    """Torque [N m] per unit action: ``tau = max_torque * clip(action, -1, 1)``."""

    # --- observations ---------------------------------------------------------------------
    include_angular_velocity: bool = False
    """Append ``omega_i`` [rad/s] (clipped to +-``omega_obs_bound``) to each agent's observation."""
    omega_obs_bound: float = 50.0
    """Bound [rad/s] of the observed angular velocity and of the rates in the global ``state()``
    (observation and state spaces are bounded; values beyond it are clipped)."""

    # --- reward ---------------------------------------------------------------------------
    reward_vector_weights: Any = (1.0, 1.0)
    """``c_l`` in the attitude terms ``sum_l c_l |b_i^l - b_j^l|^2``, shape (m,)."""
    w_attitude: float = 1.0
    """Weight of the edge terms (each edge's term split evenly between its two ends)."""
    w_leader: float = 1.0
    """Weight of the leader's term ``sum_l c_l |b_0^l - b_d^l|^2`` (leader-follower mode)."""
    w_kinetic: float = 1.0
    """Weight of the kinetic energy ``1/2 w^T J w`` [J]."""
    w_effort: float = 0.01
    """Weight of the control effort ``|tau|^2`` [N^2 m^2]."""
    shared_reward: bool = False
    """Give every agent the team mean instead of its own reward."""
    w_precision: float = 0.0
    """Weight of the optional precision term ``-log10(1 + e_i / precision_eps)`` (0 = off, the paper's
    quadratic reward alone); ``e_i`` is agent i's weighted cost without effort (edge, leader and kinetic
    terms). It pays the same for every decade of error, where the quadratic terms barely pay below a degree."""
    precision_eps: float = 1e-9
    """Cost at which the precision term saturates (1e-9 is an edge angle of about 1e-3 deg)."""

    # --- initial conditions ---------------------------------------------------------------
    init_attitude: str = "uniform"
    """``"uniform"`` on SO(3), or ``"near"``: within ``init_max_angle_deg`` of a random common attitude."""
    init_max_angle_deg: float = 30.0
    """Largest angle [deg] from the common attitude when ``init_attitude="near"``."""
    init_max_rate: float = 0.15
    """Initial rates are uniform in the ball of this radius [rad/s]."""
    init_quat: Any = None
    """Explicit initial attitudes (N, 4); overrides the random draw."""
    init_omega: Any = None
    """Explicit initial rates (N, 3) [rad/s]; overrides the random draw."""
    quat_d: Any = None
    """Reference attitude ``Q_d`` (4,) in leader-follower mode; None draws one uniformly per episode."""
    aux_quat0: Any = None
    """Initial auxiliary quaternions ``P_i(0)`` (N, 4) for the velocity-free controller; None = identity."""
    controller_gains: Mapping[str, Any] | None = field(default=None)
    """Gains a scenario recommends for the analytic controller (see ``baselines.Gains``)."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        # ints and flags
        for name in ("n_agents", "substeps", "graph_seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise ValueError(f"{name} must be an integer, got {v!r}")
        if self.n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {self.n_agents}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.init_attitude not in INIT_ATTITUDES:
            raise ValueError(f"init_attitude must be one of {INIT_ATTITUDES}, got {self.init_attitude!r}")
        for name in ("dt", "max_torque", "omega_obs_bound", "precision_eps"):
            v = getattr(self, name)
            if not _is_real(v) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        for name in (
            "measurement_noise_std",
            "w_attitude",
            "w_leader",
            "w_kinetic",
            "w_effort",
            "w_precision",
            "init_max_rate",
            "init_max_angle_deg",
        ):
            v = getattr(self, name)
            if not _is_real(v) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a non-negative finite number, got {v!r}")
        if self.max_steps is not None and (
            isinstance(self.max_steps, bool) or not isinstance(self.max_steps, (int, np.integer)) or self.max_steps < 1
        ):
            raise ValueError(f"max_steps must be a positive integer or None, got {self.max_steps!r}")
        for name in ("include_angular_velocity", "shared_reward"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")

        # graph
        if self.edges is not None:
            # passed on unconverted: Graph.from_edges rejects non-integer indices such as 0.5
            # (int() here would silently truncate them)
            try:
                edges = tuple(self.edges)
            except TypeError:
                raise ValueError(f"edges must be a sequence of (src, dst) pairs, got {self.edges!r}") from None
        else:
            edges = graph_mod.make_edges(self.graph, self.n_agents, self.graph_seed)
        g = graph_mod.Graph.from_edges(self.n_agents, edges)
        set_(self, "edges", tuple(tuple(int(x) for x in e) for e in g.edges))
        set_(self, "_graph", g)

        # inertia
        n = self.n_agents
        j = _as_float_array("inertia", self.inertia)
        if j.shape == (3, 3):
            j = np.broadcast_to(j, (n, 3, 3))
        if j.shape != (n, 3, 3):
            raise ValueError(f"inertia must have shape (3, 3) or ({n}, 3, 3), got {j.shape}")
        for i in range(n):
            if not np.allclose(j[i], j[i].T, rtol=0, atol=1e-12 * max(1.0, np.abs(j[i]).max())):
                raise ValueError(f"inertia of agent {i} is not symmetric: {j[i].tolist()}")
            ev = np.linalg.eigvalsh(j[i])
            if ev.min() <= 0:
                raise ValueError(
                    f"inertia of agent {i} is not positive definite (eigenvalues {ev.tolist()}): {j[i].tolist()}"
                )
        set_(self, "inertia", _readonly(j))

        # reference vectors (Assumption 1)
        a = _as_float_array("ref_vectors", self.ref_vectors)
        if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 2:
            raise ValueError(f"ref_vectors must have shape (m, 3) with m >= 2, got {a.shape}")
        norms = np.linalg.norm(a, axis=1)
        for l_, nv in enumerate(norms):
            if abs(nv - 1.0) > 1e-6:
                raise ValueError(f"ref_vectors[{l_}] = {a[l_].tolist()} is not a unit vector (norm {nv:.6g})")
        a = a / norms[:, None]
        crosses = np.linalg.norm(np.cross(a[:, None, :], a[None, :, :]), axis=-1)
        if crosses.max() < 1e-6:
            raise ValueError(
                f"ref_vectors {a.tolist()} are all collinear: Assumption 1 needs two non-collinear vectors"
            )
        set_(self, "ref_vectors", _readonly(a))
        c = _as_float_array("reward_vector_weights", self.reward_vector_weights)
        if c.shape != (a.shape[0],) or np.any(c <= 0):
            raise ValueError(
                f"reward_vector_weights must be {a.shape[0]} positive numbers (one per ref vector), got {c.tolist()}"
            )
        set_(self, "reward_vector_weights", _readonly(c))

        # explicit initial conditions
        if self.init_quat is not None:
            set_(self, "init_quat", _readonly(check_quaternions("init_quat", self.init_quat, (n, 4))))
        if self.init_omega is not None:
            set_(self, "init_omega", _readonly(check_omega("init_omega", self.init_omega, n)))
        if self.quat_d is not None:
            set_(self, "quat_d", _readonly(check_quaternions("quat_d", self.quat_d, (4,))))
        if self.aux_quat0 is not None:
            set_(self, "aux_quat0", _readonly(check_quaternions("aux_quat0", self.aux_quat0, (n, 4))))
        if self.controller_gains is not None:
            if not isinstance(self.controller_gains, Mapping):
                raise ValueError(f"controller_gains must be a mapping or None, got {self.controller_gains!r}")
            # a copy, so that editing the caller's dict later does not change this frozen config
            # (a MappingProxyType would be read-only but cannot be pickled, and configs must be)
            set_(self, "controller_gains", dict(self.controller_gains))

    # ------------------------------------------------------------------------------------
    @property
    def graph_obj(self) -> graph_mod.Graph:
        """The validated :class:`~quatsync_env.graph.Graph`."""
        return self._graph  # type: ignore[attr-defined]

    @property
    def n_vectors(self) -> int:
        """m, the number of reference vectors."""
        return int(self.ref_vectors.shape[0])

    @property
    def horizon(self) -> int:
        """Episode length in control periods."""
        return self.max_steps if self.max_steps is not None else int(round(40.0 / self.dt))

    @property
    def leader_follower(self) -> bool:
        return self.mode == "leader_follower"

    def replace(self, **overrides: Any) -> SyncConfig:
        """``dataclasses.replace`` with a clear ``TypeError`` for unknown keys."""
        return apply_overrides(self, overrides)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict of every field (arrays as nested lists)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                v = v.tolist()
            elif isinstance(v, tuple):
                v = [list(x) if isinstance(x, tuple) else x for x in v]
            elif isinstance(v, Mapping):
                v = {k: (x.tolist() if isinstance(x, np.ndarray) else x) for k, x in v.items()}
            out[f.name] = v
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SyncConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``TypeError``."""
        d = dict(d)
        if d.get("edges") is not None:
            d["edges"] = tuple(tuple(e) for e in d["edges"])
        return apply_overrides(None, d)


_FIELD_NAMES = frozenset(f.name for f in dataclasses.fields(SyncConfig))


def apply_overrides(config: SyncConfig | None, overrides: Mapping[str, Any]) -> SyncConfig:
    """Return ``config`` (default ``SyncConfig()``) with ``overrides`` applied.

    Raises ``TypeError`` naming unknown keys, ``ValueError`` for bad values. Changing
    ``n_agents`` without ``edges`` re-derives the graph from ``graph``.
    """
    base = SyncConfig() if config is None else config
    if not isinstance(base, SyncConfig):
        raise TypeError(f"config must be a SyncConfig or None, got {type(base).__name__}")
    unknown = sorted(set(overrides) - _FIELD_NAMES)
    if unknown:
        raise TypeError(f"unknown SyncConfig key(s) {unknown}; valid keys are {sorted(_FIELD_NAMES)}")
    if not overrides:
        return base
    overrides = dict(overrides)
    if "edges" not in overrides and ({"n_agents", "graph", "graph_seed"} & set(overrides)):
        overrides["edges"] = None
    if "n_agents" in overrides and overrides["n_agents"] != base.n_agents:
        # per-agent arrays of the old size cannot carry over
        for name in ("init_quat", "init_omega", "aux_quat0"):
            overrides.setdefault(name, None)
        if np.ndim(base.inertia) == 3 and "inertia" not in overrides:
            inertia = np.asarray(base.inertia)
            if np.allclose(inertia, inertia[0]):
                overrides["inertia"] = inertia[0]
    return dataclasses.replace(base, **overrides)
