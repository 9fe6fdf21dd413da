"""``SyncConfig``: every parameter of the simulator in one frozen dataclass, validated on creation.

Array-valued fields (inertia, reference vectors, initial conditions) are stored as read-only
float64 arrays. Front ends take ``config=None, **overrides`` and apply :func:`dataclasses.replace`,
so a misspelled key raises ``TypeError`` and a bad value raises ``ValueError`` naming it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import dynamics
from . import graph as graph_mod
from ._compat import drop_moved, refuse_moved, refusing_moved
from .checks import _as_float_array, _float_field, _int_field, _readonly, check_omega, check_quaternions

MODES = ("leaderless", "leader_follower")
INIT_ATTITUDES = ("uniform", "near")

DEFAULT_INERTIA = ((0.021, 0.0, 0.0), (0.0, 0.018, 0.0), (0.0, 0.0, 0.032))
DEFAULT_REF_VECTORS = ((0.0, 1.0, 0.0), (1.0 / math.sqrt(2.0), 0.0, 1.0 / math.sqrt(2.0)))


MAX_AGENTS = 10_000_000
"""Largest ``n_agents`` (the simulator's tables are linear in agents + edges)."""
MAX_LINK_DELAY = 100_000
"""Largest ``link_delay + link_jitter`` [control periods] (the channel keeps that many past reports)."""
SWITCH_MODES = ("cyclic", "random")
DISTURBANCE_SIGMAS = 6.0
"""The random disturbance torque is drawn within +-6 std per axis (a Gaussian clipped there; it changes
the distribution by 2e-9), so that the torque a body feels is bounded and its RK4 substeps can follow."""
MAX_STEPS = 10**12
MIN_DT = 1e-6
"""Smallest control period [s] (40 s episodes are then 4e7 steps long)."""
MAX_OBS_BOUND = 1e30
"""Largest ``omega_obs_bound`` (observations are float32)."""
MAX_NOISE_STD = 100.0
"""Largest ``measurement_noise_std`` (at 1 the measured unit vectors are mostly noise already)."""
MAX_REWARD_TERM = 1e300
MAX_INERTIA = 1e100
"""Largest magnitude of an inertia entry [kg m^2]."""
MAX_CHANNEL_BYTES = 2**30
"""Largest channel state of one environment copy [bytes] (:func:`quatsync_env.channel.state_bytes`: the
report history, ``(largest delay + link_jitter + 1) x N x m x 3`` float64, and the slots)."""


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
    """Explicit edges ``(src, dst)`` (undirected unless ``directed``); overrides ``graph``."""
    graph_seed: int = 0
    """Seed of ``graph="random_tree"``."""
    directed: bool = False
    """Directed links: over an edge ``(src, dst)`` only ``dst`` receives (from ``src``). The graph must
    have a rooted spanning tree (some agent reaches every agent along src -> dst; with
    ``switching_edges``, their union must), and in leader-follower mode agent 0 must be such a root.
    The paper's graphs are undirected (False)."""

    # --- communication (quatsync_env.channel; the defaults are the paper's instant, lossless links)
    link_delay: int = 0
    """Delay [control periods] of every message: a neighbour's report sent at step t arrives at t + link_delay."""
    edge_delays: Any = None
    """Per-link delays [control periods], one per edge in the order of ``edges`` (the union's order with
    ``switching_edges``); replaces ``link_delay`` when given. In an undirected graph both directions of an
    edge share its delay."""
    link_jitter: int = 0
    """Extra delay drawn uniformly from {0, ..., link_jitter} control periods per link and step."""
    link_loss: float = 0.0
    """Probability that a message is lost; the receiver keeps the newest value it has received."""
    observe_link_age: bool = False
    """Append each neighbour slot's age [s] (how long ago its value was sent) to the observation."""
    switching_edges: Any = None
    """Switching topology: a sequence of edge lists (each a graph over the same agents, in the
    ``directed`` convention); the network uses one at a time, changing every ``switch_period``. The
    neighbour slots are those of their union, which replaces ``graph``/``edges``. None: fixed graph."""
    switch_period: float = 1.0
    """Time [s] each graph of ``switching_edges`` stays in use (rounded to whole control periods, at least one)."""
    switch_mode: str = "cyclic"
    """``"cyclic"`` (the graphs in turn) or ``"random"`` (one drawn uniformly at each switch, per copy)."""

    # --- plant and sensors ----------------------------------------------------------------
    inertia: Any = DEFAULT_INERTIA
    """Inertia ``J_i`` [kg m^2]: one SPD (3, 3) matrix for all agents or one per agent (N, 3, 3)."""
    ref_vectors: Any = DEFAULT_REF_VECTORS
    """Known inertial unit vectors ``a_l``, shape (m, 3), m >= 2, two non-collinear (Assumption 1)."""
    measurement_noise_std: float = 0.0
    """Std of Gaussian noise added to each measured vector before renormalisation (0 = exact)."""
    measurement_bias_std: float = 0.0
    """Std of a sensor bias drawn per episode, agent and vector (Gaussian per component) and added to
    each measured vector before the noise and the renormalisation (0 = unbiased)."""
    disturbance_torque: Any = (0.0, 0.0, 0.0)
    """Constant external torque [N m] on every body, in body axes (quatsync_env.plant)."""
    disturbance_std: float = 0.0
    """Std [N m] of a white Gaussian disturbance torque per axis, drawn each control period and held over it."""
    quat_d_rate: Any = (0.0, 0.0, 0.0)
    """Body-frame angular velocity [rad/s] of the leader's reference: ``Q_d(t) = Q_d(0) (x) exp([w_d t/2, 0])``."""

    # --- time -----------------------------------------------------------------------------
    dt: float = 0.01
    """Control period [s]: the torque is held over it (zero-order hold)."""
    substeps: int = 1
    """RK4 physics substeps per control period at ordinary rates (at most 10,000); a fast-spinning
    body gets more, see ``max_rate`` and ``docs/reliability.md``."""
    max_rate: float = 100.0
    """Largest body rate [rad/s] the episode may reach: a copy in which some ``|omega_i|`` exceeds it
    terminates (reason ``"max_rate"`` in the infos). At every rate, RK4 substeps adapted to each
    body's rate keep the attitude error below 1e-6 rad per second of simulated time; ``max_rate``
    bounds their number (a config needing more than 10,000 per control period is refused)."""
    max_steps: int | None = None
    """Episode length in control periods; None means 40 s of simulated time (``round(40 / dt)``)."""

    # --- actions --------------------------------------------------------------------------
    max_torque: float = 1.0
    """Torque [N m] per unit action: ``tau = max_torque * clip(action, -1, 1)``."""
    actuator_lag: float = 0.0
    """Time constant T [s] of a first-order actuator lag ``T dtau/dt = u - tau`` (quatsync_env.actuator_lag);
    0 = the paper's instantaneous torque."""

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

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        # scalars: checked, then stored as plain Python int / float / bool (numpy scalars are accepted)
        for name, lo_int, hi_int in (
            ("n_agents", 1, MAX_AGENTS),
            ("substeps", 1, dynamics.MAX_SUBSTEPS),
            ("graph_seed", 0, 2**63 - 1),
        ):
            set_(self, name, _int_field(name, getattr(self, name), lo_int, hi_int))
        if self.max_steps is not None:
            set_(self, "max_steps", _int_field("max_steps", self.max_steps, 1, MAX_STEPS, "a positive integer or None"))
        for name, choices in (("mode", MODES), ("init_attitude", INIT_ATTITUDES), ("graph", graph_mod.GRAPH_KINDS)):
            v = getattr(self, name)
            if not isinstance(v, str) or v not in choices:
                if name == "graph" and isinstance(v, str):
                    raise ValueError(f"unknown graph {v!r}; expected one of {choices} or explicit edges")
                raise ValueError(f"{name} must be one of {choices}, got {v!r}")
            set_(self, name, str(v))
        set_(self, "dt", _float_field("dt", self.dt, MIN_DT, math.inf))
        for name, hi in (
            ("max_torque", math.inf),
            ("omega_obs_bound", MAX_OBS_BOUND),
            ("max_rate", math.inf),
            ("precision_eps", math.inf),
        ):
            set_(self, name, _float_field(name, getattr(self, name), 0.0, hi, positive=True))
        for name, hi in (
            ("measurement_noise_std", MAX_NOISE_STD),
            ("w_attitude", math.inf),
            ("w_leader", math.inf),
            ("w_kinetic", math.inf),
            ("w_effort", math.inf),
            ("w_precision", math.inf),
            ("actuator_lag", math.inf),
            ("init_max_rate", self.max_rate),
            ("init_max_angle_deg", 180.0),
        ):
            set_(self, name, _float_field(name, getattr(self, name), 0.0, hi))
        if self.max_steps is None and round(40.0 / self.dt) < 1:
            raise ValueError(
                f"dt = {self.dt!r} leaves no control period in the default 40 s episode; pass max_steps or a smaller dt"
            )
        for name in ("include_angular_velocity", "shared_reward"):
            v = getattr(self, name)
            if not isinstance(v, (bool, np.bool_)):
                raise ValueError(f"{name} must be a bool, got {v!r}")
            set_(self, name, bool(v))

        # graph: explicit edges are kept as given (and survive replace()); otherwise derived from `graph`
        if self.edges is not None:
            if isinstance(self.edges, (str, bytes)) or not hasattr(self.edges, "__iter__"):
                raise ValueError(f"edges must be a sequence of (src, dst) pairs, got {self.edges!r}")
            edges = tuple(self.edges)
        else:
            edges = graph_mod.make_edges(self.graph, self.n_agents, self.graph_seed)
        if not isinstance(self.directed, (bool, np.bool_)):
            raise ValueError(f"directed must be a bool, got {self.directed!r}")
        set_(self, "directed", bool(self.directed))
        switching = self._switching_graphs()
        if switching is not None:
            if self.edges is not None:
                raise ValueError(
                    "give either edges or switching_edges (the slots are those of the switching graphs' union)"
                )
            union: list[tuple[int, int]] = []
            for sub in switching:
                for e in sub.edges:
                    key = (int(e[0]), int(e[1]))
                    if key not in union and (self.directed or key[::-1] not in union):
                        union.append(key)
            edges = tuple(union)
        try:
            g = graph_mod.Graph.from_edges(
                self.n_agents, edges, directed=self.directed, warn_not_tree=switching is None
            )
        except ValueError as e:
            raise ValueError(f"edges: {e}" if self.edges is not None else str(e)) from None
        if g.directed and self.leader_follower:
            # only the leader (agent 0) knows Q_d (Problem 2): every agent must hear it, directly or relayed
            deaf = np.setdiff1d(np.arange(g.n_agents), g.reached_from(0)).tolist()
            if deaf:
                raise ValueError(
                    f"mode='leader_follower' on the directed graph {graph_mod.edges_repr(g.edges)} needs the leader "
                    f"(agent 0) to be a root, reaching every agent along src -> dst (dst listens to src): agents "
                    f"{deaf[:20]}{' ...' if len(deaf) > 20 else ''} never hear from agent 0, so they cannot learn Q_d "
                    f"(roots of this graph: {g.roots().tolist()[:20]})"
                )
        if switching is not None:
            masks = np.stack([g.slot_mask_of(sub.edges) for sub in switching])
            masks.setflags(write=False)
            set_(self, "_switching_masks", masks)
        else:
            set_(self, "_switching_masks", None)
        set_(self, "_explicit_edges", self.edges is not None)
        set_(self, "edges", tuple(tuple(int(x) for x in e) for e in g.edges))
        set_(self, "_graph", g)
        self._check_channel()

        # inertia
        n = self.n_agents
        j = _as_float_array("inertia", self.inertia)
        if j.shape == (3, 3):
            j = np.broadcast_to(j, (n, 3, 3))
        if j.shape != (n, 3, 3):
            raise ValueError(f"inertia must have shape (3, 3) or ({n}, 3, 3), got {j.shape}")
        if j.size and np.abs(j).max() > MAX_INERTIA:  # beyond it the eigenvalues below overflow
            raise ValueError(
                f"inertia entries must be at most {MAX_INERTIA:g} kg m^2 in magnitude, got {np.abs(j).max():g}"
            )
        # all agents at once (vectorised: 10^6 agents validate in a second); the first bad one is named
        # relative tolerance: an inertia of 1e-12 kg m^2 may not be asymmetric by 1e-12
        asym = np.abs(j - np.swapaxes(j, -1, -2)).max(axis=(-2, -1)) > 1e-12 * np.abs(j).max(axis=(-2, -1))
        if asym.any():
            i = int(np.argmax(asym))
            raise ValueError(f"inertia of agent {i} is not symmetric: {j[i].tolist()}")
        evs = np.linalg.eigvalsh(j)
        if not (evs.min(axis=-1) > 0).all():
            i = int(np.argmax(~(evs.min(axis=-1) > 0)))
            raise ValueError(
                f"inertia of agent {i} is not positive definite (eigenvalues {evs[i].tolist()}): {j[i].tolist()}"
            )
        j = 0.5 * (j + np.swapaxes(j, -1, -2))  # exactly symmetric (rounding-level asymmetry removed)
        set_(self, "inertia", _readonly(j))
        # the largest torque a body can feel: the actuators' plus the disturbance (random part drawn
        # within +-DISTURBANCE_SIGMAS std per axis, quatsync_env.plant); per axis, as max_torque is
        per_axis = self.max_torque + float(np.abs(self.disturbance_torque).max())
        per_axis += DISTURBANCE_SIGMAS * self.disturbance_std
        rule = dynamics.adaptive_rule(j, self.dt, per_axis, self.substeps)
        k, dw = rule[0], rule[1]
        r = self.max_rate + dw
        most = k * r * math.sqrt(math.sqrt(r))
        if not most <= dynamics.MAX_SUBSTEPS:
            raise ValueError(
                f"max_rate = {self.max_rate!r} with dt = {self.dt!r}, max_torque = {self.max_torque!r}, "
                f"disturbance_torque = {self.disturbance_torque.tolist()}, disturbance_std = {self.disturbance_std!r} "
                f"and this inertia needs {most:.3g} RK4 substeps per control period near max_rate; at most "
                f"{dynamics.MAX_SUBSTEPS} are allowed: lower max_rate, dt, max_torque or the disturbance"
            )
        set_(self, "_substep_rule", rule)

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
        # every reward term stays finite: |b_i - b_j|^2 <= 4, |omega| <= about max_rate, |tau|^2 <= 3 max_torque^2
        lam = np.linalg.eigvalsh(j)
        rate = (self.max_rate + dw) * math.sqrt(float((lam[:, 2] / lam[:, 0]).max()))
        terms = {
            ("w_attitude", "reward_vector_weights"): self.w_attitude * 4.0 * float(c.sum()) * g.max_degree,
            ("w_leader", "reward_vector_weights"): self.w_leader * 4.0 * float(c.sum()),
            ("w_kinetic", "inertia", "max_rate"): self.w_kinetic * 0.5 * float(lam[:, 2].max()) * rate * rate,
            ("w_effort", "max_torque"): self.w_effort * 3.0 * self.max_torque**2,
        }
        for names, bound in terms.items():
            if not self.dt * bound < MAX_REWARD_TERM:
                raise ValueError(
                    f"the reward term of {names[0]} can reach {self.dt * bound:.3g} (above {MAX_REWARD_TERM:g}) with "
                    + ", ".join(f"{n} = {getattr(self, n)!r}" for n in names)
                    + f": lower {' or '.join(names)}"
                )

        self._check_precision(terms)

        # explicit initial conditions
        if self.init_quat is not None:
            set_(self, "init_quat", _readonly(check_quaternions("init_quat", self.init_quat, (n, 4))))
        if self.init_omega is not None:
            set_(self, "init_omega", _readonly(check_omega("init_omega", self.init_omega, n, self.max_rate)))
        if self.quat_d is not None:
            set_(self, "quat_d", _readonly(check_quaternions("quat_d", self.quat_d, (4,))))
        self._check_memory()

    def _check_precision(self, terms: dict[tuple[str, ...], float]) -> None:
        """With ``w_precision > 0``: ``cost / precision_eps`` must stay within float range (else the
        precision term is infinite) and the term itself below ``MAX_REWARD_TERM``."""
        if not self.w_precision > 0.0:
            return
        cost = sum(v for k, v in terms.items() if k[0] != "w_effort")  # the cost the precision term reads
        ratio = cost / self.precision_eps
        if not math.isfinite(ratio) or not self.dt * self.w_precision * math.log10(1.0 + ratio) < MAX_REWARD_TERM:
            raise ValueError(
                f"precision_eps = {self.precision_eps!r} with w_precision = {self.w_precision!r}: the precision term "
                f"reads cost / precision_eps up to {ratio:.3g} (the cost can reach {cost:.3g}), beyond float range "
                "or above the largest reward term: raise precision_eps or lower the reward weights"
            )

    def _check_memory(self) -> None:
        """The channel's state of one copy must fit ``MAX_CHANNEL_BYTES`` (the delay history grows with
        ``N x (largest delay + link_jitter)``)."""
        from .channel import state_bytes

        size = state_bytes(self)
        if size > MAX_CHANNEL_BYTES:
            raise ValueError(
                f"the channel state needs {size / 2**30:.3g} GiB per environment copy (n_agents = {self.n_agents}, "
                f"largest delay {self.max_delay} + link_jitter {self.link_jitter} control periods, "
                f"{self.n_vectors} vectors), above the {MAX_CHANNEL_BYTES / 2**30:g} GiB cap: lower link_delay / "
                "edge_delays, link_jitter or n_agents"
            )

    def _switching_graphs(self) -> list[graph_mod.Graph] | None:
        """Validate ``switching_edges`` (stored as a tuple of edge tuples) and build each graph."""
        se = self.switching_edges
        if se is None:
            return None
        if isinstance(se, (str, bytes)) or not hasattr(se, "__iter__"):
            raise ValueError(f"switching_edges must be a sequence of edge lists, got {se!r}")
        subs = []
        for k, sub in enumerate(se):
            if isinstance(sub, (str, bytes)) or not hasattr(sub, "__iter__"):
                raise ValueError(f"switching_edges[{k}] must be a sequence of (src, dst) pairs, got {sub!r}")
            try:
                pairs = tuple(tuple(e) for e in sub)
                # a member graph may be disconnected (a link drop); only their union must be connected
                subs.append(_member_graph(self.n_agents, pairs, self.directed))
            except (TypeError, ValueError) as e:
                raise ValueError(f"switching_edges[{k}]: {e}") from None
        if len(subs) < 1:
            raise ValueError("switching_edges must hold at least one edge list")
        object.__setattr__(self, "switching_edges", tuple(tuple(map(tuple, s.edges.tolist())) for s in subs))
        return subs

    def _check_channel(self) -> None:
        set_ = object.__setattr__
        for name in ("link_delay", "link_jitter"):
            set_(self, name, _int_field(name, getattr(self, name), 0, MAX_LINK_DELAY))
        if self.edge_delays is not None:
            ed = self.edge_delays
            if isinstance(ed, (str, bytes)) or not hasattr(ed, "__iter__"):
                raise ValueError(f"edge_delays must be a sequence of integers (one per edge) or None, got {ed!r}")
            ed = tuple(_int_field(f"edge_delays[{k}]", v, 0, MAX_LINK_DELAY) for k, v in enumerate(ed))
            if len(ed) != self.graph_obj.n_edges:
                n = self.graph_obj.n_edges
                raise ValueError(f"edge_delays has {len(ed)} entries for {n} edges; give one per edge")
            set_(self, "edge_delays", ed)
        if self.max_delay + self.link_jitter > MAX_LINK_DELAY:
            raise ValueError(
                f"the largest delay + link_jitter = {self.max_delay + self.link_jitter} exceeds "
                f"{MAX_LINK_DELAY} control periods (link_delay / edge_delays)"
            )
        set_(self, "link_loss", _float_field("link_loss", self.link_loss, 0.0, 1.0))
        if self.link_loss >= 1.0:
            raise ValueError(f"link_loss must be below 1 (every message lost), got {self.link_loss!r}")
        if not isinstance(self.observe_link_age, (bool, np.bool_)):
            raise ValueError(f"observe_link_age must be a bool, got {self.observe_link_age!r}")
        set_(self, "observe_link_age", bool(self.observe_link_age))
        # at most MAX_STEPS control periods (an episode's longest), so the period in steps is a finite integer
        longest = MAX_STEPS * self.dt
        set_(self, "switch_period", _float_field("switch_period", self.switch_period, 0.0, longest, positive=True))
        if not isinstance(self.switch_mode, str) or self.switch_mode not in SWITCH_MODES:
            raise ValueError(f"switch_mode must be one of {SWITCH_MODES}, got {self.switch_mode!r}")
        set_(
            self,
            "measurement_bias_std",
            _float_field("measurement_bias_std", self.measurement_bias_std, 0.0, MAX_NOISE_STD),
        )
        set_(self, "disturbance_std", _float_field("disturbance_std", self.disturbance_std, 0.0, math.inf))
        for name in ("disturbance_torque", "quat_d_rate"):
            v = _as_float_array(name, getattr(self, name))
            if v.shape != (3,):
                raise ValueError(f"{name} must have shape (3,), got {v.shape}")
            set_(self, name, _readonly(v))
        if np.any(self.quat_d_rate != 0.0) and not self.leader_follower:
            raise ValueError("quat_d_rate moves the leader's reference: it needs mode='leader_follower'")
        with np.errstate(over="ignore"):
            rate = float(np.linalg.norm(self.quat_d_rate))
        if not rate <= self.max_rate:  # also an overflowing norm
            raise ValueError(
                f"quat_d_rate = {self.quat_d_rate.tolist()} turns the reference at {rate:.3g} rad/s, above "
                f"max_rate = {self.max_rate:g}: a leader tracking it would end the episode"
            )

    # ------------------------------------------------------------------------------------
    @property
    def switching_masks(self) -> NDArray | None:
        """(G, N, D) float: the neighbour slots each switching graph uses (None without switching)."""
        return self._switching_masks  # type: ignore[attr-defined]

    @property
    def max_delay(self) -> int:
        """The largest link delay [control periods] before jitter (``edge_delays`` or ``link_delay``)."""
        return max(self.edge_delays, default=0) if self.edge_delays is not None else self.link_delay

    @property
    def disturbed(self) -> bool:
        """Whether an external disturbance torque acts (``disturbance_torque`` or ``disturbance_std``)."""
        return bool(np.any(self.disturbance_torque != 0.0)) or self.disturbance_std > 0.0

    @property
    def channel_active(self) -> bool:
        """Whether messages can arrive late or get lost (else the channel stage is skipped)."""
        return self.max_delay > 0 or self.link_jitter > 0 or self.link_loss > 0.0

    def slot_delays(self) -> NDArray:
        """(N, D) int64: the delay [control periods] of the link behind each neighbour slot (0 for padding)."""
        g = self.graph_obj
        if self.edge_delays is None:
            return np.where(g.neighbor_index >= 0, self.link_delay, 0).astype(np.int64)
        of_edge = {}
        for k, (u, v) in enumerate(g.edges.tolist()):
            of_edge[(u, v)] = self.edge_delays[k]
            if not g.directed:
                of_edge[(v, u)] = self.edge_delays[k]
        out = np.zeros(g.neighbor_index.shape, dtype=np.int64)
        for i, row in enumerate(g.neighbor_index.tolist()):
            for k, j in enumerate(row):
                if j >= 0:
                    out[i, k] = of_edge[(j, i)]
        return out

    @property
    def switch_period_steps(self) -> int:
        """``switch_period`` in whole control periods (at least 1)."""
        return max(1, int(round(self.switch_period / self.dt)))

    @property
    def graph_obj(self) -> graph_mod.Graph:
        """The validated :class:`~quatsync_env.graph.Graph`."""
        return self._graph  # type: ignore[attr-defined]

    @property
    def substep_rule(self) -> tuple[float, float, float, float]:
        """``(k, dw, w_fixed^2, c)`` of :func:`quatsync_env.dynamics.substep_counts` for this scenario."""
        return self._substep_rule  # type: ignore[attr-defined]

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
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SyncConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``TypeError``. The controller settings that
        configs saved by version 0.1 may hold (:data:`quatsync_env._compat.MOVED_FIELDS`) are dropped, with a
        warning when they differ from the controller's defaults (identity ``P_i(0)``, the paper's gains)."""
        d = dict(d)
        drop_moved(d)
        if d.get("edges") is not None:
            d["edges"] = tuple(tuple(e) for e in d["edges"])
        return apply_overrides(None, d)


SyncConfig.__init__ = refusing_moved(SyncConfig.__init__)  # type: ignore[method-assign]


def _member_graph(n_agents: int, pairs: tuple, directed: bool) -> graph_mod.Graph:
    """One graph of ``switching_edges``: validated edges; it need not be connected."""
    return graph_mod.Graph.from_edges(n_agents, pairs, warn_not_tree=False, directed=directed, connected=False)


def _plain(v: Any) -> Any:
    """Arrays, numpy scalars, tuples and mappings as plain JSON-serialisable Python values."""
    if isinstance(v, (np.ndarray, np.generic)):
        return v.tolist()
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    return v


_FIELD_NAMES = frozenset(f.name for f in dataclasses.fields(SyncConfig))


def apply_overrides(config: SyncConfig | None, overrides: Mapping[str, Any]) -> SyncConfig:
    """Return ``config`` (default ``SyncConfig()``) with ``overrides`` applied.

    Raises ``TypeError`` naming unknown keys, ``ValueError`` for bad values. Explicit ``edges``
    survive every override except a new ``n_agents`` (edges of another size cannot carry over; the
    graph is then derived from ``graph``); edges derived from ``graph`` are derived again.
    """
    base = SyncConfig() if config is None else config
    if not isinstance(base, SyncConfig):
        raise TypeError(f"config must be a SyncConfig or None, got {type(base).__name__}")
    if not isinstance(overrides, Mapping) or not all(isinstance(k, str) for k in overrides):
        raise TypeError(f"overrides must be a mapping with str keys, got {overrides!r}")
    refuse_moved(overrides)
    unknown = sorted(set(overrides) - _FIELD_NAMES)
    if unknown:
        raise TypeError(f"unknown SyncConfig key(s) {unknown}; valid keys are {sorted(_FIELD_NAMES)}")
    if not overrides:
        return base
    overrides = dict(overrides)
    explicit = base._explicit_edges  # type: ignore[attr-defined]
    if "n_agents" in overrides and "edges" not in overrides and _differs(overrides["n_agents"], base.n_agents):
        overrides["edges"] = None  # edges of another size cannot carry over: derive them from `graph`
    if "n_agents" in overrides and _differs(overrides["n_agents"], base.n_agents):
        # per-agent arrays of the old size cannot carry over
        for name in ("init_quat", "init_omega"):
            overrides.setdefault(name, None)
        if np.ndim(base.inertia) == 3 and "inertia" not in overrides:
            inertia = np.asarray(base.inertia)
            if np.allclose(inertia, inertia[0]):
                overrides["inertia"] = inertia[0]
    if not explicit and "edges" not in overrides:
        overrides["edges"] = None  # stays derived from `graph` (base.edges holds the resolved ones)
    return dataclasses.replace(base, **overrides)


def _differs(a: Any, b: Any) -> bool:
    try:
        return bool(a != b)
    except Exception:  # noqa: BLE001 - an odd value: let validation name it
        return True
