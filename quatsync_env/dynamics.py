r"""Rigid-body dynamics, ``eq:followersa``-``eq:followersb`` (eqs. (2)-(3)), and the integrator.

    dQ/dt = 1/2 Q (x) [omega, 0]                 (1)
    J dw/dt = -w x J w + tau                      (2)

The torque is held constant over a control period ``dt`` (zero-order hold) and the state is
advanced by ``substeps`` classical RK4 steps, each followed by a projection of ``Q`` onto the unit
sphere. The projection changes the solution by O(h^5) per step, so the scheme stays fourth order
(measured in ``tests/test_dynamics.py``) and ``|Q| = 1`` holds to rounding at every step.

Measured accuracy (``pytest -s tests/test_dynamics.py`` prints these), dt = 0.01 s, one substep:

- constant torque, 10 s, two bodies (paper J and a non-diagonal J), |w| between 0.8 and 1.9 rad/s,
  against ``solve_ivp`` (DOP853, rtol 1e-12, atol 1e-14; its own error ~1.6e-12): max error over the
  trajectory 2.7e-10 in ``Q`` and 4.5e-10 rad/s in ``omega`` (1.7e-11 and 2.8e-11 with 2 substeps);
- torque-free motion, 10 s, |w| = 1 rad/s: relative drift of the inertial angular momentum
  ``R J w`` 2.6e-11 and of the kinetic energy 6.6e-13 with the paper's J; up to 3.9e-10 and 1.9e-11
  for non-diagonal J with principal moments 5x apart;
- observed order of convergence 4.04 and 4.01 (global error at t = 2 s, |w| ~ 3 rad/s, h = 0.04,
  0.02, 0.01 s: 5.1e-6, 3.1e-7, 1.9e-8);
- ``| |Q| - 1 | < 1e-12`` after 10^5 steps (1000 s) at rates up to 5 rad/s (measured 2.2e-16).

Written once: the scalar functions :func:`deriv`, :func:`substep_count` and :func:`rk4_body` are
the formulas; the simulator's transition stage :func:`transition` and the batched array functions
below (:func:`integrate`, :func:`euler_rates`, ...) are loops over them, compiled by numba
(:mod:`quatsync_env._jit`). The array functions are batched over any leading shape; ``inertia``
(N, 3, 3) broadcasts against ``omega`` (..., N, 3).

High spin rates (``docs/reliability.md``). RK4 steps of length ``h`` at rate ``w`` make an attitude
error of about ``C w (s w h)^4`` per second of simulated time, with ``C`` measured by
``python scripts/measure_rk4_bound.py`` (:data:`RK4_ERROR_CONSTANT` lies above the largest value it
measured, 1.87e-3) and ``s >= 1`` a factor for elongated inertias (:func:`shape_factor`, 1 for the default).
:func:`substep_counts` therefore gives each body its own number of substeps per control period,
``n = ceil(k r^(5/4))`` with ``r`` the body's rate at the start of the period plus what its held
torque can add within it, so that the error stays below 1e-6 rad per second at every rate. Below a
rate threshold (default scenario: about 7.4 rad/s) this is the configured ``substeps``, and the
results there are exactly those of the fixed-step scheme. Bodies are uncoupled within a control
period (the torque is held), so one body's substeps change nobody else's result.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._jit import njit

ATTITUDE_ERROR_PER_SECOND = 1e-6
"""Target attitude error [rad] per second of simulated time of the adaptive substep rule."""
RK4_ERROR_CONSTANT = 2.5e-3
"""``C`` in ``error per second ~ C w (s w h)^4`` (measured up to 1.87e-3, ``scripts/measure_rk4_bound.py``)."""
MAX_SUBSTEPS = 10_000
"""Most RK4 substeps per control period (configured or implied by ``max_rate``)."""


def shape_factor(inertia: NDArray) -> float:
    """``max(1, (l_max - l_min) / l_min)`` over the bodies' principal moments: an elongated body's
    Euler equations turn faster than its rate (1 for the default inertia)."""
    ev = np.linalg.eigvalsh(np.asarray(inertia).reshape(-1, 3, 3))
    return float(max(1.0, ((ev[:, 2] - ev[:, 0]) / ev[:, 0]).max()))


def adaptive_rule(inertia: NDArray, dt: float, max_torque: float, substeps: int) -> tuple[float, float, float, float]:
    """The constants of :func:`substep_counts` for a scenario: ``(k, dw, w_fixed^2, c)``.

    With ``h = dt / n`` the error per second ``C w (s w h)^4`` stays below ``eps`` =
    :data:`ATTITUDE_ERROR_PER_SECOND` for ``n >= k w^(5/4)``, ``k = s dt (C / eps)^(1/4)``. A torque
    ``tau`` held over the period adds at most ``c |tau|`` to a rate, ``c = dt / l_min``;
    ``dw = c sqrt(3) max_torque`` is the most any action adds, so below the rate ``w_fixed`` the
    configured ``substeps`` suffice whatever the torque (a cheap pre-check).
    """
    ev = np.linalg.eigvalsh(np.asarray(inertia).reshape(-1, 3, 3))
    c = dt / float(ev[:, 0].min())
    dw = c * np.sqrt(3.0) * max_torque
    k = shape_factor(inertia) * dt * (RK4_ERROR_CONSTANT / ATTITUDE_ERROR_PER_SECOND) ** 0.25
    # k r^(5/4) <= substeps for r = |w| + dw <= (substeps / k)^(4/5); 1e-9 below it for rounding
    w_fixed = max(0.0, (substeps / k) ** 0.8 * (1.0 - 1e-9) - dw)
    return float(k), float(dw), float(w_fixed * w_fixed), float(c)


@njit(inline="always")
def deriv(q0, q1, q2, q3, w0, w1, w2, t0, t1, t2, J, Ji):
    """Right-hand side of ``eq:followersa``-``eq:followersb`` for one body, ``(dQ/dt (4 values), dw/dt (3 values))``.

    ``J``, ``Ji`` (3, 3): the body's inertia [kg m^2] and its inverse; torque ``t`` [N m] in body axes.
    """
    # eq:followersa: dq/dt = 1/2 (eta w + q x w), d eta/dt = -1/2 q.w
    dq0 = 0.5 * (q3 * w0 + (q1 * w2 - q2 * w1))
    dq1 = 0.5 * (q3 * w1 + (q2 * w0 - q0 * w2))
    dq2 = 0.5 * (q3 * w2 + (q0 * w1 - q1 * w0))
    dq3 = -0.5 * (q0 * w0 + q1 * w1 + q2 * w2)
    # eq:followersb: dw/dt = J^-1 (tau - w x J w)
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


@njit(inline="always")
def kinetic_body(w0, w1, w2, J):
    """``1/2 w^T J w`` [J] of one body."""
    j0 = J[0, 0] * w0 + J[0, 1] * w1 + J[0, 2] * w2
    j1 = J[1, 0] * w0 + J[1, 1] * w1 + J[1, 2] * w2
    j2 = J[2, 0] * w0 + J[2, 1] * w1 + J[2, 2] * w2
    return 0.5 * (w0 * j0 + w1 * j1 + w2 * j2)


@njit(inline="always")
def substep_count(w0, w1, w2, t0, t1, t2, substeps, rate_k, rate_fixed2, rate_c):
    """RK4 substeps of one body for one control period: ``ceil(k r^(5/4))`` for ``r = |w| + c |tau|``
    (the rate at the start of the period plus what the held torque can add), at least ``substeps``, at
    most :data:`MAX_SUBSTEPS`; a non-finite rate gets ``substeps``. Constants from :func:`adaptive_rule`."""
    wsq = w0 * w0 + w1 * w1 + w2 * w2
    if wsq > rate_fixed2:  # False for NaN
        r = math.sqrt(wsq) + rate_c * math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        want = rate_k * r * math.sqrt(math.sqrt(r))
        if want > substeps:
            return min(math.ceil(want), MAX_SUBSTEPS)
    return substeps


@njit(inline="always")
def rk4_body(q0, q1, q2, q3, w0, w1, w2, t0, t1, t2, J, Ji, h, n):
    """``n`` classical RK4 steps of length ``h`` [s] of ``eq:followersa``-``eq:followersb`` for one body with
    constant torque, each followed by ``Q <- Q / |Q|``; returns the new ``(q0, q1, q2, q3, w0, w1, w2)``."""
    hh = 0.5 * h
    h6 = h / 6.0
    for _ in range(n):
        k1 = deriv(q0, q1, q2, q3, w0, w1, w2, t0, t1, t2, J, Ji)
        k2 = deriv(
            q0 + hh * k1[0], q1 + hh * k1[1], q2 + hh * k1[2], q3 + hh * k1[3],
            w0 + hh * k1[4], w1 + hh * k1[5], w2 + hh * k1[6], t0, t1, t2, J, Ji,
        )  # fmt: skip
        k3 = deriv(
            q0 + hh * k2[0], q1 + hh * k2[1], q2 + hh * k2[2], q3 + hh * k2[3],
            w0 + hh * k2[4], w1 + hh * k2[5], w2 + hh * k2[6], t0, t1, t2, J, Ji,
        )  # fmt: skip
        k4 = deriv(
            q0 + h * k3[0], q1 + h * k3[1], q2 + h * k3[2], q3 + h * k3[3],
            w0 + h * k3[4], w1 + h * k3[5], w2 + h * k3[6], t0, t1, t2, J, Ji,
        )  # fmt: skip
        q0 = q0 + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
        q1 = q1 + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
        q2 = q2 + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
        q3 = q3 + h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
        w0 = w0 + h6 * (k1[4] + 2.0 * (k2[4] + k3[4]) + k4[4])
        w1 = w1 + h6 * (k1[5] + 2.0 * (k2[5] + k3[5]) + k4[5])
        w2 = w2 + h6 * (k1[6] + 2.0 * (k2[6] + k3[6]) + k4[6])
        nq = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        q0, q1, q2, q3 = q0 / nq, q1 / nq, q2 / nq, q3 / nq
    return q0, q1, q2, q3, w0, w1, w2


@njit
def transition(b, p, s, nxt, out):
    """The transition stage for copy ``b``: every body over one control period ``p.dt`` [s] with its
    torque held (zero-order hold), adaptive substeps per body (:func:`substep_count`).

    Args:
        p: :class:`~quatsync_env.pipeline.Params`: ``inertia``, ``inertia_inv`` (N, 3, 3), ``dt``, ``substeps``,
            ``rule`` (4,) :func:`adaptive_rule`'s ``(k, dw, w_fixed^2, c)``;
        s: the :class:`~quatsync_env.pipeline.State` before the step: ``quat`` (B, N, 4), ``omega`` (B, N, 3) [rad/s];
        out: ``torque`` (B, N, 3) [N m], the torque each body feels over the period.
    Outputs:
        ``nxt.quat`` (B, N, 4), ``nxt.omega`` (B, N, 3) for copy ``b``.
    """
    quat, omega, torque, rule, dt, substeps = s.quat, s.omega, out.torque, p.rule, p.dt, p.substeps
    quat_out, omega_out, inertia, inertia_inv = nxt.quat, nxt.omega, p.inertia, p.inertia_inv
    h_fixed = dt / substeps
    for i in range(quat.shape[1]):
        t0, t1, t2 = torque[b, i, 0], torque[b, i, 1], torque[b, i, 2]
        w0, w1, w2 = omega[b, i, 0], omega[b, i, 1], omega[b, i, 2]
        n = substep_count(w0, w1, w2, t0, t1, t2, substeps, rule[0], rule[2], rule[3])
        h = h_fixed if n == substeps else dt / n
        y = rk4_body(
            quat[b, i, 0], quat[b, i, 1], quat[b, i, 2], quat[b, i, 3], w0, w1, w2, t0, t1, t2,
            inertia[i], inertia_inv[i], h, n,
        )  # fmt: skip
        quat_out[b, i, 0], quat_out[b, i, 1], quat_out[b, i, 2], quat_out[b, i, 3] = y[0], y[1], y[2], y[3]
        omega_out[b, i, 0], omega_out[b, i, 1], omega_out[b, i, 2] = y[4], y[5], y[6]


# ------------------------------------------------------------------------------------------------
# batched array functions (analysis, tests, scripts): loops over the scalar formulas above
@njit
def _flat_loop(quat, omega, torque, inertia, inertia_inv, dt, counts, quat_out, omega_out, derivative):
    """Row ``k`` of the outputs: :func:`deriv` (``derivative``) or ``counts[k]`` RK4 steps over ``dt``."""
    for k in range(quat.shape[0]):
        q0, q1, q2, q3 = quat[k, 0], quat[k, 1], quat[k, 2], quat[k, 3]
        w0, w1, w2, t0, t1, t2 = omega[k, 0], omega[k, 1], omega[k, 2], torque[k, 0], torque[k, 1], torque[k, 2]
        if derivative:
            s = deriv(q0, q1, q2, q3, w0, w1, w2, t0, t1, t2, inertia[k], inertia_inv[k])
        else:
            n = counts[k]
            s = rk4_body(q0, q1, q2, q3, w0, w1, w2, t0, t1, t2, inertia[k], inertia_inv[k], dt / n, n)
        for c in range(4):
            quat_out[k, c] = s[c]
        for c in range(3):
            omega_out[k, c] = s[4 + c]


@njit
def _kinetic_flat(omega, inertia, out):
    for k in range(omega.shape[0]):
        out[k] = kinetic_body(omega[k, 0], omega[k, 1], omega[k, 2], inertia[k])


@njit
def _counts_flat(omega, torque, substeps, k_, w_fixed_sq, c, out):
    for k in range(omega.shape[0]):
        out[k] = substep_count(
            omega[k, 0], omega[k, 1], omega[k, 2], torque[k, 0], torque[k, 1], torque[k, 2], substeps, k_, w_fixed_sq, c
        )


def _flat(x: NDArray, lead: tuple[int, ...], width: int) -> NDArray:
    return np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=np.float64), lead + (width,)).reshape(-1, width))


def _flat_inertia(inertia: NDArray, lead: tuple[int, ...]) -> NDArray:
    j = np.asarray(inertia, dtype=np.float64)
    return np.ascontiguousarray(np.broadcast_to(j, lead + (3, 3)).reshape(-1, 3, 3))


def _lead(*arrays: NDArray) -> tuple[int, ...]:
    return np.broadcast_shapes(*(np.shape(a)[:-1] for a in arrays))


def substep_counts(
    omega: NDArray, torque: NDArray, k: float, dw: float, w_fixed_sq: float, c: float, substeps: int
) -> NDArray:
    """:func:`substep_count` per body, shape ``omega.shape[:-1]`` (``dw`` is implied by ``w_fixed_sq``)."""
    lead = _lead(omega, torque)
    out = np.empty(int(np.prod(lead)), dtype=np.int64)
    _counts_flat(_flat(omega, lead, 3), _flat(torque, lead, 3), int(substeps), k, w_fixed_sq, c, out)
    return out.reshape(lead)


def quat_kinematics(quat: NDArray, omega: NDArray) -> NDArray:
    """Quaternion kinematics, ``eq:followersa``: ``dQ/dt = 1/2 Q (x) [omega, 0]``, shapes (..., 4), (..., 3) ->
    (..., 4)."""
    lead = _lead(quat, omega)
    eye = np.eye(3)
    return _derivs(quat, omega, np.zeros(3), eye, eye, lead)[0]


def euler_rates(omega: NDArray, torque: NDArray, inertia: NDArray, inertia_inv: NDArray) -> NDArray:
    """Euler's equations, ``eq:followersb``: ``dw/dt = J^-1 (-w x J w + tau)``.

    Args:
        omega: body rates [rad/s], shape (..., N, 3); torque [N m], shape (..., N, 3);
        inertia, inertia_inv: ``J_i`` [kg m^2] and its inverse, shape (N, 3, 3).
    """
    lead = _lead(omega, torque)
    return _derivs(np.array([0.0, 0.0, 0.0, 1.0]), omega, torque, inertia, inertia_inv, lead)[1]


def _derivs(quat, omega, torque, inertia, inertia_inv, lead):
    return _run_flat(quat, omega, torque, inertia, inertia_inv, 0.0, np.int64(1), lead, True)


def _run_flat(quat, omega, torque, inertia, inertia_inv, dt, counts, lead, derivative):
    """:func:`_flat_loop` over arrays of leading shape ``lead``; returns the two outputs reshaped."""
    K = int(np.prod(lead))
    q_out, w_out = np.empty((K, 4)), np.empty((K, 3))
    n = np.ascontiguousarray(np.broadcast_to(np.asarray(counts, dtype=np.int64), lead).reshape(-1))
    _flat_loop(
        _flat(quat, lead, 4), _flat(omega, lead, 3), _flat(torque, lead, 3),
        _flat_inertia(inertia, lead), _flat_inertia(inertia_inv, lead), float(dt), n, q_out, w_out, derivative,
    )  # fmt: skip
    return q_out.reshape(lead + (4,)), w_out.reshape(lead + (3,))


def integrate_adaptive(
    quat: NDArray,
    omega: NDArray,
    torque: NDArray,
    inertia: NDArray,
    inertia_inv: NDArray,
    dt: float,
    counts: ArrayLike,
    substeps: int | None = None,
) -> tuple[NDArray, NDArray]:
    """Advance ``eq:followersa``-``eq:followersb`` over ``dt`` [s] with the torque held, ``counts[..., i]`` RK4
    substeps for body ``i`` (:func:`rk4_body`). Shapes as :func:`integrate`; returns new arrays."""
    return _run_flat(quat, omega, torque, inertia, inertia_inv, dt, counts, _lead(quat, omega, torque), False)


def integrate(
    quat: NDArray,
    omega: NDArray,
    torque: NDArray,
    inertia: NDArray,
    inertia_inv: NDArray,
    dt: float,
    substeps: int = 1,
) -> tuple[NDArray, NDArray]:
    """Advance ``eq:followersa``-``eq:followersb`` over one control period ``dt`` [s] with the torque held constant,
    ``substeps`` fixed RK4 substeps.

    Args:
        quat: (..., N, 4) unit quaternions; omega: (..., N, 3) [rad/s]; torque: (..., N, 3) [N m];
        inertia, inertia_inv: (N, 3, 3).
    Returns:
        new ``(quat, omega)``; inputs are not modified.
    """
    return integrate_adaptive(quat, omega, torque, inertia, inertia_inv, dt, np.int64(substeps))


def rk4_step(
    quat: NDArray, omega: NDArray, torque: NDArray, inertia: NDArray, inertia_inv: NDArray, h: float
) -> tuple[NDArray, NDArray]:
    """One classical RK4 step of length ``h`` [s] of ``eq:followersa``-``eq:followersb`` with constant torque,
    then ``Q <- Q / |Q|``."""
    return integrate(quat, omega, torque, inertia, inertia_inv, h, 1)


def kinetic_energy(omega: NDArray, inertia: NDArray) -> NDArray:
    """``1/2 w^T J w`` [J] per agent (:func:`kinetic_body`), shape (..., N)."""
    lead = np.shape(omega)[:-1]
    out = np.empty(int(np.prod(lead)))
    _kinetic_flat(_flat(omega, lead, 3), _flat_inertia(inertia, lead), out)
    return out.reshape(lead)
