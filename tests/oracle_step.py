"""An independent numpy implementation of one control period, the test oracle of the pipeline.

This is the plain-numpy step the simulator used before the step was written once as compiled stages
(``quatsync_env.pipeline``): vectorised array operations with their own formulas for RK4, the
measurements, the observation and the reward, so it shares no code with the stages it checks. It
covers the paper's setting (instant lossless links, no disturbance, fixed reference); the channel
and plant options are checked against their own small references in ``tests/test_channel.py``.
"""

from __future__ import annotations

import numpy as np

from quatsync_env import so3


def _cross(a, b):
    return so3.cross(a, b)


def _matvec(m, x):
    return m[..., 0] * x[..., 0:1] + m[..., 1] * x[..., 1:2] + m[..., 2] * x[..., 2:3]


def quat_kinematics(quat, omega):
    v, e = quat[..., :3], quat[..., 3:]
    dv = 0.5 * (e * omega + _cross(v, omega))
    de = -0.5 * np.sum(v * omega, axis=-1, keepdims=True)
    return np.concatenate((dv, de), axis=-1)


def euler_rates(omega, torque, inertia, inertia_inv):
    jw = _matvec(inertia, omega)
    return _matvec(inertia_inv, torque - _cross(omega, jw))


def rk4_step(quat, omega, torque, inertia, inertia_inv, h):
    k1q = quat_kinematics(quat, omega)
    k1w = euler_rates(omega, torque, inertia, inertia_inv)
    q2, w2 = quat + 0.5 * h * k1q, omega + 0.5 * h * k1w
    k2q = quat_kinematics(q2, w2)
    k2w = euler_rates(w2, torque, inertia, inertia_inv)
    q3, w3 = quat + 0.5 * h * k2q, omega + 0.5 * h * k2w
    k3q = quat_kinematics(q3, w3)
    k3w = euler_rates(w3, torque, inertia, inertia_inv)
    q4, w4 = quat + h * k3q, omega + h * k3w
    k4q = quat_kinematics(q4, w4)
    k4w = euler_rates(w4, torque, inertia, inertia_inv)
    quat_new = quat + (h / 6.0) * (k1q + 2.0 * (k2q + k3q) + k4q)
    omega_new = omega + (h / 6.0) * (k1w + 2.0 * (k2w + k3w) + k4w)
    quat_new /= np.linalg.norm(quat_new, axis=-1, keepdims=True)
    return quat_new, omega_new


def substep_counts(omega, torque, k, dw, w_fixed_sq, c, substeps):
    w0, w1, w2 = omega[..., 0], omega[..., 1], omega[..., 2]
    wsq = w0 * w0 + w1 * w1 + w2 * w2
    n = np.full(wsq.shape, substeps, dtype=np.int64)
    fast = wsq > w_fixed_sq
    if fast.any():
        t = torque[fast]
        r = np.sqrt(wsq[fast]) + c * np.sqrt(np.sum(t * t, axis=-1))
        want = k * r * np.sqrt(np.sqrt(r))
        n[fast] = np.where(want > substeps, np.minimum(np.ceil(want), 10_000), substeps).astype(np.int64)
    return n


def integrate_counts(quat, omega, torque, inertia, inertia_inv, dt, counts):
    """Each body ``counts[b, i]`` RK4 steps of ``dt / counts[b, i]``; inertia (N, 3, 3)."""
    q_out, w_out = np.empty_like(quat), np.empty_like(omega)
    for n in np.unique(counts):
        sel = counts == n
        jj = np.broadcast_to(np.arange(quat.shape[-2]), counts.shape)[sel]
        q, w = quat[sel], omega[sel]
        for _ in range(int(n)):
            q, w = rk4_step(q, w, torque[sel], inertia[jj], inertia_inv[jj], dt / n)
        q_out[sel], w_out[sel] = q, w
    return q_out, w_out


def body_vectors(quat, ref):
    return so3.rotate_inv(quat[..., None, :], ref)


def observe(sim, quat, omega, quat_d, b):
    """The observation (B, N, dim) from measurements ``b`` (B, N, m, 3)."""
    cfg, lay, g = sim.config, sim.layout, sim.graph
    nb, N, m = b.shape[0], sim.n_agents, cfg.n_vectors
    obs = np.zeros((nb, N, lay.dim))
    flat = b.reshape(nb, N, 3 * m)
    obs[..., lay.own] = flat
    idx = np.where(g.neighbor_index >= 0, g.neighbor_index, 0)
    obs[..., lay.neighbors] = (flat[:, idx] * g.neighbor_mask[None, :, :, None]).reshape(nb, N, -1)
    obs[..., lay.mask] = g.neighbor_mask
    if cfg.leader_follower:
        obs[:, 0, lay.leader_flag] = 1.0
        obs[:, 0, lay.reference] = body_vectors(quat_d, cfg.ref_vectors).reshape(nb, 3 * m)
    if cfg.include_angular_velocity:
        obs[..., lay.omega] = np.clip(omega, -cfg.omega_obs_bound, cfg.omega_obs_bound)
    return obs


def step(sim, action, noise=None):
    """One control period from ``sim``'s state (not modified); returns
    ``(quat, omega, obs, reward, info)`` with the simulator's info keys. ``noise`` (B, N, m, 3): the
    standard normal draws of the measurement noise (``measurement_noise_std > 0``)."""
    cfg, g = sim.config, sim.graph
    clipped = (np.abs(action) > 1.0).sum(axis=-1)
    torque = cfg.max_torque * np.clip(action, -1.0, 1.0)
    counts = substep_counts(sim.omega, torque, *cfg.substep_rule, cfg.substeps)
    quat, omega = integrate_counts(sim.quat, sim.omega, torque, sim.inertia, sim.inertia_inv, cfg.dt, counts)
    b = body_vectors(quat, cfg.ref_vectors)
    meas = b
    if noise is not None:
        noisy = b + cfg.measurement_noise_std * noise
        meas = noisy / np.linalg.norm(noisy, axis=-1, keepdims=True)
    obs = observe(sim, quat, omega, sim.quat_d, meas)
    c = cfg.reward_vector_weights
    d = b[:, g.src] - b[:, g.dst]
    e_edges = np.sum(np.sum(d * d, axis=-1) * c, axis=-1)  # (B, M)
    att = np.zeros((b.shape[0], sim.n_agents))
    for k in range(g.n_edges):
        if g.directed:  # only the head receives over the edge: it pays the whole term
            att[:, g.dst[k]] += e_edges[:, k]
        else:  # each edge's term split evenly between its two ends
            att[:, g.src[k]] += 0.5 * e_edges[:, k]
            att[:, g.dst[k]] += 0.5 * e_edges[:, k]
    lead = np.zeros_like(att)
    info = {}
    if cfg.leader_follower:
        dd = b[:, 0] - body_vectors(sim.quat_d, cfg.ref_vectors)
        lead[:, 0] = np.sum(np.sum(dd * dd, axis=-1) * c, axis=-1)
        ang = np.rad2deg(so3.angle(so3.quat_mul(sim.quat_d[:, None], so3.quat_inv(quat))))
        info["leader_angle_deg"] = ang[:, 0]
        info["max_angle_to_ref_deg"] = ang.max(axis=-1)
    kin = 0.5 * np.sum(omega * _matvec(sim.inertia, omega), axis=-1)
    s = -cfg.dt
    info["reward_attitude"] = s * cfg.w_attitude * att
    info["reward_leader"] = s * cfg.w_leader * lead
    info["reward_kinetic"] = s * cfg.w_kinetic * kin
    info["reward_effort"] = s * cfg.w_effort * np.sum(torque * torque, axis=-1)
    reward = info["reward_attitude"] + info["reward_leader"] + info["reward_kinetic"] + info["reward_effort"]
    if cfg.shared_reward:
        reward = np.broadcast_to(reward.mean(axis=-1, keepdims=True), reward.shape).copy()
    if cfg.w_precision > 0:
        cost = (info["reward_attitude"] + info["reward_leader"] + info["reward_kinetic"]) / -cfg.dt
        prec = cfg.dt * cfg.w_precision * -np.log10(1.0 + np.maximum(cost, 0.0) / cfg.precision_eps)
        reward = reward + (prec.mean(axis=-1, keepdims=True) if cfg.shared_reward else prec)
        info["reward_precision"] = prec
    rel = so3.quat_mul(quat[:, g.src], so3.quat_inv(quat[:, g.dst]))
    info["max_edge_angle_deg"] = np.rad2deg(so3.angle(rel)).max(axis=-1) if g.n_edges else np.zeros(len(quat))
    info["max_omega"] = np.linalg.norm(omega, axis=-1).max(axis=-1)
    info["clipped"] = clipped
    return quat, omega, obs, reward, info
