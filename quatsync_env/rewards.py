"""Synchronisation reward and episode metrics, built from measurement differences.

For an edge between agents i and j the attitude term is ``e_ij = sum_l c_l |b_i^l - b_j^l|^2``.
With ``Q~ = Q_j (x) Q_i^-1`` it equals ``4 q~^T W q~`` (``W = tr(M) I - M``, ``M = sum_l c_l a_l a_l^T``),
so summed over the edges it is ``2 / k_Q`` times the attitude part of the paper's Lyapunov
function ``Lyap2`` (23); it is sign-invariant (``Q`` and ``-Q`` give the same measurements). The leader's
term ``e_d = sum_l c_l |b_0^l - b_d^l|^2`` is likewise the ``W_d`` term of ``elf_lyapunov``.

Per agent i, with weights from the config:

    cost_i = w_attitude * s sum_{edges k that i receives over} e_k + w_leader * [i = 0] e_d
             + w_kinetic * 1/2 w_i^T J_i w_i + w_effort * |tau_i|^2
    reward_i = -cost_i * dt

with ``s`` = :func:`link_share`: 1/2 in an undirected graph (both ends receive over each edge, and
each pays half of its term), 1 in a directed one (only the edge's ``dst`` receives, and it pays the
whole term). Either way every edge's ``e_k`` enters the team's cost (the sum over agents) exactly
once, so perfect synchronisation at rest scores 0, the agents' rewards sum to the team's, and the
team's attitude cost is ``w_attitude sum_k e_k`` on the same edges directed or not.

Optional precision term (``w_precision > 0``; off by default), a training aid, not the paper's cost:

    reward_i += -dt * w_precision * log10(1 + e_i / eps),
    e_i = w_attitude * 1/2 sum_k e_k + w_leader [i = 0] e_d + w_kinetic * 1/2 w_i^T J_i w_i

(agent i's cost without the effort term). It pays ``dt * w_precision`` per step for each decade of
``e_i`` above ``eps`` (a decade of ``e_i`` is half a decade of angle), so a policy is paid as much for
going from 0.1 deg to 0.01 deg as from 10 deg to 1 deg, and for damping its rate to rest.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ._jit import njit
from .dynamics import kinetic_body
from .so3 import angle, quat_inv, quat_mul, relative_parts


def link_share(directed: bool) -> float:
    """The share of an edge's attitude term ``e_k`` that each agent receiving over it pays: 1/2 when
    the graph is undirected (both ends receive), 1 when it is directed (only ``dst`` receives), so that
    each edge counts once in the team's cost either way."""
    return 1.0 if directed else 0.5


def edge_terms(b: NDArray, src: NDArray, dst: NDArray, c: NDArray) -> NDArray:
    """``sum_l c_l |b_src^l - b_dst^l|^2`` per edge. b (..., N, m, 3) -> (..., M)."""
    d = b[..., src, :, :] - b[..., dst, :, :]
    return np.sum(np.sum(d * d, axis=-1) * c, axis=-1)


def leader_term(b_leader: NDArray, b_d: NDArray, c: NDArray) -> NDArray:
    """``sum_l c_l |b_0^l - b_d^l|^2``. b_leader, b_d (..., m, 3) -> (...)."""
    d = b_leader - b_d
    return np.sum(np.sum(d * d, axis=-1) * c, axis=-1)


def edge_angles(quat: NDArray, src: NDArray, dst: NDArray) -> NDArray:
    """Sign-invariant angle [rad] of each edge's relative attitude. quat (..., N, 4) -> (..., M)."""
    return angle(quat_mul(quat[..., src, :], quat_inv(quat[..., dst, :])))


def angles_to_reference(quat: NDArray, quat_d: NDArray) -> NDArray:
    """Angle [rad] of ``Q_d (x) Q_i^-1`` per agent. quat (..., N, 4), quat_d (..., 4) -> (..., N)."""
    return angle(quat_mul(quat_d[..., None, :], quat_inv(quat)))


def precision_term(attitude_cost: NDArray, eps: float) -> NDArray:
    """``-log10(1 + e / eps)``, the per-step precision term (before ``dt * w_precision``).

    Args:
        attitude_cost: the weighted cost ``e_i >= 0`` per agent (edge, leader and kinetic terms), (..., N).
        eps: the cost at which the term saturates (> 0).
    """
    return -np.log10(1.0 + attitude_cost / eps)


# ------------------------------------------------------------------------------------------------
# the reward and metrics stages of the step (quatsync_env.pipeline), for copy b


@njit(inline="always")
def _weighted_sq_diff(x, b, i, y, b2, j, weights):
    """``sum_l c_l |x[b, i, l] - y[b2, j, l]|^2``."""
    term = 0.0
    for l_ in range(weights.shape[0]):
        d0 = x[b, i, l_, 0] - y[b2, j, l_, 0]
        d1 = x[b, i, l_, 1] - y[b2, j, l_, 1]
        d2 = x[b, i, l_, 2] - y[b2, j, l_, 2]
        term += (d0 * d0 + d1 * d1 + d2 * d2) * weights[l_]
    return term


@njit
def reward_stage(b, p, work, omega, command, rew):
    """The reward stage for copy ``b`` (module docstring): the reward and its attitude, leader, kinetic
    and effort terms, each (B, N), into :class:`~quatsync_env.pipeline.Rewards` ``rew``.

    Args:
        p: :class:`~quatsync_env.pipeline.Params`: ``nbr_index`` (N, D) int64 (-1 padded), ``weights`` (m,) the
            ``c_l``, ``k_attitude`` ... ``k_effort``: ``-dt`` times the weights ``w_attitude, w_leader, w_kinetic,
            w_effort``, ``link_share`` (:func:`link_share` of the graph), ``inertia``, ``shared_reward``;
        work: ``exact`` (B, N, m, 3) exact measurements (``vector``), ``ref_b`` (B, 1, m, 3) the leader's ``b_d``
            (``l2``); omega (B, N, 3) after the step; command (B, N, 3): the commanded torque [N m] (the
            actuator's lag and the disturbances excluded).
    """
    exact, ref_b, nbr_index, weights = work.exact, work.ref_b, p.nbr_index, p.weights
    share, inertia, leader_follower = p.link_share, p.inertia, p.leader_follower
    k_attitude, k_leader, k_kinetic, k_effort = p.k_attitude, p.k_leader, p.k_kinetic, p.k_effort
    reward, r_attitude, r_leader, r_kinetic = rew.reward, rew.reward_attitude, rew.reward_leader, rew.reward_kinetic
    r_effort = rew.reward_effort
    N = exact.shape[1]
    total = 0.0
    for i in range(N):
        # the share of each received link's term sum_l c_l |b_i - b_j|^2, slot by slot in neighbour order
        att = 0.0
        for s in range(nbr_index.shape[1]):
            j = nbr_index[i, s]
            if j >= 0:
                att += share * _weighted_sq_diff(exact, b, i, exact, b, j, weights)
        lead = 0.0
        if leader_follower and i == 0:
            lead = _weighted_sq_diff(exact, b, 0, ref_b, b, 0, weights)
        t0, t1, t2 = command[b, i, 0], command[b, i, 1], command[b, i, 2]
        ra, rl = k_attitude * att, k_leader * lead
        rk = k_kinetic * kinetic_body(omega[b, i, 0], omega[b, i, 1], omega[b, i, 2], inertia[i])
        re = k_effort * (t0 * t0 + t1 * t1 + t2 * t2)
        r_attitude[b, i], r_leader[b, i], r_kinetic[b, i], r_effort[b, i] = ra, rl, rk, re
        r = ra + rl + rk + re
        reward[b, i] = r
        total += r
    if p.shared_reward:
        mean = total / N
        for i in range(N):
            reward[b, i] = mean


@njit(inline="always")
def _keep_larger_angle(y_best, x_best, y, x, first):
    """Keep the pair ``(y, x)`` of larger ``atan2(y, x)`` (y, x >= 0) without calling atan2; NaN, once
    seen, is kept (as ``np.max``)."""
    if first or y != y or x != x:
        return y, x
    if y_best != y_best or x_best != x_best:
        return y_best, x_best
    if y * x_best > y_best * x:
        return y, x
    return y_best, x_best


@njit
def metrics_stage(b, p, quat, omega, quat_d, met):
    """The metrics stage for copy ``b`` into :class:`~quatsync_env.pipeline.Metrics` ``met``: the max edge
    angle [deg] over ``p.edges`` (0 without edges), max ``|omega_i|`` [rad/s] (NaN once any is NaN), and in
    leader-follower mode the leader's angle to ``Q_d`` and the largest angle to ``Q_d`` [deg]. Returns the max rate."""
    edges, leader_follower = p.edges, p.leader_follower
    max_edge, max_omega = met.max_edge_angle_deg, met.max_omega
    leader_angle, max_to_ref = met.leader_angle_deg, met.max_angle_to_ref_deg
    deg = 180.0 / math.pi
    y_best, x_best = 0.0, 1.0
    for e in range(edges.shape[0]):
        u, v = edges[e, 0], edges[e, 1]
        y, x = relative_parts(
            quat[b, u, 0], quat[b, u, 1], quat[b, u, 2], quat[b, u, 3],
            quat[b, v, 0], quat[b, v, 1], quat[b, v, 2], quat[b, v, 3],
        )  # fmt: skip
        y_best, x_best = _keep_larger_angle(y_best, x_best, y, x, e == 0)
    max_edge[b] = 2.0 * math.atan2(y_best, x_best) * deg if edges.shape[0] > 0 else 0.0
    max_w = 0.0
    for i in range(quat.shape[1]):
        nw = math.sqrt(
            omega[b, i, 0] * omega[b, i, 0] + omega[b, i, 1] * omega[b, i, 1] + omega[b, i, 2] * omega[b, i, 2]
        )
        if i == 0 or nw != nw:
            max_w = nw
        elif max_w == max_w and nw > max_w:
            max_w = nw
    max_omega[b] = max_w
    if leader_follower:
        p0, p1, p2, p3 = quat_d[b, 0], quat_d[b, 1], quat_d[b, 2], quat_d[b, 3]
        y_best, x_best = 0.0, 1.0
        for i in range(quat.shape[1]):
            y, x = relative_parts(p0, p1, p2, p3, quat[b, i, 0], quat[b, i, 1], quat[b, i, 2], quat[b, i, 3])
            if i == 0:
                leader_angle[b] = 2.0 * math.atan2(y, x) * deg
            y_best, x_best = _keep_larger_angle(y_best, x_best, y, x, i == 0)
        max_to_ref[b] = 2.0 * math.atan2(y_best, x_best) * deg
    return max_w
