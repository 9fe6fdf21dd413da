"""The step, one ordered pipeline of stages written once (see ``ARCHITECTURE.md``).

Each stage is a small function over ``(B, N, ...)`` arrays for one environment copy ``b``, in the
module that owns it; this module only orders them. For each copy, one control period is::

    actuate     clip the action, scale it to torque, add the disturbance     (here; plant.Plant draws)
    transition  RK4 of eqs. (2)-(3) with the torque held, adaptive substeps  (dynamics.transition)
    measure     eq. (4), plus sensor bias and noise                          (measurements.measure)
    reference   the leader's b_d, eq. (6)                                    (measurements.reference_stage)
    channel     delays, losses, switching links                              (channel.channel)
    observe     the per-agent observation vector                             (layout.observe)
    reward      attitude, leader, kinetic and effort terms                   (rewards.reward_stage)
    metrics     max edge angle, max rate, angles to Q_d                       (rewards.metrics_stage)

:func:`step_kernel` runs them for every copy in one compiled call (numba, cache=True), so that a
step of a small batch costs one call rather than one per stage; :func:`observe_kernel` runs
measure, reference, the channel's reset and observe for freshly reset copies. With numba missing or
``NUMBA_DISABLE_JIT=1`` the same functions run as plain Python (:mod:`quatsync_env._jit`).
The random draws a stage needs (noise, disturbances, jitter, losses) are made before the call from
each copy's own generator and passed in as arrays; the optional precision term (a logarithm of the
reward terms) is added after it by the simulator.
"""

from __future__ import annotations

import numpy as np

from ._jit import njit
from .channel import channel, channel_reset
from .dynamics import transition
from .layout import observe
from .measurements import measure, reference_stage
from .rewards import link_share, metrics_stage, reward_stage

# indices into the float parameters (fp) and the flags (fl) of the kernels
FP_MAX_TORQUE, FP_DT, FP_NOISE_STD, FP_OMEGA_BOUND = range(4)
FP_K = 4  # fp[4:8]: -dt times w_attitude, w_leader, w_kinetic, w_effort
FP_LINK_SHARE = 8  # the share of a link's attitude term each receiving end pays (rewards.reward_stage)
N_FP = 9
FL_CHANNEL, FL_LEADER, FL_OMEGA, FL_AGE, FL_SHARED, FL_DISTURBED, FL_SUBSTEPS = range(7)
N_FL = 7
# rows of the per-agent float output (5, B, N) and of the per-copy one (4, B)
A_REWARD, A_ATT, A_LEAD, A_KIN, A_EFF = range(5)
C_MAX_EDGE, C_MAX_OMEGA, C_LEADER_ANGLE, C_MAX_REF = range(4)


def parameters(config) -> tuple[np.ndarray, np.ndarray]:
    """The float parameters and integer flags of the kernels for a :class:`~quatsync_env.config.SyncConfig`."""
    fp = np.zeros(N_FP)
    fp[FP_MAX_TORQUE] = config.max_torque
    fp[FP_DT] = config.dt
    fp[FP_NOISE_STD] = config.measurement_noise_std
    fp[FP_OMEGA_BOUND] = config.omega_obs_bound
    s = -config.dt
    fp[FP_K : FP_K + 4] = (s * config.w_attitude, s * config.w_leader, s * config.w_kinetic, s * config.w_effort)
    fp[FP_LINK_SHARE] = link_share(config.directed)
    fl = np.zeros(N_FL, dtype=np.int64)
    fl[FL_CHANNEL] = config.channel_active
    fl[FL_LEADER] = config.leader_follower
    fl[FL_OMEGA] = config.include_angular_velocity
    fl[FL_AGE] = config.observe_link_age
    fl[FL_SHARED] = config.shared_reward
    fl[FL_DISTURBED] = config.disturbed
    fl[FL_SUBSTEPS] = config.substeps
    return fp, fl


@njit
def actuate(b, action, max_torque, disturbance, disturbed, torque_ctrl, torque, clipped):
    """The actuation stage for copy ``b``: ``torque_ctrl = max_torque * clip(action, -1, 1)`` (B, N, 3)
    [N m], entries outside [-1, 1] counted in ``clipped`` (B, N); ``torque`` adds the disturbance."""
    for i in range(action.shape[1]):
        n_clip = 0
        for c in range(3):
            a = action[b, i, c]
            if abs(a) > 1.0:
                n_clip += 1
                a = min(max(a, -1.0), 1.0)
            t = max_torque * a
            torque_ctrl[b, i, c] = t
            torque[b, i, c] = t + disturbance[b, i, c] if disturbed else t
        clipped[b, i] = n_clip


@njit
def step_kernel(
    quat, omega, action, disturbance, quat_d, steps, noise, bias,
    inertia, inertia_inv, rule, ref_vectors, weights, nbr_index, edges, leader_flag, fp, fl,
    hist, delay, lost, slot_mask, received, sent_time, age,
    quat_out, omega_out, torque_ctrl, torque, exact, measured, ref_b, obs, agent_out, copy_out, clipped,
):  # fmt: skip
    """One control period for every copy: the stages of the module docstring, in order.

    Inputs: the state ``quat`` (B, N, 4), ``omega`` (B, N, 3) [rad/s]; ``action`` (B, N, 3);
    ``disturbance`` (B, N, 3) [N m]; ``quat_d`` (B, 4) the reference at the new time; ``steps`` (B,)
    the new step counts; ``noise``, ``bias`` (B, N, m, 3) (see :func:`~quatsync_env.measurements.measure`);
    the scenario's constants; the channel's state (:class:`~quatsync_env.channel.Channel`, updated).
    Outputs (written): the state after the step, the torques, the exact and measured vectors,
    ``ref_b`` (B, 1, m, 3), ``obs`` (B, N, dim), ``agent_out`` (5, B, N) the reward and its terms,
    ``copy_out`` (4, B) the metrics, ``clipped`` (B, N). Returns the largest body rate over all copies.
    """
    lf = fl[FL_LEADER] != 0
    flags = (fl[FL_CHANNEL] != 0, lf, fl[FL_OMEGA] != 0, fl[FL_AGE] != 0)
    k = fp[FP_K : FP_K + 4]
    peak = 0.0
    for b in range(quat.shape[0]):
        actuate(b, action, fp[FP_MAX_TORQUE], disturbance, fl[FL_DISTURBED] != 0, torque_ctrl, torque, clipped)
        transition(b, quat, omega, torque, inertia, inertia_inv, fp[FP_DT], fl[FL_SUBSTEPS], rule, quat_out, omega_out)
        measure(b, quat_out, ref_vectors, fp[FP_NOISE_STD], noise, bias, exact, measured)
        if lf:
            reference_stage(b, quat_d, ref_vectors, ref_b)
        if flags[0]:
            channel(b, steps[b], measured, hist, nbr_index, delay, lost, slot_mask, received, sent_time, age)
        observe(
            b, measured, received, nbr_index, slot_mask, leader_flag, ref_b, omega_out, fp[FP_OMEGA_BOUND], age,
            fp[FP_DT], flags, obs,
        )  # fmt: skip
        reward_stage(
            b, exact, ref_b, omega_out, torque_ctrl, inertia, nbr_index, weights, k, fp[FP_LINK_SHARE],
            fl[FL_SHARED] != 0, lf, agent_out,
        )  # fmt: skip
        w = metrics_stage(b, quat_out, omega_out, edges, quat_d, lf, copy_out)
        if w > peak:
            peak = w
    return peak


@njit
def observe_kernel(
    idx, quat, omega, quat_d, noise, bias, ref_vectors, nbr_index, leader_flag, fp, fl,
    hist, slot_mask, received, sent_time, age, exact, measured, ref_b, obs,
):  # fmt: skip
    """The observation of freshly reset copies ``idx`` (int64): measure, reference, the channel's reset
    (every slot holds the neighbours' reports of step 0) and observe, into ``obs[idx]``."""
    lf = fl[FL_LEADER] != 0
    flags = (fl[FL_CHANNEL] != 0, lf, fl[FL_OMEGA] != 0, fl[FL_AGE] != 0)
    for b in idx:
        measure(b, quat, ref_vectors, fp[FP_NOISE_STD], noise, bias, exact, measured)
        if lf:
            reference_stage(b, quat_d, ref_vectors, ref_b)
        if flags[0]:
            channel_reset(b, measured, hist, nbr_index, received, sent_time, age)
        observe(
            b, measured, received, nbr_index, slot_mask, leader_flag, ref_b, omega, fp[FP_OMEGA_BOUND], age,
            fp[FP_DT], flags, obs,
        )  # fmt: skip
