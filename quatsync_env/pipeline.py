"""The step, one ordered pipeline of stages written once (see ``ARCHITECTURE.md``).

Each stage is a small function for one environment copy ``b``, in the module that owns it; this
module only orders them and defines the named containers they read and write. For each copy, one
control period is::

    command     the action clipped to [-1, 1] and scaled to torque           (command, here)
    actuator    the torque the actuator delivers for that command             (actuator, here)
                and its first-order lag (``actuator_lag > 0``)                  (actuator_lag.actuator_lag)
    disturbance the external torque added to it                              (disturbance, here; plant.Plant draws)
    transition  RK4 of eqs. (2)-(3) with the torque held, adaptive substeps  (dynamics.transition)
    measure     eq. (4), plus sensor bias and noise                          (measurements.measure)
    reference   the leader's b_d, eq. (6)                                    (measurements.reference_stage)
    channel     delays, losses, switching links                              (channel.channel)
    observe     the per-agent observation vector                             (layout.observe)
    reward      attitude, leader, kinetic and effort terms                   (rewards.reward_stage)
    metrics     max edge angle, max rate, angles to Q_d                       (rewards.metrics_stage)

The stages read and write named containers (typed named tuples, built once from the
:class:`~quatsync_env.config.SyncConfig` where they are constant): :class:`Params` (the scenario's
constants), :class:`State` (before and after the step; its fields are described by
:data:`STATE_FIELDS`), :class:`Inputs` (the action and the step's random draws),
:class:`~quatsync_env.channel.Links` (the channel's arrays), :class:`Work` (the measurements),
:class:`Rewards`, :class:`Metrics` and :class:`Outputs`; the observation offsets are
:class:`~quatsync_env.layout.ObsOffsets`. :func:`step` runs the stages for every copy in one
compiled call (numba, cache=True), so that a step of a small batch costs one call rather than one
per stage; :func:`observe` runs measure, reference, the channel's reset and observe for freshly
reset copies. With numba missing or ``NUMBA_DISABLE_JIT=1`` the same functions run as plain Python
(:mod:`quatsync_env._jit`). The random draws a stage needs (noise, disturbances, jitter, losses) are
made before the call from each copy's own generator; the optional precision term (a logarithm of the
reward terms) is added after it by the simulator.

The containers cross into the compiled code as plain tuples (numba recognises those on each call
far faster than named tuples) and are rebuilt by name inside it, so a stage only ever reads fields
by name: two same-shaped arrays cannot be swapped by position.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ._jit import njit, rows
from .actuator_lag import ACTUATOR_TORQUE, actuator_lag
from .channel import Links, channel, channel_reset
from .dynamics import transition
from .layout import ObsLayout, ObsOffsets
from .layout import observe as observe_stage
from .measurements import measure, reference_stage
from .rewards import link_share, metrics_stage, reward_stage
from .state import OMEGA, QUAT, QUAT_D, StateField

if TYPE_CHECKING:
    from .config import SyncConfig


class Params(NamedTuple):
    """The scenario's constants, built once by :func:`parameters`."""

    dt: float
    """Control period [s]."""
    substeps: int
    """RK4 substeps per control period at ordinary rates."""
    rule: NDArray
    """(4,) the adaptive substep rule ``(k, dw, w_fixed^2, c)`` (:func:`~quatsync_env.dynamics.adaptive_rule`)."""
    inertia: NDArray
    """(N, 3, 3) ``J_i`` [kg m^2]."""
    inertia_inv: NDArray
    """(N, 3, 3) ``J_i^-1``."""
    max_torque: float
    """Torque [N m] per unit action."""
    actuator_lag: float
    """Time constant [s] of the actuator's lag (0: instantaneous)."""
    disturbed: bool
    """Whether an external disturbance torque acts."""
    ref_vectors: NDArray
    """(m, 3) the inertial vectors ``a_l``."""
    noise_std: float
    """Std of the measurement noise (0: exact sensors)."""
    leader_follower: bool
    channel_active: bool
    """Whether messages can arrive late or get lost (else the channel stage is skipped)."""
    nbr_index: NDArray
    """(N, D) int64 each agent's neighbour slots (-1 padded)."""
    edges: NDArray
    """(M, 2) int64 the graph's edges."""
    leader_flag: NDArray
    """(N,) 1.0 for the leader in leader-follower mode."""
    omega_bound: float
    """Bound [rad/s] of the observed rate."""
    weights: NDArray
    """(m,) the reward's ``c_l``."""
    k_attitude: float
    """``-dt w_attitude``; likewise the next three."""
    k_leader: float
    k_kinetic: float
    k_effort: float
    link_share: float
    """The share of an edge's term each receiving end pays (:func:`~quatsync_env.rewards.link_share`)."""
    shared_reward: bool


class State(NamedTuple):
    """The simulator's state, one array per field of :data:`STATE_FIELDS` (same names, same order)."""

    quat: NDArray
    omega: NDArray
    quat_d: NDArray
    actuator_torque: NDArray


STATE_FIELDS: dict[str, StateField] = {f.name: f for f in (QUAT, OMEGA, QUAT_D, ACTUATOR_TORQUE)}
"""What each :class:`State` field is (:class:`~quatsync_env.state.StateField`), by name, in order."""
if tuple(STATE_FIELDS) != State._fields:  # pragma: no cover - a registration mistake, caught on import
    raise RuntimeError(f"STATE_FIELDS {tuple(STATE_FIELDS)} must name State's fields {State._fields} in order")


class Inputs(NamedTuple):
    """What the step takes besides the state: the action and the random draws made before it."""

    action: NDArray
    """(B, N, 3) normalised actions (validated)."""
    steps: NDArray
    """(B,) int64 the step count after this step."""
    coast: NDArray
    """(B,) bool copies that coast torque-free (terminated): no actuator torque, no disturbance."""
    disturbance: NDArray
    """(B, N, 3) [N m] this period's disturbance torque (:class:`~quatsync_env.plant.Plant`)."""
    noise: NDArray
    """(B, N, m, 3) standard normal draws of the measurement noise (a (1, 1, 1, 3) zero array without)."""
    bias: NDArray
    """(B, N, m, 3) this episode's sensor bias (a (1, 1, 1, 3) zero array without)."""


class Work(NamedTuple):
    """The measurements of the current step (kept between steps, reused)."""

    exact: NDArray
    """(B, N, m, 3) ``R_i^T a_l``."""
    measured: NDArray
    """(B, N, m, 3) what the sensors report (the ``exact`` array itself when sensors are exact)."""
    ref_b: NDArray
    """(B, 1, m, 3) the leader's ``b_d``."""


class Rewards(NamedTuple):
    """(B, N) each: the reward and its terms; rows of one (5, B, N) array (:attr:`Frame.rewards`)."""

    reward: NDArray
    reward_attitude: NDArray
    reward_leader: NDArray
    reward_kinetic: NDArray
    reward_effort: NDArray


class Metrics(NamedTuple):
    """(B,) each: the step's metrics; rows of one (4, B) array (:attr:`Frame.metrics`)."""

    max_edge_angle_deg: NDArray
    max_omega: NDArray
    """[rad/s]"""
    leader_angle_deg: NDArray
    """leader-follower mode only (0 otherwise)."""
    max_angle_to_ref_deg: NDArray
    """leader-follower mode only (0 otherwise)."""


LEADER_METRICS = ("leader_angle_deg", "max_angle_to_ref_deg")
"""The :class:`Metrics` reported in leader-follower mode only."""


class Outputs(NamedTuple):
    """The step's other outputs."""

    obs: NDArray
    """(B, N, dim) the observations."""
    clipped: NDArray
    """(B, N) int64 action entries outside [-1, 1]."""
    command: NDArray
    """(B, N, 3) [N m] the commanded torque ``max_torque * clip(action, -1, 1)``."""
    torque: NDArray
    """(B, N, 3) [N m] the torque each body feels: the actuator's plus the disturbance."""


def parameters(config: SyncConfig) -> Params:
    """The :class:`Params` of a scenario (writable C-contiguous arrays: one compiled signature)."""
    g = config.graph_obj
    leader_flag = np.zeros(config.n_agents)
    if config.leader_follower:
        leader_flag[0] = 1.0
    inertia = np.ascontiguousarray(config.inertia)
    s = -config.dt
    return Params(
        dt=config.dt,
        substeps=config.substeps,
        rule=np.array(config.substep_rule, dtype=np.float64),
        inertia=inertia,
        inertia_inv=np.ascontiguousarray(np.linalg.inv(inertia)),
        max_torque=config.max_torque,
        actuator_lag=config.actuator_lag,
        disturbed=config.disturbed,
        ref_vectors=np.array(config.ref_vectors, dtype=np.float64),
        noise_std=config.measurement_noise_std,
        leader_follower=config.leader_follower,
        channel_active=config.channel_active,
        nbr_index=np.array(g.neighbor_index, dtype=np.int64),
        edges=np.array(g.edges, dtype=np.int64).reshape(-1, 2),
        leader_flag=leader_flag,
        omega_bound=config.omega_obs_bound,
        weights=np.array(config.reward_vector_weights, dtype=np.float64),
        k_attitude=s * config.w_attitude,
        k_leader=s * config.w_leader,
        k_kinetic=s * config.w_kinetic,
        k_effort=s * config.w_effort,
        link_share=link_share(config.directed),
        shared_reward=config.shared_reward,
    )


def offsets(config: SyncConfig) -> ObsOffsets:
    """The observation offsets of a scenario (:meth:`~quatsync_env.layout.ObsLayout.offsets`)."""
    return ObsLayout.from_config(config).offsets()


def output_specs(n_envs: int, n_agents: int, obs_dim: int) -> tuple[tuple[tuple[int, ...], type], ...]:
    """The (shape, dtype) of each :class:`Outputs` field, in field order (the simulator allocates fresh
    arrays of these every step)."""
    B, N = n_envs, n_agents
    specs: dict[str, tuple[tuple[int, ...], type]] = dict(
        obs=((B, N, obs_dim), np.float64), clipped=((B, N), np.int64),
        command=((B, N, 3), np.float64), torque=((B, N, 3), np.float64),
    )  # fmt: skip
    return tuple(specs[name] for name in Outputs._fields)


# ------------------------------------------------------------------------------------------------
# the stages that turn the action into the torque a body feels
@njit
def command(b, p, inp, out):
    """The command stage for copy ``b``: ``out.command = max_torque * clip(action, -1, 1)`` (B, N, 3)
    [N m], entries outside [-1, 1] counted in ``out.clipped`` (B, N)."""
    action, cmd, clipped, max_torque = inp.action, out.command, out.clipped, p.max_torque
    for i in range(action.shape[1]):
        n_clip = 0
        for c in range(3):
            a = action[b, i, c]
            if abs(a) > 1.0:
                n_clip += 1
                a = min(max(a, -1.0), 1.0)
            cmd[b, i, c] = max_torque * a
        clipped[b, i] = n_clip


@njit
def actuator(b, p, inp, out):
    """The actuator stage for copy ``b``: the paper's instantaneous actuator, ``out.torque = out.command``
    (zero for a copy that coasts, ``inp.coast``)."""
    coast, cmd, torque = inp.coast[b], out.command, out.torque
    for i in range(cmd.shape[1]):
        for c in range(3):
            torque[b, i, c] = 0.0 if coast else cmd[b, i, c]


@njit
def disturbance(b, p, inp, out):
    """The disturbance stage for copy ``b``: ``out.torque += inp.disturbance`` (B, N, 3) [N m] when the
    scenario is disturbed, except in a copy that coasts torque-free (``inp.coast``)."""
    torque, dist = out.torque, inp.disturbance
    if p.disturbed and not inp.coast[b]:
        for i in range(torque.shape[1]):
            for c in range(3):
                torque[b, i, c] = torque[b, i, c] + dist[b, i, c]


# ------------------------------------------------------------------------------------------------
class Static(NamedTuple):
    """What every step of a simulator reads (arrays updated in place between steps, so built once)."""

    params: Params
    layout: ObsOffsets
    inputs: Inputs
    links: Links
    work: Work


class Frame(NamedTuple):
    """What one step writes besides the containers of :class:`Static`. Its containers cross into the compiled
    code as plain tuples (``tuple(container)``, one compiled signature), so that is how they are typed."""

    before: tuple[NDArray, ...]
    """The :class:`State` before the step, its arrays in field order."""
    after: tuple[NDArray, ...]
    """The :class:`State` after the step, likewise (written; its ``quat_d`` is the reference at the new time,
    set before)."""
    rewards: NDArray
    """(5, B, N) the :class:`Rewards`, one row per field in field order (one array crosses into the
    compiled code; :func:`~quatsync_env._jit.rows` names its rows there)."""
    metrics: NDArray
    """(4, B) the :class:`Metrics`, likewise (zeroed: the leader's stay 0 without a leader)."""
    out: tuple[NDArray, ...]
    """The :class:`Outputs`, their arrays in field order (written)."""


def plain(static: Static) -> tuple:
    """``static`` as nested plain tuples, how it crosses into the compiled code (build it once)."""
    return tuple(map(tuple, static))


@njit
def _step(static, frame):
    st, f = Static(*static), Frame(*frame)
    p, lay, inp = Params(*st.params), ObsOffsets(*st.layout), Inputs(*st.inputs)
    lk, w = Links(*st.links), Work(*st.work)
    s, n, o = State(*f.before), State(*f.after), Outputs(*f.out)
    rew, met = rows(Rewards, f.rewards), rows(Metrics, f.metrics)
    # the arrays read inside the loop, out of their containers once (a field read in the loop would
    # cost a reference count per copy)
    quat, omega, quat_d, steps, obs, cmd = n.quat, n.omega, n.quat_d, inp.steps, o.obs, o.command
    peak = 0.0
    for b in range(quat.shape[0]):
        command(b, p, inp, o)
        actuator(b, p, inp, o)
        actuator_lag(b, p, inp, s, n, o)
        disturbance(b, p, inp, o)
        transition(b, p, s, n, o)
        measure(b, p, quat, inp, w)
        if p.leader_follower:
            reference_stage(b, p, quat_d, w)
        if p.channel_active:
            channel(b, steps[b], p, w, lk)
        observe_stage(b, p, lay, w, lk, omega, obs)
        reward_stage(b, p, w, omega, cmd, rew)
        r = metrics_stage(b, p, quat, omega, quat_d, met)
        if r > peak:
            peak = r
    return peak


def step(static: tuple, frame: tuple) -> float:
    """One control period for every copy: the stages of the module docstring, in order, reading
    ``static`` (:func:`plain` of a :class:`Static`: ``inputs.action`` holds the action) and
    ``frame.before``, writing ``frame.after``, ``rewards``, ``metrics``, ``out`` and the channel's and
    the measurements' arrays. ``frame`` is a :class:`Frame` of plain tuples (its containers as
    ``tuple(container)``), passed on as ``tuple(frame)``. Returns the largest body rate over all copies
    [rad/s]."""
    return _step(static, tuple(frame))


@njit
def _observe(idx, static, state, obs):
    st = Static(*static)
    p, lay, inp = Params(*st.params), ObsOffsets(*st.layout), Inputs(*st.inputs)
    lk, w = Links(*st.links), Work(*st.work)
    s = State(*state)
    for b in idx:
        measure(b, p, s.quat, inp, w)
        if p.leader_follower:
            reference_stage(b, p, s.quat_d, w)
        if p.channel_active:
            channel_reset(b, p, w, lk)
        observe_stage(b, p, lay, w, lk, s.omega, obs)


def observe(idx: NDArray, static: tuple, state: State, obs: NDArray) -> None:
    """The observation of freshly reset copies ``idx`` (int64) into ``obs[idx]``: measure, reference,
    the channel's reset (every slot holds the neighbours' reports of step 0) and observe (``static``:
    :func:`plain` of a :class:`Static`; of its inputs only ``noise`` and ``bias`` are read)."""
    _observe(idx, static, tuple(state), obs)
