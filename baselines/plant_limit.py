"""The plant's limit: a lower bound on the time any policy needs to reach the desired set.

No controller, however it is built and whatever it observes, can bring a copy into the desired set at a
threshold ``theta`` (:mod:`train.evaluate`: every edge angle and every angle to ``Q_d`` below ``theta``,
every body rate below ``theta`` per second) sooner than :func:`time_bound` says, from the torque box, the
inertias and the initial state alone.

**Derivation.** Let ``phi_ij(t)`` be the angle of the relative attitude ``R_i^T R_j`` (geodesic distance on
SO(3)). It changes no faster than the relative angular velocity: ``|dphi_ij/dt| <= |omega_i - C omega_j| <=
|omega_i| + |omega_j|``. Each body's rate obeys eq. (2), ``J omega_dot = -omega x J omega + tau`` with
``|tau_k| <= tau_max + |d_k|`` per body axis (the actuators plus the largest disturbance the plant can
draw), so

    d|omega|/dt <= |omega_dot| <= A + g |omega|^2,
    A = max over the torque box of |J^-1 tau|  (attained at a vertex),
    g = (lambda_max - lambda_min) / (2 lambda_min)   (|omega x J omega| = |omega x (J - c I) omega|, c mid-range)

and the comparison ODE ``u' = A + g u^2`` bounds ``|omega|`` forward from ``|omega(0)|``
(``u(t) = sqrt(A/g) tan(sqrt(A g) t + atan(u_0 sqrt(g/A)))``, ``u_0 + A t`` when ``g = 0``, capped at
``max_rate`` where the episode would end) and backward from the end, where every rate is below ``theta``
per second. For a settling time ``T`` the angle covered is at most

    G(T) = int_0^T min(F(t), K(T - t)) dt,   F = u_i + u_j forward,  K = the backward sum,

so ``T >= min {T : G(T) >= phi_ij(0) - L_ij theta}`` for every pair ``(i, j)`` at graph distance ``L_ij``
(within ``theta`` on every edge means within ``L_ij theta`` for the pair, by the triangle inequality);
in leader-follower mode also for each agent and the reference (``Q_d`` has no acceleration; a turning
reference adds its rate). The bound is the largest over pairs. Approximations, all on the safe side: the
two bodies are assumed to turn along the shortest relative path at every instant with the full torque
box, the rates of a pair add without loss, and the sampled control of the env is ignored. It is a bound,
not a policy: no controller reaches it.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from quatsync_env import so3
from quatsync_env.config import DISTURBANCE_SIGMAS, SyncConfig

N_GRID = 128
"""Quadrature points of ``G(T)``."""


def torque_bounds(config: SyncConfig) -> NDArray:
    """Largest torque [N m] per body axis the plant can feel, (3,): actuators plus the disturbance."""
    d = np.abs(np.asarray(config.disturbance_torque, dtype=float)) + DISTURBANCE_SIGMAS * config.disturbance_std
    return config.max_torque + d


def acceleration_constants(config: SyncConfig) -> tuple[NDArray, NDArray]:
    """``(A, g)`` per agent, each (N,): ``A`` [rad/s^2] the largest ``|J^-1 tau|`` over the torque box, ``g``
    [1/rad] the gyroscopic coefficient (module docstring)."""
    inertia = np.broadcast_to(np.asarray(config.inertia, dtype=float), (config.n_agents, 3, 3))
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    tau = corners * torque_bounds(config)  # (8, 3)
    inv = np.linalg.inv(inertia)  # (N, 3, 3)
    a = np.linalg.norm(np.einsum("nij,cj->nci", inv, tau), axis=-1).max(axis=-1)
    lam = np.linalg.eigvalsh(inertia)
    g = (lam[:, -1] - lam[:, 0]) / (2.0 * lam[:, 0])
    return a, g


def rate_envelope(u0: NDArray, a: NDArray, g: NDArray, t: NDArray, cap: float) -> NDArray:
    """The comparison solution ``u(t)`` of ``u' = A + g u^2``, ``u(0) = u0``, capped at ``cap`` (broadcast;
    ``A = 0`` is a body that cannot accelerate: ``u = u0``)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        g_safe = np.maximum(g, 1e-300)
        a_safe = np.maximum(a, 1e-300)
        r = np.sqrt(a_safe / g_safe)
        arg = np.sqrt(a_safe * g_safe) * t + np.arctan(u0 / r)
        tan_form = np.where(arg < 0.5 * math.pi, r * np.tan(np.minimum(arg, 0.5 * math.pi - 1e-12)), np.inf)
        out = np.where((g > 0) & (a > 0), tan_form, u0 + a * t)
    return np.minimum(out, cap)


def _pairs(config: SyncConfig) -> tuple[NDArray, NDArray, NDArray]:
    """All agent pairs ``(i, j)`` joined by an undirected path, and their graph distance."""
    n = config.n_agents
    inf = n + 1
    dist = np.full((n, n), inf, dtype=np.int64)
    np.fill_diagonal(dist, 0)
    for s, d in np.asarray(config.edges, dtype=np.int64).reshape(-1, 2):
        dist[s, d] = dist[d, s] = 1
    for k in range(n):  # Floyd-Warshall (N is small wherever this is used)
        dist = np.minimum(dist, dist[:, k : k + 1] + dist[k : k + 1, :])
    i, j = np.triu_indices(n, 1)
    keep = dist[i, j] < inf
    return i[keep], j[keep], dist[i, j][keep]


def _settle_bound(
    gap: NDArray,
    fwd0: NDArray,
    fwd_a: NDArray,
    fwd_g: NDArray,
    end0: NDArray,
    horizon: float,
    cap: float,
    iters: int = 32,
) -> NDArray:
    """Smallest ``T`` in ``[0, horizon]`` with ``G(T) >= gap`` (elementwise over the leading shape; ``inf``
    when even ``horizon`` is too short). ``fwd0`` (..., 2), ``fwd_a``, ``fwd_g`` (..., 2): the two bodies'
    initial rates and constants (a body with ``a = 0`` is the reference); ``end0`` (..., 2) their largest
    rates at the end."""
    s = np.linspace(0.0, 1.0, N_GRID)

    def covered(T: NDArray) -> NDArray:
        t = T[..., None, None] * s[None, :, None]  # (..., G, 1)
        f = rate_envelope(fwd0[..., None, :], fwd_a[..., None, :], fwd_g[..., None, :], t, cap).sum(-1)
        k = rate_envelope(end0[..., None, :], fwd_a[..., None, :], fwd_g[..., None, :], T[..., None, None] - t, cap)
        v = np.minimum(f, k.sum(-1))
        return np.trapezoid(v, dx=1.0, axis=-1) * T / (N_GRID - 1)

    lo = np.zeros(gap.shape)
    hi = np.full(gap.shape, float(horizon))
    reach = covered(hi) >= gap
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        ok = covered(mid) >= gap
        hi = np.where(ok, mid, hi)
        lo = np.where(ok, lo, mid)
    return np.where(gap <= 0, 0.0, np.where(reach, lo, np.inf))


def time_bound(
    config: SyncConfig, quat: NDArray, omega: NDArray, quat_d: NDArray | None = None, threshold_deg: float = 1.0
) -> NDArray:
    """Lower bound [s] on the time to the desired set at ``threshold_deg`` for each copy (module docstring).

    Args:
        config: the scenario (torque box, disturbance, inertia, graph, mode, ``max_rate``, ``quat_d_rate``).
        quat: initial attitudes (B, N, 4), scalar-last; omega: initial rates (B, N, 3) [rad/s].
        quat_d: initial references (B, 4) in leader-follower mode.
        threshold_deg: ``theta`` [deg] (rates: ``theta`` [deg/s]).
    Returns:
        (B,) times [s]; ``inf`` where no policy can reach the set within the horizon.
    """
    quat = np.asarray(quat, dtype=float)
    omega = np.asarray(omega, dtype=float)
    if quat.ndim != 3 or quat.shape[1:] != (config.n_agents, 4) or omega.shape != quat.shape[:2] + (3,):
        raise ValueError(
            f"quat must be (B, {config.n_agents}, 4) and omega (B, {config.n_agents}, 3), got "
            f"{quat.shape} and {omega.shape}"
        )
    theta = math.radians(threshold_deg)
    horizon = config.horizon * config.dt
    a, g = acceleration_constants(config)
    speed = np.linalg.norm(omega, axis=-1)  # (B, N)
    i, j, dist = _pairs(config)
    bounds = []
    if i.size:
        phi = so3.relative_angle(quat[:, i], quat[:, j])  # (B, P)
        gap = phi - dist * theta
        fwd0 = np.stack((speed[:, i], speed[:, j]), axis=-1)
        pa = np.broadcast_to(np.stack((a[i], a[j]), -1), fwd0.shape)
        pg = np.broadcast_to(np.stack((g[i], g[j]), -1), fwd0.shape)
        end0 = np.full(fwd0.shape, theta)
        bounds.append(_settle_bound(gap, fwd0, pa, pg, end0, horizon, config.max_rate).max(axis=-1))
    if config.leader_follower:
        if quat_d is None:
            raise ValueError("leader-follower mode needs quat_d (B, 4)")
        qd = np.asarray(quat_d, dtype=float)
        wd = float(np.linalg.norm(config.quat_d_rate))
        phi = so3.relative_angle(quat, qd[:, None, :])  # (B, N)
        fwd0 = np.stack((speed, np.full(speed.shape, wd)), axis=-1)
        pa = np.broadcast_to(np.stack((a, np.zeros_like(a)), -1), fwd0.shape)
        pg = np.broadcast_to(np.stack((g, np.zeros_like(g)), -1), fwd0.shape)
        end0 = np.stack((np.full(speed.shape, theta + wd), np.full(speed.shape, wd)), axis=-1)
        bounds.append(_settle_bound(phi - theta, fwd0, pa, pg, end0, horizon, config.max_rate).max(axis=-1))
    if not bounds:
        return np.zeros(quat.shape[0])
    return np.max(np.stack(bounds), axis=0)
