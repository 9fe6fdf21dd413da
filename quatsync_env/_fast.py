"""Fused numba kernel for :meth:`quatsync_env.core.Simulator.step` (the fast path).

One compiled loop over copies and agents does what the plain-numpy step does with ~150 array
operations: the RK4 integration of eqs. (1)-(2) with the torque held over the control period, the
measurements ``b_i^l = R_i^T a_l`` (eq. 3), the observation, the reward terms and the episode
metrics. It exists because the physics is tiny per agent (a few hundred flops), so at small
batches numpy's per-call overhead (~1 us per operation) dominates, and at large batches numpy's
temporaries cost memory bandwidth; the compiled loop has neither. ``tests/test_fast_path.py``
checks that it agrees with the plain path (``dynamics.rk4_step`` and friends) to 1e-12.

The kernel is compiled on first use and cached on disk (``cache=True``), so only the first run
after installation pays the compile time (measured in ``python -m quatsync_env.benchmark``).
If numba cannot be imported, :data:`AVAILABLE` is False and the simulator uses the plain path.
"""

from __future__ import annotations

import math

import numpy as np

from . import dynamics

try:  # numba is a declared dependency, but the plain path must keep working without it
    from numba import njit

    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised only in environments without numba
    AVAILABLE = False

    def njit(*args, **kwargs):  # type: ignore[no-redef]
        def wrap(f):
            return f

        return wrap if not args or not callable(args[0]) else args[0]


# indices into the float parameter vector passed to the kernel
P_H, P_SUBSTEPS, P_MAX_TORQUE, P_DT, P_W_ATT, P_W_LEAD, P_W_KIN, P_W_EFF, P_OMEGA_BOUND = range(9)
P_SHARED, P_LEADER, P_OMEGA_OBS, P_RATE_K, P_RATE_DW, P_RATE_FIXED2, P_RATE_C = range(9, 16)
N_PARAMS = 16
MAX_SUBSTEPS = dynamics.MAX_SUBSTEPS

# rows of the per-agent (6, B, N) float output
A_REWARD, A_ATT, A_LEAD, A_KIN, A_EFF = range(5)
N_AGENT_OUT = 5
# rows of the per-copy (4, B) float output
C_MAX_EDGE, C_MAX_OMEGA, C_LEADER_ANGLE, C_MAX_REF = range(4)
N_COPY_OUT = 4


def params_vector(config) -> np.ndarray:
    """Pack the scalar settings of a :class:`~quatsync_env.config.SyncConfig` for :func:`step_kernel`."""
    p = np.zeros(N_PARAMS)
    p[P_H] = config.dt / config.substeps
    p[P_SUBSTEPS] = config.substeps
    p[P_MAX_TORQUE] = config.max_torque
    p[P_DT] = config.dt
    p[P_W_ATT] = config.w_attitude
    p[P_W_LEAD] = config.w_leader
    p[P_W_KIN] = config.w_kinetic
    p[P_W_EFF] = config.w_effort
    p[P_OMEGA_BOUND] = config.omega_obs_bound
    p[P_SHARED] = 1.0 if config.shared_reward else 0.0
    p[P_LEADER] = 1.0 if config.leader_follower else 0.0
    p[P_OMEGA_OBS] = 1.0 if config.include_angular_velocity else 0.0
    p[P_RATE_K], p[P_RATE_DW], p[P_RATE_FIXED2], p[P_RATE_C] = config.substep_rule
    return p


def slot_edges(graph) -> np.ndarray:
    """(N, D) int64: the index of the edge behind each neighbour slot of each agent, -1 for an empty slot."""
    edge_id = {frozenset((int(u), int(v))): k for k, (u, v) in enumerate(graph.edges)}
    out = np.full(graph.neighbor_index.shape, -1, dtype=np.int64)
    for i, row in enumerate(graph.neighbor_index):
        for s, j in enumerate(row):
            if j >= 0:
                out[i, s] = edge_id[frozenset((i, int(j)))]
    return out


@njit(cache=True, inline="always")
def _deriv(q0, q1, q2, q3, w0, w1, w2, t0, t1, t2, J, Ji):
    """Right-hand side of eqs. (1)-(2) for one body: (dQ/dt, dw/dt)."""
    # eq. (1): dq/dt = 1/2 (eta w + q x w), d eta/dt = -1/2 q.w
    dq0 = 0.5 * (q3 * w0 + (q1 * w2 - q2 * w1))
    dq1 = 0.5 * (q3 * w1 + (q2 * w0 - q0 * w2))
    dq2 = 0.5 * (q3 * w2 + (q0 * w1 - q1 * w0))
    dq3 = -0.5 * (q0 * w0 + q1 * w1 + q2 * w2)
    # eq. (2): dw/dt = J^-1 (tau - w x J w)
    j0 = J[0, 0] * w0 + J[0, 1] * w1 + J[0, 2] * w2
    j1 = J[1, 0] * w0 + J[1, 1] * w1 + J[1, 2] * w2
    j2 = J[2, 0] * w0 + J[2, 1] * w1 + J[2, 2] * w2
    r0 = t0 - (w1 * j2 - w2 * j1)
    r1 = t1 - (w2 * j0 - w0 * j2)
    r2 = t2 - (w0 * j1 - w1 * j0)
    dw0 = Ji[0, 0] * r0 + Ji[0, 1] * r1 + Ji[0, 2] * r2
    dw1 = Ji[1, 0] * r0 + Ji[1, 1] * r1 + Ji[1, 2] * r2
    dw2 = Ji[2, 0] * r0 + Ji[2, 1] * r1 + Ji[2, 2] * r2
    return dq0, dq1, dq2, dq3, dw0, dw1, dw2


@njit(cache=True, inline="always")
def _rel_parts(a0, a1, a2, a3, b0, b1, b2, b3):
    """``(|v|, |eta|)`` of ``Q_a (x) Q_b^-1``; its sign-invariant angle is ``2 atan2(|v|, |eta|)``
    (``so3.relative_angle``), increasing in ``|v| / |eta|``."""
    # Q_b^-1 = [-v_b, eta_b]
    c0, c1, c2 = -b0, -b1, -b2
    v0 = a3 * c0 + b3 * a0 + (a1 * c2 - a2 * c1)
    v1 = a3 * c1 + b3 * a1 + (a2 * c0 - a0 * c2)
    v2 = a3 * c2 + b3 * a2 + (a0 * c1 - a1 * c0)
    s = a3 * b3 - (a0 * c0 + a1 * c1 + a2 * c2)
    return math.sqrt(v0 * v0 + v1 * v1 + v2 * v2), abs(s)


@njit(cache=True, inline="always")
def _max_angle_update(y_best, x_best, y, x, first):
    """Keep the pair ``(y, x)`` of larger ``atan2(y, x)`` (y, x >= 0) without calling atan2: a
    single atan2 of the winner then gives the maximum angle. NaN, once seen, is kept (as ``np.max``)."""
    if first or y != y or x != x:
        return y, x
    if y_best != y_best or x_best != x_best:
        return y_best, x_best
    if y * x_best > y_best * x:
        return y, x
    return y_best, x_best


@njit(cache=True, inline="always")
def _nanmax(current, x, first):
    """Running maximum that, like ``np.max``, keeps a NaN once one is seen."""
    if first or x != x:
        return x
    if current != current:
        return current
    return x if x > current else current


@njit(cache=True)
def step_kernel(
    quat,
    omega,
    action,
    inertia,
    inertia_inv,
    params,
    edges,
    nbr_index,
    nbr_mask,
    slot_edge,
    leader_flag,
    ref_vectors,
    weights,
    quat_d,
    quat_out,
    omega_out,
    bvec,
    obs,
    agent_out,
    copy_out,
    clipped,
):
    """One control period for every copy; writes every ``*_out`` argument, reads the others.

    Args:
        quat (B, N, 4), omega (B, N, 3) [rad/s]: state before the step.
        action (B, N, 3): normalised torques; entries outside [-1, 1] are clipped and counted.
        inertia, inertia_inv (N, 3, 3): ``J_i`` [kg m^2] and its inverse.
        params (16,): see :func:`params_vector`.
        edges (M, 2) int64: ``(src, dst)``; nbr_index (N, D) int64 (-1 padded); nbr_mask (N, D);
        slot_edge (N, D) int64: the edge behind each neighbour slot (-1 padded), see :func:`slot_edges`.
        leader_flag (N,); ref_vectors (m, 3) the ``a_l``; weights (m,) the ``c_l``; quat_d (B, 4).
    Outputs:
        quat_out (B, N, 4), omega_out (B, N, 3): state after the step; bvec (B, N, m, 3): exact
        measurements eq. (3); obs (B, N, obs_dim); agent_out (5, B, N): reward and its four terms;
        copy_out (4, B): max edge angle [deg], max |omega| [rad/s], leader angle [deg], max angle to
        the reference [deg] (the last two only in leader-follower mode); clipped (B, N) int64.
    Returns:
        the largest body rate [rad/s] after the step over all copies (for the termination check).
    """
    B, N = quat.shape[0], quat.shape[1]
    m = ref_vectors.shape[0]
    D = nbr_index.shape[1]
    M = edges.shape[0]
    h_fixed = params[P_H]
    dt = params[P_DT]
    substeps = int(params[P_SUBSTEPS])
    rate_k = params[P_RATE_K]
    rate_fixed2 = params[P_RATE_FIXED2]
    rate_c = params[P_RATE_C]
    max_torque = params[P_MAX_TORQUE]
    s = -params[P_DT]
    k_att = s * params[P_W_ATT]
    k_lead = s * params[P_W_LEAD]
    k_kin = s * params[P_W_KIN]
    k_eff = s * params[P_W_EFF]
    bound = params[P_OMEGA_BOUND]
    shared = params[P_SHARED] != 0.0
    lf = params[P_LEADER] != 0.0
    with_omega = params[P_OMEGA_OBS] != 0.0
    m3 = 3 * m
    off_nbr = m3
    off_mask = off_nbr + D * m3
    off_flag = off_mask + D
    off_ref = off_flag + 1
    off_om = off_ref + m3
    deg = 180.0 / math.pi
    att = np.zeros(N)
    eterm = np.zeros(M)
    peak = 0.0
    for b in range(B):
        # --- integrate every agent of copy b (eqs. 1-2, RK4, projection onto |Q| = 1)
        for i in range(N):
            J = inertia[i]
            Ji = inertia_inv[i]
            n_clip = 0
            a0, a1, a2 = action[b, i, 0], action[b, i, 1], action[b, i, 2]
            if abs(a0) > 1.0:
                n_clip += 1
                a0 = min(max(a0, -1.0), 1.0)
            if abs(a1) > 1.0:
                n_clip += 1
                a1 = min(max(a1, -1.0), 1.0)
            if abs(a2) > 1.0:
                n_clip += 1
                a2 = min(max(a2, -1.0), 1.0)
            clipped[b, i] = n_clip
            t0, t1, t2 = max_torque * a0, max_torque * a1, max_torque * a2
            q0, q1, q2, q3 = quat[b, i, 0], quat[b, i, 1], quat[b, i, 2], quat[b, i, 3]
            w0, w1, w2 = omega[b, i, 0], omega[b, i, 1], omega[b, i, 2]
            # adaptive substeps (dynamics.substep_counts): more at high rates, `substeps` otherwise
            n_sub = substeps
            h = h_fixed
            wsq = w0 * w0 + w1 * w1 + w2 * w2
            if wsq > rate_fixed2:  # False for NaN
                r = math.sqrt(wsq) + rate_c * math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
                want = rate_k * r * math.sqrt(math.sqrt(r))
                if want > substeps:
                    n_sub = min(math.ceil(want), MAX_SUBSTEPS)
                    h = dt / n_sub
            for _ in range(n_sub):
                k1 = _deriv(q0, q1, q2, q3, w0, w1, w2, t0, t1, t2, J, Ji)
                hh = 0.5 * h
                k2 = _deriv(
                    q0 + hh * k1[0],
                    q1 + hh * k1[1],
                    q2 + hh * k1[2],
                    q3 + hh * k1[3],
                    w0 + hh * k1[4],
                    w1 + hh * k1[5],
                    w2 + hh * k1[6],
                    t0,
                    t1,
                    t2,
                    J,
                    Ji,
                )
                k3 = _deriv(
                    q0 + hh * k2[0],
                    q1 + hh * k2[1],
                    q2 + hh * k2[2],
                    q3 + hh * k2[3],
                    w0 + hh * k2[4],
                    w1 + hh * k2[5],
                    w2 + hh * k2[6],
                    t0,
                    t1,
                    t2,
                    J,
                    Ji,
                )
                k4 = _deriv(
                    q0 + h * k3[0],
                    q1 + h * k3[1],
                    q2 + h * k3[2],
                    q3 + h * k3[3],
                    w0 + h * k3[4],
                    w1 + h * k3[5],
                    w2 + h * k3[6],
                    t0,
                    t1,
                    t2,
                    J,
                    Ji,
                )
                h6 = h / 6.0
                q0 = q0 + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
                q1 = q1 + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
                q2 = q2 + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
                q3 = q3 + h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
                w0 = w0 + h6 * (k1[4] + 2.0 * (k2[4] + k3[4]) + k4[4])
                w1 = w1 + h6 * (k1[5] + 2.0 * (k2[5] + k3[5]) + k4[5])
                w2 = w2 + h6 * (k1[6] + 2.0 * (k2[6] + k3[6]) + k4[6])
                nq = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
                q0, q1, q2, q3 = q0 / nq, q1 / nq, q2 / nq, q3 / nq
            quat_out[b, i, 0], quat_out[b, i, 1], quat_out[b, i, 2], quat_out[b, i, 3] = q0, q1, q2, q3
            omega_out[b, i, 0], omega_out[b, i, 1], omega_out[b, i, 2] = w0, w1, w2
            # --- measurements b^l = R^T a_l (eq. 3), written into the own-measurement slot too
            d = q3 * q3 - (q0 * q0 + q1 * q1 + q2 * q2)
            for l_ in range(m):
                x0, x1, x2 = ref_vectors[l_, 0], ref_vectors[l_, 1], ref_vectors[l_, 2]
                vx = q0 * x0 + q1 * x1 + q2 * x2
                y0 = d * x0 + 2.0 * (vx * q0 - q3 * (q1 * x2 - q2 * x1))
                y1 = d * x1 + 2.0 * (vx * q1 - q3 * (q2 * x0 - q0 * x2))
                y2 = d * x2 + 2.0 * (vx * q2 - q3 * (q0 * x1 - q1 * x0))
                bvec[b, i, l_, 0], bvec[b, i, l_, 1], bvec[b, i, l_, 2] = y0, y1, y2
                obs[b, i, 3 * l_], obs[b, i, 3 * l_ + 1], obs[b, i, 3 * l_ + 2] = y0, y1, y2
            # --- kinetic energy 1/2 w^T J w and effort |tau|^2
            j0 = J[0, 0] * w0 + J[0, 1] * w1 + J[0, 2] * w2
            j1 = J[1, 0] * w0 + J[1, 1] * w1 + J[1, 2] * w2
            j2 = J[2, 0] * w0 + J[2, 1] * w1 + J[2, 2] * w2
            agent_out[A_KIN, b, i] = k_kin * (0.5 * (w0 * j0 + w1 * j1 + w2 * j2))
            agent_out[A_EFF, b, i] = k_eff * (t0 * t0 + t1 * t1 + t2 * t2)
        # --- observation: neighbour slots, mask, leader flag, reference, rate
        for i in range(N):
            for k in range(D):
                # like the plain path: padded slots (index -1) read agent 0 times mask 0
                j = max(nbr_index[i, k], 0)
                base = off_nbr + k * m3
                mk = nbr_mask[i, k]
                for l_ in range(m):
                    for c in range(3):
                        obs[b, i, base + 3 * l_ + c] = bvec[b, j, l_, c] * mk
                obs[b, i, off_mask + k] = mk
            obs[b, i, off_flag] = leader_flag[i]
            for r in range(m3):
                obs[b, i, off_ref + r] = 0.0
            if with_omega:
                for c in range(3):
                    obs[b, i, off_om + c] = min(max(omega_out[b, i, c], -bound), bound)
        # --- attitude terms: each edge's sum_l c_l |b_src - b_dst|^2 split evenly between its ends
        finite = True
        y_best, x_best = 0.0, 1.0
        for e in range(M):
            u, v = edges[e, 0], edges[e, 1]
            term = 0.0
            for l_ in range(m):
                d0 = bvec[b, u, l_, 0] - bvec[b, v, l_, 0]
                d1 = bvec[b, u, l_, 1] - bvec[b, v, l_, 1]
                d2 = bvec[b, u, l_, 2] - bvec[b, v, l_, 2]
                term += (d0 * d0 + d1 * d1 + d2 * d2) * weights[l_]
            eterm[e] = term
            if not math.isfinite(term):
                finite = False
            y, x = _rel_parts(
                quat_out[b, u, 0],
                quat_out[b, u, 1],
                quat_out[b, u, 2],
                quat_out[b, u, 3],
                quat_out[b, v, 0],
                quat_out[b, v, 1],
                quat_out[b, v, 2],
                quat_out[b, v, 3],
            )
            y_best, x_best = _max_angle_update(y_best, x_best, y, x, e == 0)
        # each agent adds half of its edges' terms slot by slot, in neighbour order, as the plain path
        for i in range(N):
            acc = 0.0
            for k in range(D):
                if slot_edge[i, k] >= 0:
                    acc += 0.5 * eterm[slot_edge[i, k]]
            att[i] = acc
        if not finite:
            # the plain path's dense product (B, M) @ (M, N) gives 0 * inf = NaN to agents away
            # from a non-finite edge term; reproduce it rather than hide the divergence
            for i in range(N):
                acc = 0.0
                for e in range(M):
                    share = 0.5 if (edges[e, 0] == i or edges[e, 1] == i) else 0.0
                    acc += eterm[e] * share
                att[i] = acc
        copy_out[C_MAX_EDGE, b] = (2.0 * math.atan2(y_best, x_best)) * deg if M > 0 else 0.0
        # --- leader-follower: reference vectors b_d = R_d^T a_l (eq. 4), leader term, angles to Q_d
        lead0 = 0.0
        if lf:
            p0, p1, p2, p3 = quat_d[b, 0], quat_d[b, 1], quat_d[b, 2], quat_d[b, 3]
            d = p3 * p3 - (p0 * p0 + p1 * p1 + p2 * p2)
            for l_ in range(m):
                x0, x1, x2 = ref_vectors[l_, 0], ref_vectors[l_, 1], ref_vectors[l_, 2]
                vx = p0 * x0 + p1 * x1 + p2 * x2
                y0 = d * x0 + 2.0 * (vx * p0 - p3 * (p1 * x2 - p2 * x1))
                y1 = d * x1 + 2.0 * (vx * p1 - p3 * (p2 * x0 - p0 * x2))
                y2 = d * x2 + 2.0 * (vx * p2 - p3 * (p0 * x1 - p1 * x0))
                obs[b, 0, off_ref + 3 * l_], obs[b, 0, off_ref + 3 * l_ + 1] = y0, y1
                obs[b, 0, off_ref + 3 * l_ + 2] = y2
                d0 = bvec[b, 0, l_, 0] - y0
                d1 = bvec[b, 0, l_, 1] - y1
                d2 = bvec[b, 0, l_, 2] - y2
                lead0 += (d0 * d0 + d1 * d1 + d2 * d2) * weights[l_]
            y_best, x_best = 0.0, 1.0
            for i in range(N):
                y, x = _rel_parts(
                    p0, p1, p2, p3, quat_out[b, i, 0], quat_out[b, i, 1], quat_out[b, i, 2], quat_out[b, i, 3]
                )
                if i == 0:
                    copy_out[C_LEADER_ANGLE, b] = (2.0 * math.atan2(y, x)) * deg
                y_best, x_best = _max_angle_update(y_best, x_best, y, x, i == 0)
            copy_out[C_MAX_REF, b] = (2.0 * math.atan2(y_best, x_best)) * deg
        # --- reward = attitude + leader + kinetic + effort terms (times -dt and weights)
        total = 0.0
        max_w = 0.0
        for i in range(N):
            ra = k_att * att[i]
            rl = k_lead * (lead0 if i == 0 else 0.0)
            agent_out[A_ATT, b, i] = ra
            agent_out[A_LEAD, b, i] = rl
            r = ra + rl + agent_out[A_KIN, b, i] + agent_out[A_EFF, b, i]
            agent_out[A_REWARD, b, i] = r
            total += r
            w0, w1, w2 = omega_out[b, i, 0], omega_out[b, i, 1], omega_out[b, i, 2]
            nw = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
            max_w = _nanmax(max_w, nw, i == 0)
        copy_out[C_MAX_OMEGA, b] = max_w
        if max_w > peak:
            peak = max_w
        if shared:
            mean = total / N
            for i in range(N):
                agent_out[A_REWARD, b, i] = mean
    return peak
