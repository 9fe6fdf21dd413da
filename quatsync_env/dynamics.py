"""Rigid-body dynamics, eqs. (1)-(2), and the integrator.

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

All functions are batched over any leading shape; ``inertia`` (N, 3, 3) broadcasts against
``omega`` (..., N, 3).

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

import numpy as np
from numpy.typing import NDArray

from .so3 import cross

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


def substep_counts(
    omega: NDArray, torque: NDArray, k: float, dw: float, w_fixed_sq: float, c: float, substeps: int
) -> NDArray:
    """RK4 substeps per body, shape ``omega.shape[:-1]``: ``ceil(k r^(5/4))`` for ``r = |w| + c |tau|``
    (the rate at the start of the period plus what the held torque can add), at least ``substeps``, at
    most :data:`MAX_SUBSTEPS` (non-finite rates get ``substeps``); ``k, dw, w_fixed_sq, c`` from
    :func:`adaptive_rule` (``dw`` is implied by ``w_fixed_sq`` and unused here).

    Written out like the numba kernel (``quatsync_env._fast``), so that both pick the same counts.
    """
    w0, w1, w2 = omega[..., 0], omega[..., 1], omega[..., 2]
    wsq = w0 * w0 + w1 * w1 + w2 * w2
    n = np.full(wsq.shape, substeps, dtype=np.int64)
    fast = wsq > w_fixed_sq  # False for NaN
    if fast.any():
        t = torque[fast]
        t0, t1, t2 = t[..., 0], t[..., 1], t[..., 2]
        r = np.sqrt(wsq[fast]) + c * np.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        want = k * r * np.sqrt(np.sqrt(r))
        n[fast] = np.where(want > substeps, np.minimum(np.ceil(want), MAX_SUBSTEPS), substeps).astype(np.int64)
    return n


def quat_kinematics(quat: NDArray, omega: NDArray) -> NDArray:
    """Quaternion kinematics, eq. (1): ``dQ/dt = 1/2 Q (x) [omega, 0]``.

    Args:
        quat: unit quaternions, scalar-last ``[q, eta]``, shape (..., 4).
        omega: body angular velocity [rad/s], shape (..., 3).
    Returns:
        dQ/dt, shape (..., 4): ``(1/2 (eta w + q x w), -1/2 q.w)``.
    """
    v, e = quat[..., :3], quat[..., 3:]
    dv = 0.5 * (e * omega + cross(v, omega))
    de = -0.5 * np.sum(v * omega, axis=-1, keepdims=True)
    return np.concatenate((dv, de), axis=-1)


def _matvec(m: NDArray, x: NDArray) -> NDArray:
    """(N, 3, 3) @ (..., N, 3) -> (..., N, 3), written out (faster than matmul on 3-vectors)."""
    return m[..., 0] * x[..., 0:1] + m[..., 1] * x[..., 1:2] + m[..., 2] * x[..., 2:3]


def euler_rates(omega: NDArray, torque: NDArray, inertia: NDArray, inertia_inv: NDArray) -> NDArray:
    """Euler's equations, eq. (2): ``dw/dt = J^-1 (-w x J w + tau)``.

    Args:
        omega: body rates [rad/s], shape (..., N, 3).
        torque: body torque [N m], shape (..., N, 3).
        inertia: ``J_i`` [kg m^2], shape (N, 3, 3).
        inertia_inv: ``J_i^-1``, shape (N, 3, 3).
    """
    jw = _matvec(inertia, omega)
    return _matvec(inertia_inv, torque - cross(omega, jw))


def rk4_step(
    quat: NDArray, omega: NDArray, torque: NDArray, inertia: NDArray, inertia_inv: NDArray, h: float
) -> tuple[NDArray, NDArray]:
    """One classical RK4 step of eqs. (1)-(2) with constant torque, then ``Q <- Q / |Q|``."""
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


def integrate(
    quat: NDArray,
    omega: NDArray,
    torque: NDArray,
    inertia: NDArray,
    inertia_inv: NDArray,
    dt: float,
    substeps: int = 1,
) -> tuple[NDArray, NDArray]:
    """Advance eqs. (1)-(2) over one control period ``dt`` [s] with the torque held constant.

    Args:
        quat: (..., N, 4) unit quaternions; omega: (..., N, 3) [rad/s]; torque: (..., N, 3) [N m];
        inertia, inertia_inv: (N, 3, 3).
    Returns:
        new ``(quat, omega)``; inputs are not modified.
    """
    h = dt / substeps
    for _ in range(substeps):
        quat, omega = rk4_step(quat, omega, torque, inertia, inertia_inv, h)
    return quat, omega


def integrate_adaptive(
    quat: NDArray,
    omega: NDArray,
    torque: NDArray,
    inertia: NDArray,
    inertia_inv: NDArray,
    dt: float,
    counts: NDArray,
    substeps: int,
) -> tuple[NDArray, NDArray]:
    """:func:`integrate` with ``counts[..., i]`` substeps for body ``i`` (see :func:`substep_counts`).

    Bodies with ``substeps`` substeps go through one batched :func:`integrate`; the others, grouped by
    count, through one call per count. Every operation is elementwise per body, so a body's result
    does not depend on the others.
    """
    quat_new, omega_new = integrate(quat, omega, torque, inertia, inertia_inv, dt, substeps)
    if not (counts != substeps).any():
        return quat_new, omega_new
    lead = quat.shape[:-2]
    n_agents = quat.shape[-2]
    agent = np.broadcast_to(np.arange(n_agents), lead + (n_agents,))
    for n in np.unique(counts[counts != substeps]):
        sel = counts == n
        jj = agent[sel]
        quat_new[sel], omega_new[sel] = integrate(
            quat[sel], omega[sel], torque[sel], inertia[jj], inertia_inv[jj], dt, int(n)
        )
    return quat_new, omega_new


def kinetic_energy(omega: NDArray, inertia: NDArray) -> NDArray:
    """``1/2 w^T J w`` [J] per agent, shape (..., N)."""
    return 0.5 * np.sum(omega * _matvec(inertia, omega), axis=-1)
