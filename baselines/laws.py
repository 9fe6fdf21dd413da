"""The control laws of :mod:`baselines`, each term written once, as numba-compiled loops over agents.

Terms of one agent ``i`` (``b_i^l`` its own measurements, ``b_j^l`` its neighbours', ``b_d^l`` the
reference the leader sees; ``c`` one positive weight per reference vector):

- edge term ``k_Q sum_j sum_l c_rho_l (b_j^l x b_i^l)`` (``eq:distributed_torque2`` (16) and ``lt`` (40)):
  :func:`_edge_term`;
- leader term ``k_1 [i is the leader] sum_l c_d_l (b_d^l x b_i^l)`` (``lt`` (40)): :func:`_add_leader`;
- auxiliary term ``k_P sum_l c_gamma_l (b~_i^l x b_i^l)`` and ``beta_i`` (``eq:distributed_torque2`` (16),
  ``eq:auxiliary`` (17)) with ``b~_i^l = R(P_i)^T a_l`` (``vecme`` (15)): :func:`_add_cross_sum`,
  :func:`_aux_vectors`; the exact flow of ``eq:auxiliary_system_agent`` (12) over one control period:
  :func:`_advance`.

The laws assemble them per agent: :func:`velocity_free_law` (eqs. (16)/(40) and (17)), :func:`rate_feedback_law`
(edge and leader terms with rate damping) and :func:`omega_from_vector_rates` (the rate from
differentiated measurements). The numpy-facing functions take arrays with any leading shape (``...``),
flatten it to one axis of agents and run the compiled loop; the controllers call the kernels directly on
the views :meth:`quatsync_env.layout.ObsLayout.decode` returns. Under ``NUMBA_DISABLE_JIT=1`` the same
functions run as plain Python (slowly): there is no second copy of a formula to keep in step.

Gains reach the kernels as two arrays: ``k = (k_Q, k_P or k_w, k_1 or 0)`` and ``c`` (3, m) with rows
``(c_rho, c_gamma or unused, c_d or unused)`` (:func:`gain_arrays`); ``k_1 = 0`` switches the leader
term off.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from .gains import Gains

K_Q, K_MID, K_1 = range(3)
"""Indices into the ``k`` gain array (``K_MID`` is ``k_P`` for the velocity-free law, ``k_w`` for rate feedback)."""
C_RHO, C_GAMMA, C_D = range(3)
"""Rows of the ``c`` weight array."""


def gain_arrays(gains: Gains, mid: float | None = None) -> tuple[NDArray, NDArray]:
    """``(k (3,), c (3, m))`` of :class:`~baselines.gains.Gains` for the kernels; ``mid`` replaces ``k_P``."""
    m = len(gains.c_rho)
    k = np.array([gains.k_q, gains.k_p if mid is None else mid, 0.0 if gains.k_1 is None else gains.k_1])
    c = np.zeros((3, m))
    c[C_RHO] = gains.c_rho
    c[C_GAMMA] = gains.c_gamma
    if gains.c_d is not None:
        c[C_D] = gains.c_d
    return k, c


# ----------------------------------------------------------------------------------------------
# the terms, each a loop over K agents (a flattened leading shape). Each is a separate pass rather
# than a function called per agent: array arguments cost a reference-count update per call in
# compiled code, more than the arithmetic of one agent.
@njit(cache=True, inline="always")
def _cross(x0, x1, x2, y0, y1, y2):
    return x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0


@njit(cache=True)
def _edge_term(own, nbrs, mask, k_q, c, out):
    """``out_i = k_Q sum_j sum_l c_rho_l (b_j^l x b_i^l)`` (``eq:distributed_torque2``, ``lt``) over agent i's
    used neighbour slots.

    own (K, m, 3) ``b_i^l``; nbrs (K, D, m, 3) the slots ``b_j^l``; mask (K, D) 1 for a used slot; c (m,)."""
    for i in range(own.shape[0]):
        s0 = s1 = s2 = 0.0
        for d in range(nbrs.shape[1]):
            w = mask[i, d]
            if w != 0.0:
                for l_ in range(own.shape[1]):
                    z0, z1, z2 = _cross(
                        nbrs[i, d, l_, 0],
                        nbrs[i, d, l_, 1],
                        nbrs[i, d, l_, 2],
                        own[i, l_, 0],
                        own[i, l_, 1],
                        own[i, l_, 2],
                    )
                    wc = w * c[l_]  # one sum over (slot, vector) pairs, slot-major: as numpy's einsum
                    s0 += wc * z0
                    s1 += wc * z1
                    s2 += wc * z2
        out[i, 0], out[i, 1], out[i, 2] = k_q * s0, k_q * s1, k_q * s2


@njit(cache=True)
def _add_cross_sum(x, own, gain, c, out, neg):
    """``s_i = sum_l c_l (x_i^l x b_i^l)``; ``out_i += gain_i s_i`` (gain (K,)) and, when ``neg`` has rows,
    ``neg_i = -s_i``. The auxiliary term (x = ``b~``, ``eq:distributed_torque2``, ``eq:auxiliary``) and the
    leader term (x = ``b_d``, ``lt``)."""
    store = neg.shape[0] > 0
    for i in range(own.shape[0]):
        g = gain[i]
        if g == 0.0 and not store:
            continue
        s0 = s1 = s2 = 0.0
        for l_ in range(own.shape[1]):
            z0, z1, z2 = _cross(x[i, l_, 0], x[i, l_, 1], x[i, l_, 2], own[i, l_, 0], own[i, l_, 1], own[i, l_, 2])
            s0 += c[l_] * z0
            s1 += c[l_] * z1
            s2 += c[l_] * z2
        out[i, 0] += g * s0
        out[i, 1] += g * s1
        out[i, 2] += g * s2
        if store:
            neg[i, 0], neg[i, 1], neg[i, 2] = -s0, -s1, -s2


@njit(cache=True)
def _add_leader(own, flag, ref, k, c, out):
    """``out_i += k_1 flag_i sum_l c_d_l (b_d^l x b_i^l)`` (``lt`` (40)); nothing when ``k_1 = 0``."""
    if k[K_1] != 0.0:
        _add_cross_sum(ref, own, k[K_1] * flag, c[C_D], out, np.empty((0, 3)))


@njit(cache=True)
def _aux_vectors(aux, a, out):
    """``b~_i^l = R(P_i)^T a_l`` (``vecme``) of aux (K, 4) and a (m, 3) into out (K, m, 3), as ``so3.rotate_inv``."""
    for i in range(aux.shape[0]):
        v0, v1, v2, e = aux[i, 0], aux[i, 1], aux[i, 2], aux[i, 3]
        s = e * e - (v0 * v0 + v1 * v1 + v2 * v2)
        for l_ in range(a.shape[0]):
            a0, a1, a2 = a[l_, 0], a[l_, 1], a[l_, 2]
            va = v0 * a0 + v1 * a1 + v2 * a2
            x0, x1, x2 = _cross(v0, v1, v2, a0, a1, a2)
            out[i, l_, 0] = s * a0 + 2.0 * (va * v0 - e * x0)
            out[i, l_, 1] = s * a1 + 2.0 * (va * v1 - e * x1)
            out[i, l_, 2] = s * a2 + 2.0 * (va * v2 - e * x2)


@njit(cache=True)
def _advance(aux, beta, h, out):
    """``P_i <- P_i (x) exp([beta_i h / 2, 0])`` renormalised (aux, out (K, 4), beta (K, 3) [rad/s]): the
    exact flow of ``eq:auxiliary_system_agent`` with ``beta_i`` held over ``h`` seconds (as ``so3.quat_mul``,
    ``so3.exp_map`` and ``so3.quat_normalize``); out may be aux."""
    hh = 0.5 * h
    for i in range(aux.shape[0]):
        x0, x1, x2 = hh * beta[i, 0], hh * beta[i, 1], hh * beta[i, 2]
        n = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        if n < 1e-4:  # series for sin(n)/n, as so3.exp_map
            n2 = n * n
            sinc = 1.0 - n2 / 6.0 + n2 * n2 / 120.0
        else:
            sinc = math.sin(n) / n
        b0, b1, b2, eb = sinc * x0, sinc * x1, sinc * x2, math.cos(n)
        a0, a1, a2, ea = aux[i, 0], aux[i, 1], aux[i, 2], aux[i, 3]
        c0, c1, c2 = _cross(a0, a1, a2, b0, b1, b2)
        q0 = ea * b0 + eb * a0 + c0
        q1 = ea * b1 + eb * a1 + c1
        q2 = ea * b2 + eb * a2 + c2
        q3 = ea * eb - (a0 * b0 + a1 * b1 + a2 * b2)
        norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = q0 / norm, q1 / norm, q2 / norm, q3 / norm


# ----------------------------------------------------------------------------------------------
# the laws: kernels over K agents
@njit(cache=True)
def velocity_free_kernel(own, nbrs, mask, flag, ref, aux_vec, k, c, torque, beta):
    """:func:`velocity_free_law` of K agents from their auxiliary vectors ``b~`` (K, m, 3): torque (K, 3)
    ``k_Q edge + k_P aux (+ leader)`` and beta (K, 3) ``-aux`` (eqs. (16)/(40), (17))."""
    _edge_term(own, nbrs, mask, k[K_Q], c[C_RHO], torque)
    _add_cross_sum(aux_vec, own, np.full(own.shape[0], k[K_MID]), c[C_GAMMA], torque, beta)
    _add_leader(own, flag, ref, k, c, torque)


@njit(cache=True)
def velocity_free_step_kernel(own, nbrs, mask, flag, ref, aux, a, k, c, dt, torque, beta, aux_next):
    """One control period of the velocity-free controller for K agents.

    Args:
        own (K, m, 3), nbrs (K, D, m, 3), mask (K, D), flag (K,), ref (K, m, 3): decoded observations.
        aux (K, 4): ``P_i(t)``; a (m, 3): the ``a_l``; k (3,), c (3, m): :func:`gain_arrays`; dt [s].
    Outputs:
        torque (K, 3) [N m], beta (K, 3) [rad/s] (eqs. (16)/(40), (17)) and aux_next (K, 4) ``P_i(t + dt)``
        (``eq:auxiliary_system_agent``, zero-order hold); aux_next may be aux itself.
    """
    aux_vec = np.empty((own.shape[0], a.shape[0], 3))
    _aux_vectors(aux, a, aux_vec)
    velocity_free_kernel(own, nbrs, mask, flag, ref, aux_vec, k, c, torque, beta)
    _advance(aux, beta, dt, aux_next)


@njit(cache=True)
def rate_feedback_kernel(own, nbrs, mask, flag, ref, omega, k, c, torque):
    """:func:`rate_feedback_law` of K agents: torque (K, 3) ``k_Q edge - k_w omega (+ leader)`` [N m]."""
    _edge_term(own, nbrs, mask, k[K_Q], c[C_RHO], torque)
    kw = k[K_MID]
    for i in range(own.shape[0]):
        torque[i, 0] -= kw * omega[i, 0]
        torque[i, 1] -= kw * omega[i, 1]
        torque[i, 2] -= kw * omega[i, 2]
    _add_leader(own, flag, ref, k, c, torque)


@njit(cache=True)
def vector_rates_kernel(b, d, omega):
    """:func:`omega_from_vector_rates` of K agents: b, d (K, m, 3) -> omega (K, 3)."""
    m = b.shape[1]
    for i in range(b.shape[0]):
        # G = sum_l (I - b_l b_l^T) (symmetric), r = sum_l d_l x b_l
        g00 = g11 = g22 = float(m)
        g01 = g02 = g12 = 0.0
        r0 = r1 = r2 = 0.0
        for l_ in range(m):
            x0, x1, x2 = b[i, l_, 0], b[i, l_, 1], b[i, l_, 2]
            g00 -= x0 * x0
            g11 -= x1 * x1
            g22 -= x2 * x2
            g01 -= x0 * x1
            g02 -= x0 * x2
            g12 -= x1 * x2
            z0, z1, z2 = _cross(d[i, l_, 0], d[i, l_, 1], d[i, l_, 2], x0, x1, x2)
            r0 += z0
            r1 += z1
            r2 += z2
        # G^-1 r by the adjugate (G is positive definite when two b_l are not collinear)
        a00 = g11 * g22 - g12 * g12
        a01 = g02 * g12 - g01 * g22
        a02 = g01 * g12 - g02 * g11
        a11 = g00 * g22 - g02 * g02
        a12 = g01 * g02 - g00 * g12
        a22 = g00 * g11 - g01 * g01
        det = g00 * a00 + g01 * a01 + g02 * a02
        omega[i, 0] = (a00 * r0 + a01 * r1 + a02 * r2) / det
        omega[i, 1] = (a01 * r0 + a11 * r1 + a12 * r2) / det
        omega[i, 2] = (a02 * r0 + a12 * r1 + a22 * r2) / det


# ----------------------------------------------------------------------------------------------
# numpy-facing forms: any leading shape
def _flat(x: NDArray, lead: tuple[int, ...], tail: int) -> NDArray:
    """``x`` broadcast to ``lead + x.shape[-tail:]`` and flattened to (K, ...) (a view when possible)."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape[: x.ndim - tail] != lead:
        x = np.broadcast_to(x, lead + x.shape[x.ndim - tail :])
    return x.reshape((-1,) + x.shape[len(lead) :])


def flat_parts(parts: dict[str, NDArray]) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """``(own, neighbors, mask, leader_flag, reference)`` of decoded observations (leading shape ``(...)``,
    :meth:`quatsync_env.layout.ObsLayout.decode`) flattened to K agents, views of the observations."""
    lead = np.shape(parts["leader_flag"])
    return (
        _flat(parts["own"], lead, 2),
        _flat(parts["neighbors"], lead, 3),
        _flat(parts["mask"], lead, 1),
        _flat(parts["leader_flag"], lead, 0),
        _flat(parts["reference"], lead, 2),
    )


def velocity_free_law(
    own: NDArray,
    neighbors: NDArray,
    mask: NDArray,
    leader_flag: NDArray,
    reference: NDArray,
    aux_vectors: NDArray,
    gains: Gains,
) -> tuple[NDArray, NDArray]:
    """Torque ``eq:distributed_torque2`` (16) / ``lt`` (40) and auxiliary input ``eq:auxiliary`` (17) from one
    agent's measurements.

    ``tau_i = k_Q sum_j sum_l c_rho_l (b_j^l x b_i^l) + k_P sum_l c_gamma_l (b~_i^l x b_i^l)
    + k_1 [i is the leader] sum_l c_d_l (b_d^l x b_i^l)`` and ``beta_i = -sum_l c_gamma_l (b~_i^l x b_i^l)``.

    Args:
        own: ``b_i^l``, shape (..., m, 3).
        neighbors: neighbour slots ``b_j^l``, shape (..., D, m, 3).
        mask: 1 for a used slot, shape (..., D).
        leader_flag: 1 for the leader in leader-follower mode (the paper's ``k_i = k_1`` for ``i = 1``),
            shape (...).
        reference: ``b_d^l`` (zeros for non-leaders), shape (..., m, 3).
        aux_vectors: ``b~_i^l = R(P_i)^T a_l`` (``vecme``), shape (..., m, 3).
        gains: the controller gains.
    Returns:
        ``(torque [N m], beta [rad/s])``, each (..., 3); the leading shapes broadcast.
    """
    lead = np.broadcast_shapes(
        np.shape(own)[:-2],
        np.shape(neighbors)[:-3],
        np.shape(mask)[:-1],
        np.shape(leader_flag),
        np.shape(reference)[:-2],
        np.shape(aux_vectors)[:-2],
    )
    k, c = gain_arrays(gains)
    n = math.prod(lead)
    torque, beta = np.empty((n, 3)), np.empty((n, 3))
    velocity_free_kernel(
        _flat(own, lead, 2),
        _flat(neighbors, lead, 3),
        _flat(mask, lead, 1),
        _flat(leader_flag, lead, 0),
        _flat(reference, lead, 2),
        _flat(aux_vectors, lead, 2),
        k,
        c,
        torque,
        beta,
    )
    return torque.reshape(lead + (3,)), beta.reshape(lead + (3,))


def rate_feedback_law(parts: dict[str, NDArray], gains: Gains, k_w: float, omega: NDArray) -> NDArray:
    """``tau_i = k_q sum_j sum_l c_l (b_j^l x b_i^l) - k_w omega_i`` (+ the ``lt`` (40) leader term
    ``k_1 sum_l c_d_l (b_d^l x b_i^l)`` when ``gains.k_1`` is set); torque [N m], shape (..., 3).

    Args:
        parts: decoded observations (:meth:`quatsync_env.layout.ObsLayout.decode`), leading shape (...).
        gains: edge (``k_q``, ``c_rho``) and leader (``k_1``, ``c_d``) gains.
        k_w: rate-damping gain [N m s/rad].
        omega: the body rate used for damping [rad/s], (..., 3): measured or estimated.
    """
    lead = np.shape(parts["leader_flag"])
    k, c = gain_arrays(gains, mid=k_w)
    torque = np.empty((math.prod(lead), 3))
    rate_feedback_kernel(*flat_parts(parts), _flat(omega, lead, 1), k, c, torque)
    return torque.reshape(lead + (3,))


def omega_from_vector_rates(b: NDArray, d: NDArray) -> NDArray:
    """Least-squares body rate from body vectors and their time derivatives.

    ``omega = (sum_l (I - b_l b_l^T))^-1 sum_l (d_l x b_l)``, exact when ``d_l = b_l x omega``.

    Args:
        b: body vectors ``b_l`` (unit), shape (..., m, 3), m >= 2 and not all collinear.
        d: their time derivatives ``db_l/dt`` [1/s], shape (..., m, 3).
    Returns:
        ``omega`` [rad/s], shape (..., 3).
    """
    lead = np.broadcast_shapes(np.shape(b)[:-2], np.shape(d)[:-2])
    omega = np.empty((math.prod(lead), 3))
    vector_rates_kernel(_flat(b, lead, 2), _flat(d, lead, 2), omega)
    return omega.reshape(lead + (3,))
