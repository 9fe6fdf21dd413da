"""Synchronisation reward and episode metrics, built from measurement differences.

For an edge between agents i and j the attitude term is ``e_ij = sum_l c_l |b_i^l - b_j^l|^2``.
With ``Q~ = Q_j (x) Q_i^-1`` it equals ``4 q~^T W q~`` (``W = tr(M) I - M``, ``M = sum_l c_l a_l a_l^T``),
so summed over the edges it is ``2 / k_Q`` times the attitude part of the paper's Lyapunov
function eq. (22); it is sign-invariant (``Q`` and ``-Q`` give the same measurements). The leader's
term ``e_d = sum_l c_l |b_0^l - b_d^l|^2`` is likewise the ``W_d`` term of eq. (35).

Per agent i, with weights from the config:

    cost_i = w_attitude * 1/2 sum_{edges k touching i} e_k + w_leader * [i = 0] e_d
             + w_kinetic * 1/2 w_i^T J_i w_i + w_effort * |tau_i|^2
    reward_i = -cost_i * dt

so perfect synchronisation at rest scores 0 and the agents' rewards sum to the team's.

Optional precision term (``w_precision > 0``; off by default), a training aid, not the paper's cost:

    reward_i += -dt * w_precision * log10(1 + e_i / eps),
    e_i = w_attitude * 1/2 sum_k e_k + w_leader [i = 0] e_d + w_kinetic * 1/2 w_i^T J_i w_i

(agent i's cost without the effort term). It pays ``dt * w_precision`` per step for each decade of
``e_i`` above ``eps`` (a decade of ``e_i`` is half a decade of angle), so a policy is paid as much for
going from 0.1 deg to 0.01 deg as from 10 deg to 1 deg, and for damping its rate to rest.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .so3 import angle, quat_inv, quat_mul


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
