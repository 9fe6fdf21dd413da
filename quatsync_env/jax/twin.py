r"""The step as pure JAX functions: a twin of :mod:`quatsync_env.pipeline`, jit-, vmap- and grad-able.

One environment copy (``N`` agents) per call; batches come from ``jax.vmap`` (:func:`reset_batch`,
:func:`step_batch`). The state is a :class:`TwinState` pytree, the scenario a :class:`TwinParams`
pytree built from a :class:`~quatsync_env.config.SyncConfig` by :meth:`TwinParams.from_config`.

The stages are those of the numba pipeline, in the same order (``ARCHITECTURE.md``)::

    actuate     clip the action, scale it to torque, add the disturbance
    transition  RK4 of eqs. (1)-(2) (\label{eq:followersa}, \label{eq:followersb}), torque held, adaptive substeps
    measure     eq. (3) (\label{vector}), plus sensor bias and noise
    reference   the leader's b_d, eq. (4) (\label{l2})
    channel     delays, losses, switching links
    observe     the per-agent observation vector (quatsync_env.layout.ObsLayout)
    reward      attitude, leader, kinetic and effort terms, then the optional precision term
    metrics     max edge angle, max rate, angles to Q_d; termination above max_rate, truncation at the horizon

:func:`step_core` is deterministic: it takes the step's random inputs as a :class:`Draws` (the arrays
the numba kernel receives from :class:`~quatsync_env.core.Simulator`), so that the twin can be fed the
numba simulator's own draws and compared with it; :func:`step` draws them from a JAX key
(:func:`draw_step`). Likewise :func:`reset_core` takes an initial state and :func:`reset` draws one.
The random streams of :func:`step` and :func:`reset` are JAX's, not numpy's: the twin and the numba
simulator agree draw for draw only when fed the same draws.

Substeps. The numba transition gives each body ``n = ceil(k r^(5/4))`` RK4 substeps above a rate
threshold (:func:`quatsync_env.dynamics.substep_count`). With ``substep_bound=None`` (the default) the
twin runs them in a ``lax.while_loop`` up to the largest count of the step, each body masked past its
own, so that it equals the numba step at every rate; reverse-mode differentiation (``jax.grad``)
cannot pass a ``while_loop``. With ``substep_bound=K`` (an int, at least ``substeps``) it runs ``K``
masked iterations (a ``scan``): differentiable, the same as the numba step while no body needs more
than ``K`` substeps, and ``info["substeps_capped"]`` counts the bodies that got ``K`` instead.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..config import DISTURBANCE_SIGMAS, SyncConfig
from ..dynamics import MAX_SUBSTEPS
from ..layout import ObsLayout
from ..rewards import link_share

__all__ = [
    "Draws",
    "TwinParams",
    "TwinState",
    "draw_reset",
    "draw_step",
    "observation",
    "reset",
    "reset_batch",
    "reset_core",
    "step",
    "step_batch",
    "step_core",
]

DEG = 180.0 / math.pi
INT = jnp.int32


COVERED_FIELDS = frozenset(
    """n_agents mode graph edges graph_seed directed link_delay edge_delays link_jitter link_loss observe_link_age
    switching_edges switch_period switch_mode inertia ref_vectors measurement_noise_std measurement_bias_std
    disturbance_torque disturbance_std quat_d_rate dt substeps max_rate max_steps max_torque include_angular_velocity
    omega_obs_bound reward_vector_weights w_attitude w_leader w_kinetic w_effort shared_reward w_precision
    precision_eps init_attitude init_max_angle_deg init_max_rate init_quat init_omega quat_d""".split()
)
"""The :class:`~quatsync_env.config.SyncConfig` fields the twin implements; a config that sets any other
field away from its default is refused by :meth:`TwinParams.from_config`, naming it."""


def _check_covered(config: SyncConfig) -> None:
    default = SyncConfig()
    for f in dataclasses.fields(SyncConfig):
        if f.name in COVERED_FIELDS:
            continue
        v, d = getattr(config, f.name), getattr(default, f.name)
        same = v is d or (v is not None and d is not None and np.array_equal(np.asarray(v), np.asarray(d)))
        if not same:
            raise ValueError(f"the JAX twin does not implement SyncConfig.{f.name} (= {v!r}); leave it at {d!r}")


@dataclasses.dataclass(frozen=True)
class TwinParams:
    """The scenario as a pytree: arrays (leaves) and the static structure (hashable metadata).

    Build it with :meth:`from_config`; the leaves are in the float dtype asked for (float64 needs
    ``jax.config.update("jax_enable_x64", True)``). Shapes: ``N`` agents, ``m`` reference vectors,
    ``D`` neighbour slots, ``M`` edges, ``G`` switching graphs.
    """

    # --- leaves: float arrays
    inertia: Any  # (N, 3, 3) [kg m^2]
    inertia_inv: Any  # (N, 3, 3)
    ref_vectors: Any  # (m, 3) the a_l
    weights: Any  # (m,) the c_l
    link_share: Any  # the share of an edge's term each receiving end pays (rewards.link_share)
    leader_flag: Any  # (N,)
    nbr_mask: Any  # (N, D) 1.0 for a used slot
    switch_masks: Any  # (G, N, D) (G = 1 without switching: the fixed mask)
    max_torque: Any
    dt: Any  # [s]
    noise_std: Any
    bias_std: Any
    omega_bound: Any  # [rad/s]
    k: Any  # (4,) -dt times w_attitude, w_leader, w_kinetic, w_effort
    w_precision: Any
    precision_eps: Any
    max_rate: Any  # [rad/s]
    disturbance_torque: Any  # (3,) [N m]
    disturbance_std: Any  # [N m]
    quat_d_rate: Any  # (3,) [rad/s]
    rule: Any  # (4,) (k, dw, w_fixed^2, c) of quatsync_env.dynamics.adaptive_rule
    link_loss: Any
    init_max_rate: Any  # [rad/s]
    init_max_angle: Any  # [rad]
    init_quat: Any  # (N, 4) (used when given)
    init_omega: Any  # (N, 3)
    quat_d_fixed: Any  # (4,)
    # --- leaves: integer arrays
    nbr_index: Any  # (N, D) int32, -1 padded
    edges: Any  # (M, 2) int32
    base_delay: Any  # (N, D) int32 [control periods]
    # --- static structure
    n_agents: int = dataclasses.field(metadata={"static": True}, default=10)
    n_vectors: int = dataclasses.field(metadata={"static": True}, default=2)
    max_degree: int = dataclasses.field(metadata={"static": True}, default=1)
    obs_dim: int = dataclasses.field(metadata={"static": True}, default=0)
    history: int = dataclasses.field(metadata={"static": True}, default=1)
    n_graphs: int = dataclasses.field(metadata={"static": True}, default=1)
    switching: bool = dataclasses.field(metadata={"static": True}, default=False)
    switch_random: bool = dataclasses.field(metadata={"static": True}, default=False)
    switch_period: int = dataclasses.field(metadata={"static": True}, default=1)
    channel_active: bool = dataclasses.field(metadata={"static": True}, default=False)
    link_jitter: int = dataclasses.field(metadata={"static": True}, default=0)
    lossy: bool = dataclasses.field(metadata={"static": True}, default=False)
    leader_follower: bool = dataclasses.field(metadata={"static": True}, default=False)
    include_omega: bool = dataclasses.field(metadata={"static": True}, default=False)
    include_age: bool = dataclasses.field(metadata={"static": True}, default=False)
    shared_reward: bool = dataclasses.field(metadata={"static": True}, default=False)
    disturbed: bool = dataclasses.field(metadata={"static": True}, default=False)
    random_disturbance: bool = dataclasses.field(metadata={"static": True}, default=False)
    noisy: bool = dataclasses.field(metadata={"static": True}, default=False)
    biased: bool = dataclasses.field(metadata={"static": True}, default=False)
    moving_reference: bool = dataclasses.field(metadata={"static": True}, default=False)
    precision: bool = dataclasses.field(metadata={"static": True}, default=False)
    substeps: int = dataclasses.field(metadata={"static": True}, default=1)
    substep_bound: int | None = dataclasses.field(metadata={"static": True}, default=None)
    horizon: int = dataclasses.field(metadata={"static": True}, default=4000)
    init_mode: str = dataclasses.field(metadata={"static": True}, default="uniform")
    omega_given: bool = dataclasses.field(metadata={"static": True}, default=False)
    quat_d_given: bool = dataclasses.field(metadata={"static": True}, default=False)

    @property
    def layout(self) -> ObsLayout:
        return ObsLayout(self.n_vectors, self.max_degree, self.include_omega, self.include_age)

    @property
    def dtype(self):
        return self.dt.dtype

    @classmethod
    def from_config(cls, config: SyncConfig, dtype: Any = None, substep_bound: int | None = None) -> TwinParams:
        """The twin's parameters for ``config``.

        Args:
            config: the scenario: every :class:`~quatsync_env.config.SyncConfig` field of :data:`COVERED_FIELDS`
                (all of them at present); another set away from its default raises ``ValueError`` naming it.
            dtype: ``jnp.float64`` or ``jnp.float32``; None takes float64 when x64 is enabled, else float32.
            substep_bound: None for the exact adaptive substeps (``lax.while_loop``), or a fixed number
                ``K >= config.substeps`` of masked substep iterations (differentiable; module docstring).
        """
        if not isinstance(config, SyncConfig):
            raise TypeError(f"config must be a SyncConfig, got {type(config).__name__}")
        _check_covered(config)
        x64 = bool(jax.config.jax_enable_x64)  # type: ignore[attr-defined]  # jax declares its flags at runtime only
        if dtype is None:
            dtype = jnp.float64 if x64 else jnp.float32
        dtype = jnp.dtype(dtype)
        if dtype not in (jnp.dtype(jnp.float64), jnp.dtype(jnp.float32)):
            raise ValueError(f"dtype must be float64 or float32, got {dtype}")
        if dtype == jnp.float64 and not x64:
            raise ValueError("dtype=float64 needs jax_enable_x64: call jax.config.update('jax_enable_x64', True) first")
        if substep_bound is not None:
            if isinstance(substep_bound, bool) or not isinstance(substep_bound, (int, np.integer)):
                raise ValueError(f"substep_bound must be None or an integer, got {substep_bound!r}")
            if not config.substeps <= substep_bound <= MAX_SUBSTEPS:
                raise ValueError(
                    f"substep_bound = {substep_bound} must lie in [substeps = {config.substeps}, {MAX_SUBSTEPS}]"
                )
            substep_bound = int(substep_bound)
        if config.horizon > 2**31 - 2:
            raise ValueError(f"max_steps = {config.horizon} exceeds the twin's int32 step counter (2**31 - 2)")
        g = config.graph_obj
        N, m, D = config.n_agents, config.n_vectors, g.max_degree
        layout = ObsLayout.from_config(config)

        def f(x):
            return jnp.asarray(np.asarray(x, dtype=np.float64), dtype=dtype)

        def i(x):
            return jnp.asarray(np.asarray(x, dtype=np.int64), dtype=INT)

        masks = config.switching_masks
        switching = masks is not None
        if masks is None:
            masks = np.asarray(g.neighbor_mask, dtype=np.float64)[None]
        channel = config.channel_active
        leader_flag = np.zeros(N)
        if config.leader_follower:
            leader_flag[0] = 1.0
        s = -config.dt
        return cls(
            inertia=f(config.inertia),
            inertia_inv=f(np.linalg.inv(config.inertia)),
            ref_vectors=f(config.ref_vectors),
            weights=f(config.reward_vector_weights),
            link_share=f(link_share(config.directed)),
            leader_flag=f(leader_flag),
            nbr_mask=f(g.neighbor_mask),
            switch_masks=f(masks),
            max_torque=f(config.max_torque),
            dt=f(config.dt),
            noise_std=f(config.measurement_noise_std),
            bias_std=f(config.measurement_bias_std),
            omega_bound=f(config.omega_obs_bound),
            k=f([s * config.w_attitude, s * config.w_leader, s * config.w_kinetic, s * config.w_effort]),
            w_precision=f(config.w_precision),
            precision_eps=f(config.precision_eps),
            max_rate=f(config.max_rate),
            disturbance_torque=f(config.disturbance_torque),
            disturbance_std=f(config.disturbance_std),
            quat_d_rate=f(config.quat_d_rate),
            rule=f(config.substep_rule),
            link_loss=f(config.link_loss),
            init_max_rate=f(config.init_max_rate),
            init_max_angle=f(math.radians(config.init_max_angle_deg)),
            init_quat=f(config.init_quat if config.init_quat is not None else np.tile([0.0, 0, 0, 1], (N, 1))),
            init_omega=f(config.init_omega if config.init_omega is not None else np.zeros((N, 3))),
            quat_d_fixed=f(config.quat_d if config.quat_d is not None else [0.0, 0, 0, 1]),
            nbr_index=i(g.neighbor_index),
            edges=i(np.asarray(g.edges).reshape(-1, 2)),
            base_delay=i(config.slot_delays() if channel else np.zeros((N, D))),
            n_agents=N,
            n_vectors=m,
            max_degree=D,
            obs_dim=layout.dim,
            history=config.max_delay + config.link_jitter + 1 if channel else 1,
            n_graphs=int(masks.shape[0]),
            switching=switching,
            switch_random=switching and config.switch_mode == "random",
            switch_period=config.switch_period_steps,
            channel_active=channel,
            link_jitter=config.link_jitter,
            lossy=config.link_loss > 0.0,
            leader_follower=config.leader_follower,
            include_omega=config.include_angular_velocity,
            include_age=config.observe_link_age,
            shared_reward=config.shared_reward,
            disturbed=config.disturbed,
            random_disturbance=config.disturbance_std > 0.0,
            noisy=config.measurement_noise_std > 0.0,
            biased=config.measurement_bias_std > 0.0,
            moving_reference=config.leader_follower and bool(np.any(config.quat_d_rate != 0.0)),
            precision=config.w_precision > 0.0,
            substeps=config.substeps,
            substep_bound=substep_bound,
            horizon=config.horizon,
            init_mode="given" if config.init_quat is not None else config.init_attitude,
            omega_given=config.init_omega is not None,
            quat_d_given=config.quat_d is not None,
        )

    def replace(self, **kw: Any) -> TwinParams:
        return dataclasses.replace(self, **kw)


_STATIC = [f.name for f in dataclasses.fields(TwinParams) if f.metadata.get("static")]
_DATA = [f.name for f in dataclasses.fields(TwinParams) if not f.metadata.get("static")]
jax.tree_util.register_dataclass(TwinParams, data_fields=_DATA, meta_fields=_STATIC)


class TwinState(NamedTuple):
    """One copy's state (a pytree). Shapes: ``H`` = largest delay + jitter + 1 with an active channel, else 1."""

    quat: Any  # (N, 4) scalar-last
    omega: Any  # (N, 3) [rad/s]
    quat_d: Any  # (4,) the leader's reference now (identity in leaderless mode)
    quat_d0: Any  # (4,) Q_d at the start of the episode
    steps: Any  # () int32
    terminated: Any  # () bool: some body exceeded max_rate; the copy coasts torque-free
    bias: Any  # (N, m, 3) this episode's sensor bias
    hist: Any  # (H, N, m, 3) the channel's ring of reports
    received: Any  # (N, D, m, 3) what each slot holds
    sent_time: Any  # (N, D) int32
    age: Any  # (N, D) int32 [control periods]
    graph: Any  # () int32 index of the active switching graph
    obs: Any  # (N, obs_dim) the observation after the last reset or step


class Draws(NamedTuple):
    """One step's random inputs, as the numba kernel receives them (unused fields are ignored)."""

    disturbance: Any  # (N, 3) [N m] the disturbance torque (constant part included)
    noise: Any  # (N, m, 3) standard normal sensor noise (scaled by noise_std in the stage)
    delay: Any  # (N, D) int32 each link's delay this step [control periods]
    lost: Any  # (N, D) bool: the message on this link is lost
    graph: Any  # () int32 the graph drawn at a switch (switch_mode="random")


# ------------------------------------------------------------------------------------------------
# quaternion and vector helpers (the formulas of quatsync_env.so3's scalar forms)
def _mul(a, b):
    """``Q_a (x) Q_b`` over the last axis (so3.mul_scalar)."""
    a0, a1, a2, a3 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    b0, b1, b2, b3 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    v0 = a3 * b0 + b3 * a0 + (a1 * b2 - a2 * b1)
    v1 = a3 * b1 + b3 * a1 + (a2 * b0 - a0 * b2)
    v2 = a3 * b2 + b3 * a2 + (a0 * b1 - a1 * b0)
    return jnp.stack([v0, v1, v2, a3 * b3 - (a0 * b0 + a1 * b1 + a2 * b2)], axis=-1)


def _conj(q):
    return q * jnp.asarray([-1.0, -1.0, -1.0, 1.0], dtype=q.dtype)


def _rotate_inv(q, x):
    """``R(Q)^T x`` (so3.rotate_inv_scalar); q (..., 4), x (..., 3) broadcast."""
    q0, q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    x0, x1, x2 = x[..., 0], x[..., 1], x[..., 2]
    d = q3 * q3 - (q0 * q0 + q1 * q1 + q2 * q2)
    vx = q0 * x0 + q1 * x1 + q2 * x2
    y0 = d * x0 + 2.0 * (vx * q0 - q3 * (q1 * x2 - q2 * x1))
    y1 = d * x1 + 2.0 * (vx * q1 - q3 * (q2 * x0 - q0 * x2))
    y2 = d * x2 + 2.0 * (vx * q2 - q3 * (q0 * x1 - q1 * x0))
    return jnp.stack([y0, y1, y2], axis=-1)


def _body_vectors(q, ref):
    """Eq. (3): ``b^l = R(Q)^T a_l``; q (..., 4), ref (m, 3) -> (..., m, 3)."""
    return _rotate_inv(q[..., None, :], ref)


def _exp_map(v):
    """``[sin|v| v/|v|, cos|v|]`` (so3.exp_map, series below 1e-4)."""
    n = jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True))
    small = n < 1e-4
    n2 = n * n
    sinc = jnp.where(small, 1.0 - n2 / 6.0 + n2 * n2 / 120.0, jnp.sin(n) / jnp.where(small, 1.0, n))
    return jnp.concatenate([sinc * v, jnp.cos(n)], axis=-1)


def _matvec(J, w):
    """``J w`` per body, summed in the numba order; J (N, 3, 3), w (N, 3)."""
    w0, w1, w2 = w[:, 0:1], w[:, 1:2], w[:, 2:3]
    return J[:, :, 0] * w0 + J[:, :, 1] * w1 + J[:, :, 2] * w2


def _cross(a, b):
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


# ------------------------------------------------------------------------------------------------
# the stages
def _deriv(q, w, t, J, Ji):
    """Eqs. (1)-(2) for every body (dynamics.deriv): (dQ/dt (N, 4), dw/dt (N, 3))."""
    q0, q1, q2, q3 = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    w0, w1, w2 = w[:, 0], w[:, 1], w[:, 2]
    dq = jnp.stack(
        [
            0.5 * (q3 * w0 + (q1 * w2 - q2 * w1)),
            0.5 * (q3 * w1 + (q2 * w0 - q0 * w2)),
            0.5 * (q3 * w2 + (q0 * w1 - q1 * w0)),
            -0.5 * (q0 * w0 + q1 * w1 + q2 * w2),
        ],
        axis=-1,
    )
    r = t - _cross(w, _matvec(J, w))
    return dq, _matvec(Ji, r)


def _rk4(q, w, t, J, Ji, h):
    """One RK4 step of length ``h`` (N, 1) for every body, then ``Q <- Q / |Q|`` (dynamics.rk4_body)."""
    hh = 0.5 * h
    h6 = h / 6.0
    k1q, k1w = _deriv(q, w, t, J, Ji)
    k2q, k2w = _deriv(q + hh * k1q, w + hh * k1w, t, J, Ji)
    k3q, k3w = _deriv(q + hh * k2q, w + hh * k2w, t, J, Ji)
    k4q, k4w = _deriv(q + h * k3q, w + h * k3w, t, J, Ji)
    q = q + h6 * (k1q + 2.0 * (k2q + k3q) + k4q)
    w = w + h6 * (k1w + 2.0 * (k2w + k3w) + k4w)
    return q / jnp.sqrt(jnp.sum(q * q, axis=-1, keepdims=True)), w


def substep_counts(omega, torque, params: TwinParams):
    """Each body's RK4 substeps for this control period (dynamics.substep_count), (N,) int32."""
    rk, rfixed2, rc = params.rule[0], params.rule[2], params.rule[3]
    wsq = jnp.sum(omega * omega, axis=-1)
    r = jnp.sqrt(jnp.where(wsq > rfixed2, wsq, 0.0)) + rc * jnp.sqrt(jnp.sum(torque * torque, axis=-1))
    want = rk * r * jnp.sqrt(jnp.sqrt(r))
    adapt = (wsq > rfixed2) & (want > params.substeps)
    n = jnp.minimum(jnp.ceil(jnp.where(adapt, want, 1.0)), MAX_SUBSTEPS).astype(INT)
    return jnp.where(adapt, n, params.substeps)


def transition(quat, omega, torque, params: TwinParams):
    """The transition stage: every body over ``dt`` with its torque held, adaptive substeps (module
    docstring). Returns ``(quat, omega, counts, capped)``: counts (N,) the substeps each body needs,
    capped (N,) bool for a body given ``substep_bound`` instead."""
    J, Ji = params.inertia, params.inertia_inv
    n = substep_counts(omega, torque, params)
    bound = params.substep_bound
    used = n if bound is None else jnp.minimum(n, bound)
    h = (params.dt / used.astype(quat.dtype))[:, None]

    def body(it, qw):
        q, w = qw
        q2, w2 = _rk4(q, w, torque, J, Ji, h)
        live = (it < used)[:, None]
        return jnp.where(live, q2, q), jnp.where(live, w2, w)

    if bound is None:
        # every body takes at least `substeps` substeps: those run unmasked, the rest in a while_loop
        # (no iteration at ordinary rates)
        def plain(_, qw):
            return _rk4(qw[0], qw[1], torque, J, Ji, h)

        if params.substeps <= 4:  # unrolled
            q, w = quat, omega
            for k in range(params.substeps):
                q, w = plain(k, (q, w))
        else:
            q, w = jax.lax.fori_loop(0, params.substeps, plain, (quat, omega))
        top = jnp.max(used)

        def cond(c):
            return c[0] < top

        def loop(c):
            it, q, w = c
            q, w = body(it, (q, w))
            return it + 1, q, w

        _, q, w = jax.lax.while_loop(cond, loop, (jnp.asarray(params.substeps, INT), q, w))
    elif bound == 1:
        q, w = body(0, (quat, omega))
    else:
        q, w = jax.lax.fori_loop(0, bound, body, (quat, omega))
    capped = jnp.zeros(n.shape, bool) if bound is None else n > bound
    return q, w, n, capped


def measure(quat, noise, bias, params: TwinParams):
    """The measurement stage (measurements.measure): exact (N, m, 3) and measured vectors."""
    exact = _body_vectors(quat, params.ref_vectors)
    if not (params.noisy or params.biased):
        return exact, exact
    y = exact
    if params.biased:
        y = y + bias
    if params.noisy:
        y = y + params.noise_std * noise
    return exact, y / jnp.sqrt(jnp.sum(y * y, axis=-1, keepdims=True))


def _safe_nbr(params: TwinParams):
    return jnp.maximum(params.nbr_index, 0)


def channel(state: TwinState, t, measured, delay, lost, slot_mask, params: TwinParams):
    """The channel stage at step ``t`` (channel.channel): returns ``(hist, received, sent_time, age)``."""
    H = params.history
    hist = state.hist.at[t % H].set(measured)
    valid = params.nbr_index >= 0
    s = jnp.maximum(t - delay, 0)
    update = valid & (slot_mask != 0.0) & (s > state.sent_time)
    if params.lossy:
        update = update & ~lost
    vals = hist[s % H, _safe_nbr(params)]  # (N, D, m, 3)
    received = jnp.where(update[..., None, None], vals, state.received)
    sent_time = jnp.where(update, s, state.sent_time)
    age = jnp.where(valid, t - sent_time, state.age)
    return hist, received, sent_time.astype(INT), age.astype(INT)


def observe(measured, received, slot_mask, ref_b, omega, age, params: TwinParams):
    """The observation stage (layout.observe): (N, obs_dim) in the :class:`ObsLayout` order."""
    N, m, D = params.n_agents, params.n_vectors, params.max_degree
    dtype = measured.dtype
    own = measured.reshape(N, 3 * m)
    slots = received if params.channel_active else measured[_safe_nbr(params)]
    nbrs = (slots * slot_mask[..., None, None]).reshape(N, D * 3 * m)
    parts = [own, nbrs, slot_mask.astype(dtype), params.leader_flag[:, None]]
    ref = jnp.zeros((N, 3 * m), dtype)
    if params.leader_follower:
        ref = ref.at[0].set(ref_b.reshape(3 * m))
    parts.append(ref)
    if params.include_omega:
        parts.append(jnp.clip(omega, -params.omega_bound, params.omega_bound))
    if params.include_age:
        parts.append(jnp.where(params.nbr_index >= 0, age.astype(dtype) * params.dt, 0.0))
    return jnp.concatenate(parts, axis=-1)


def _weighted_sq(d, weights):
    return jnp.sum(jnp.sum(d * d, axis=-1) * weights, axis=-1)


def reward_stage(exact, ref_b, omega, torque_ctrl, params: TwinParams):
    """The reward stage (rewards.reward_stage) and the precision term (core.Simulator._add_precision).

    Returns ``(reward (N,), terms)`` with terms ``attitude, leader, kinetic, effort`` (N,) and, with
    ``w_precision > 0``, ``precision`` (N,)."""
    valid = (params.nbr_index >= 0).astype(exact.dtype)
    d = exact[:, None] - exact[_safe_nbr(params)]  # (N, D, m, 3)
    att = jnp.sum(params.link_share * _weighted_sq(d, params.weights) * valid, axis=-1)
    if params.leader_follower:
        lead = jnp.zeros_like(att).at[0].set(_weighted_sq(exact[0] - ref_b, params.weights))
    else:
        lead = jnp.zeros_like(att)
    kin = 0.5 * jnp.sum(omega * _matvec(params.inertia, omega), axis=-1)
    eff = jnp.sum(torque_ctrl * torque_ctrl, axis=-1)
    k = params.k
    ra, rl, rk, re = k[0] * att, k[1] * lead, k[2] * kin, k[3] * eff
    reward = ra + rl + rk + re
    if params.shared_reward:
        reward = jnp.broadcast_to(jnp.mean(reward), reward.shape)
    terms = {"attitude": ra, "leader": rl, "kinetic": rk, "effort": re}
    if params.precision:
        cost = (ra + rl + rk) / -params.dt
        prec = params.dt * params.w_precision * -jnp.log10(1.0 + jnp.maximum(cost, 0.0) / params.precision_eps)
        terms["precision"] = prec
        reward = reward + (jnp.mean(prec) if params.shared_reward else prec)
    return reward, terms


def reference_error(quat, quat_d, params: TwinParams):
    """Every agent's error to the reference, in the form of the leader's reward term:
    ``sum_l w_l |b_i^l - b_d^l|^2`` with ``b_i^l = R(Q_i)^T a_l`` and ``b_d^l = R(Q_d)^T a_l`` (eq. (3)) and the
    reward's vector weights ``w_l``; quat (..., N, 4), quat_d (..., 4) -> (..., N). The reward charges it to the
    leader alone (the followers do not observe ``Q_d``); :mod:`train.apg`'s ``w_follow`` adds it for every agent
    to the training objective."""
    exact = _body_vectors(quat, params.ref_vectors)
    ref_b = _body_vectors(quat_d, params.ref_vectors)[..., None, :, :]
    return _weighted_sq(exact - ref_b, params.weights)


def _relative_angle(a, b):
    """Sign-invariant angle [rad] of ``Q_a (x) Q_b^-1`` (so3.relative_parts)."""
    r = _mul(a, _conj(b))
    return 2.0 * jnp.arctan2(jnp.sqrt(jnp.sum(r[..., :3] ** 2, axis=-1)), jnp.abs(r[..., 3]))


def metrics_stage(quat, omega, quat_d, params: TwinParams) -> dict[str, Any]:
    """The metrics stage (rewards.metrics_stage): max edge angle [deg], max rate [rad/s] and in
    leader-follower mode the leader's and the largest angle to ``Q_d`` [deg]."""
    out = {}
    e = params.edges
    if e.shape[0] > 0:
        out["max_edge_angle_deg"] = jnp.max(_relative_angle(quat[e[:, 0]], quat[e[:, 1]])) * DEG
    else:
        out["max_edge_angle_deg"] = jnp.zeros((), quat.dtype)
    out["max_omega"] = jnp.max(jnp.sqrt(jnp.sum(omega * omega, axis=-1)))
    if params.leader_follower:
        ang = _relative_angle(quat_d[None], quat) * DEG
        out["leader_angle_deg"] = ang[0]
        out["max_angle_to_ref_deg"] = jnp.max(ang)
    return out


def _slot_mask(graph, params: TwinParams):
    return params.switch_masks[graph] if params.switching else params.switch_masks[0]


def _schedule(graph, steps, drawn, params: TwinParams):
    """The active switching graph at step ``steps`` (channel.Channel.schedule)."""
    if not params.switching:
        return graph
    if params.switch_random:
        return jnp.where(steps % params.switch_period == 0, drawn, graph).astype(INT)
    return ((steps // params.switch_period) % params.n_graphs).astype(INT)


def _reference_vectors(quat_d, params: TwinParams):
    return _body_vectors(quat_d, params.ref_vectors)  # (m, 3)


# ------------------------------------------------------------------------------------------------
# reset and step
def reset_core(quat, omega, quat_d, bias, noise, graph, params: TwinParams) -> tuple[TwinState, Any]:
    """The state and observation of a copy reset to ``quat`` (N, 4), ``omega`` (N, 3), ``quat_d`` (4,)
    (identity in leaderless mode), with this episode's sensor ``bias`` (N, m, 3), the reset's standard
    normal sensor ``noise`` (N, m, 3) and the graph ``graph`` drawn at step 0 (random switching):
    measure, reference, the channel's start (every slot holds the neighbours' reports of step 0),
    observe (pipeline._observe). Returns ``(state, obs)``."""
    dtype = params.dtype
    N, m, D, H = params.n_agents, params.n_vectors, params.max_degree, params.history
    quat, omega = jnp.asarray(quat, dtype), jnp.asarray(omega, dtype)
    quat_d, bias = jnp.asarray(quat_d, dtype), jnp.asarray(bias, dtype)
    steps = jnp.asarray(0, INT)
    graph = _schedule(jnp.asarray(0, INT), steps, jnp.asarray(graph, INT), params)
    slot_mask = _slot_mask(graph, params)
    _, measured = measure(quat, jnp.asarray(noise, dtype), bias, params)
    ref_b = _reference_vectors(quat_d, params)
    if params.channel_active:
        hist = jnp.broadcast_to(measured, (H, N, m, 3))
        received = measured[_safe_nbr(params)]
    else:
        hist = jnp.zeros((1, N, m, 3), dtype)
        received = jnp.zeros((N, D, m, 3), dtype)
    zeros = jnp.zeros((N, D), INT)
    obs = observe(measured, received, slot_mask, ref_b, omega, zeros, params)
    state = TwinState(
        quat=quat, omega=omega, quat_d=quat_d, quat_d0=quat_d, steps=steps, terminated=jnp.asarray(False),
        bias=bias, hist=hist, received=received, sent_time=zeros, age=zeros, graph=graph, obs=obs,
    )  # fmt: skip
    return state, obs


def step_core(state: TwinState, action, draws: Draws, params: TwinParams):
    """One control period of one copy with the random inputs given (the stages of the module docstring).

    Args:
        state: the copy's :class:`TwinState`; action (N, 3) in [-1, 1] (clipped, counted in
            ``info["clipped"]``); draws: this step's :class:`Draws`.
    Returns:
        ``(state, obs (N, obs_dim), reward (N,), done (), info)``; ``done`` is terminated or truncated,
        ``info`` holds ``terminated``, ``truncated``, ``reward_attitude``, ``reward_leader``,
        ``reward_kinetic``, ``reward_effort`` (and ``reward_precision``), ``clipped`` (N,), the metrics,
        ``substeps`` (N,) and ``substeps_capped`` (N,).
    """
    p = params
    dtype = p.dtype
    action = jnp.asarray(action, dtype)
    # a terminated copy coasts torque-free (core.Simulator.step)
    action = jnp.where(state.terminated, jnp.zeros_like(action), action)
    # actuate
    clipped = jnp.sum(jnp.abs(action) > 1.0, axis=-1).astype(INT)
    torque_ctrl = p.max_torque * jnp.clip(action, -1.0, 1.0)
    torque = torque_ctrl + jnp.asarray(draws.disturbance, dtype) if p.disturbed else torque_ctrl
    steps = state.steps + 1
    quat_d = state.quat_d
    if p.moving_reference:
        t = steps.astype(dtype) * p.dt
        quat_d = _mul(state.quat_d0, _exp_map(0.5 * t * p.quat_d_rate))
    graph = _schedule(state.graph, steps, jnp.asarray(draws.graph, INT), p)
    slot_mask = _slot_mask(graph, p)
    # transition, measure, reference, channel, observe
    quat, omega, counts, capped = transition(state.quat, state.omega, torque, p)
    exact, measured = measure(quat, jnp.asarray(draws.noise, dtype), state.bias, p)
    ref_b = _reference_vectors(quat_d, p)
    hist, received, sent_time, age = state.hist, state.received, state.sent_time, state.age
    if p.channel_active:
        delay = jnp.asarray(draws.delay, INT) if p.link_jitter > 0 else p.base_delay
        hist, received, sent_time, age = channel(state, steps, measured, delay, draws.lost, slot_mask, p)
    obs = observe(measured, received, slot_mask, ref_b, omega, age, p)
    # reward, metrics, episode end
    reward, terms = reward_stage(exact, ref_b, omega, torque_ctrl, p)
    info = {f"reward_{k}": v for k, v in terms.items()}
    info.update(metrics_stage(quat, omega, quat_d, p))
    terminated = state.terminated | (info["max_omega"] > p.max_rate)
    truncated = steps >= p.horizon
    info.update(clipped=clipped, substeps=counts, substeps_capped=capped, terminated=terminated, truncated=truncated)
    new = TwinState(
        quat=quat, omega=omega, quat_d=quat_d, quat_d0=state.quat_d0, steps=steps, terminated=terminated,
        bias=state.bias, hist=hist, received=received, sent_time=sent_time, age=age, graph=graph, obs=obs,
    )  # fmt: skip
    return new, obs, reward, terminated | truncated, info


# ------------------------------------------------------------------------------------------------
# the random draws (JAX keys; the distributions of core.Simulator, not its numpy streams)
def _variates(key, dtype, specs: dict[str, tuple[tuple[int, ...], str]]) -> dict[str, Any]:
    """Every variate of one reset or step from a single ``jax.random.uniform`` call (each generator call
    is a threefry kernel of its own, about a second of XLA compile time on a loaded CPU): ``specs`` maps a
    name to ``(shape, kind)``, kind ``"uniform"`` ([0, 1)) or ``"normal"`` (standard, by the inverse error
    function as ``jax.random.normal`` does)."""
    sizes = [math.prod(shape) for shape, _ in specs.values()]
    u = jax.random.uniform(key, (max(sum(sizes), 1),), dtype)
    out, at = {}, 0
    lo = jnp.nextafter(jnp.asarray(-1.0, dtype), jnp.asarray(0.0, dtype))
    for (name, (shape, kind)), size in zip(specs.items(), sizes, strict=True):
        x = u[at : at + size].reshape(shape)
        at += size
        if kind == "normal":
            x = jnp.sqrt(jnp.asarray(2.0, dtype)) * jax.lax.erf_inv(jnp.maximum(2.0 * x - 1.0, lo))
        out[name] = x
    return out


def _uniform_int(u, n: int):
    """``floor(u n)`` in ``{0, ..., n - 1}`` for ``u`` in [0, 1)."""
    return jnp.minimum(jnp.floor(u * n), n - 1).astype(INT)


def _unit(x):
    return x / jnp.sqrt(jnp.sum(x * x, axis=-1, keepdims=True))


def _random_quat(g):
    """Uniform on SO(3) from standard normals ``g`` (..., 4): normalised, ``eta >= 0`` (so3.random_quat)."""
    q = _unit(g)
    return jnp.where(q[..., 3:] < 0.0, -q, q)


TRIES = 48
"""Candidates per sample of :func:`_random_quat_within` (acceptance >= 0.4 each: all fail with 0.6^48 ~ 2e-11)."""


def _random_quat_within(u_theta, u_accept, g_axis, max_angle):
    """Attitudes within ``max_angle`` [rad] of identity, the Haar measure restricted to that ball
    (so3.random_quat_within): the angle by rejection from the density ``theta^2`` over :data:`TRIES`
    candidates ``u_theta``, ``u_accept`` (n, TRIES) (the last one kept in the rare case none passes),
    the axis from normals ``g_axis`` (n, 3)."""
    max_angle = jnp.minimum(max_angle, jnp.pi)
    cand = max_angle * u_theta ** (1.0 / 3.0)
    half = 0.5 * cand
    accept = u_accept * half * half <= jnp.sin(half) ** 2
    first = jnp.where(jnp.any(accept, axis=-1), jnp.argmax(accept, axis=-1), TRIES - 1)
    theta = jnp.take_along_axis(cand, first[:, None], axis=-1)
    return jnp.concatenate([_unit(g_axis) * jnp.sin(0.5 * theta), jnp.cos(0.5 * theta)], axis=-1)


def draw_reset(key, params: TwinParams) -> tuple[Any, Any, Any, Any, Any, Any]:
    """A reset's random inputs: ``(quat, omega, quat_d, bias, noise, graph)`` for :func:`reset_core`."""
    p = params
    dtype = p.dtype
    N, m = p.n_agents, p.n_vectors
    specs: dict[str, tuple[tuple[int, ...], str]] = {
        "quat": ((N, 4), "normal"),
        "direction": ((N, 3), "normal"),
        "radius": ((N, 1), "uniform"),
    }
    if p.init_mode == "near":
        specs.update(common=((4,), "normal"), u_theta=((N, TRIES), "uniform"), u_accept=((N, TRIES), "uniform"))
        specs.update(axis=((N, 3), "normal"))
    if p.leader_follower and not p.quat_d_given:
        specs["quat_d"] = ((4,), "normal")
    if p.biased:
        specs["bias"] = ((N, m, 3), "normal")
    if p.noisy:
        specs["noise"] = ((N, m, 3), "normal")
    if p.switch_random:
        specs["graph"] = ((), "uniform")
    v = _variates(key, dtype, specs)
    if p.init_mode == "given":
        quat = p.init_quat
    elif p.init_mode == "uniform":
        quat = _random_quat(v["quat"])
    else:
        offsets = _random_quat_within(v["u_theta"], v["u_accept"], v["axis"], p.init_max_angle)
        quat = _mul(offsets, _random_quat(v["common"]))
    if p.omega_given:
        omega = p.init_omega
    else:
        omega = _unit(v["direction"]) * (p.init_max_rate * v["radius"] ** (1.0 / 3.0))
    if not p.leader_follower:
        quat_d = jnp.asarray([0.0, 0.0, 0.0, 1.0], dtype)
    elif p.quat_d_given:
        quat_d = p.quat_d_fixed
    else:
        quat_d = _random_quat(v["quat_d"])
    zeros = jnp.zeros((N, m, 3), dtype)
    bias = p.bias_std * v["bias"] if p.biased else zeros
    noise = v["noise"] if p.noisy else zeros
    graph = _uniform_int(v["graph"], p.n_graphs) if p.switch_random else jnp.asarray(0, INT)
    return quat, omega, quat_d, bias, noise, graph


def draw_step(key, params: TwinParams) -> Draws:
    """One step's random inputs (those of core.Simulator._step: disturbance, noise, jitter, losses,
    switching; each only when configured, zeros otherwise)."""
    p = params
    dtype = p.dtype
    N, m, D = p.n_agents, p.n_vectors, p.max_degree
    specs: dict[str, tuple[tuple[int, ...], str]] = {}
    if p.random_disturbance:
        specs["disturbance"] = ((N, 3), "normal")
    if p.noisy:
        specs["noise"] = ((N, m, 3), "normal")
    if p.channel_active and p.link_jitter > 0:
        specs["jitter"] = ((N, D), "uniform")
    if p.channel_active and p.lossy:
        specs["lost"] = ((N, D), "uniform")
    if p.switch_random:
        specs["graph"] = ((), "uniform")
    v = _variates(key, dtype, specs) if specs else {}
    dist = jnp.broadcast_to(p.disturbance_torque, (N, 3))
    if p.random_disturbance:
        dist = dist + p.disturbance_std * jnp.clip(v["disturbance"], -DISTURBANCE_SIGMAS, DISTURBANCE_SIGMAS)
    noise = v["noise"] if p.noisy else jnp.zeros((N, m, 3), dtype)
    delay = p.base_delay
    if "jitter" in v:
        delay = delay + _uniform_int(v["jitter"], p.link_jitter + 1)
    lost = v["lost"] < p.link_loss if "lost" in v else jnp.zeros((N, D), bool)
    graph = _uniform_int(v["graph"], p.n_graphs) if p.switch_random else jnp.asarray(0, INT)
    return Draws(disturbance=dist, noise=noise, delay=delay, lost=lost, graph=graph)


def reset(key, params: TwinParams) -> tuple[TwinState, Any]:
    """A fresh episode of one copy: ``(state, obs (N, obs_dim))``."""
    return reset_core(*draw_reset(key, params), params)


def step(key, state: TwinState, action, params: TwinParams):
    """One control period of one copy, its random inputs drawn from ``key``: :func:`step_core`'s
    ``(state, obs, reward, done, info)``. No automatic reset (the wrappers do that)."""
    return step_core(state, action, draw_step(key, params), params)


def observation(state: TwinState):
    """The observation (N, obs_dim) of the state (made by the reset or step that produced it)."""
    return state.obs


def reset_batch(key, params: TwinParams, n_envs: int):
    """``n_envs`` fresh copies (``jax.vmap`` of :func:`reset` over split keys): state and obs (B, N, dim)."""
    return jax.vmap(reset, in_axes=(0, None))(jax.random.split(key, n_envs), params)


def step_batch(key, state: TwinState, action, params: TwinParams):
    """:func:`step` for a batch (state with a leading axis B, action (B, N, 3)), one key split B ways."""
    B = action.shape[0]
    return jax.vmap(step, in_axes=(0, 0, 0, None))(jax.random.split(key, B), state, action, params)
