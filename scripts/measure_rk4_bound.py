"""Measure the RK4 error constant behind the adaptive substep rule of ``quatsync_env.dynamics``.

For single bodies tumbling torque-free at rate ``w``, integrated over 1 s with ``n`` RK4 substeps
per control period ``dt`` (``h = dt / n``), the attitude error against ``solve_ivp`` (DOP853, rtol
1e-13) is fitted by ``err ~ C * w * (s w h)^4`` per second, ``s = dynamics.shape_factor(J)``. The
script prints every measurement and the largest ``C``; ``dynamics.RK4_ERROR_CONSTANT`` must be at
least that. (Torque is not swept here: the adaptive rule adds the torque's rate increment per control
period, and ``tests/test_physics_reliability.py`` checks a full-torque episode end to end.)

    python scripts/measure_rk4_bound.py
"""

from __future__ import annotations

import os
import sys

import numpy as np
from scipy.integrate import solve_ivp

sys.path.insert(0, os.getcwd())  # the checkout in the current folder, not an installed copy

from quatsync_env import dynamics as dyn  # noqa: E402
from quatsync_env import so3  # noqa: E402
from quatsync_env.config import DEFAULT_INERTIA  # noqa: E402


def _rhs(j: np.ndarray, tau: np.ndarray):
    ji = np.linalg.inv(j)

    def f(_t, y):
        q, w = y[:4], y[4:]
        dq = np.concatenate((0.5 * (q[3] * w + np.cross(q[:3], w)), [-0.5 * q[:3] @ w]))
        return np.concatenate((dq, ji @ (tau - np.cross(w, j @ w))))

    return f


def attitude_error(j, q0, w0, tau, dt, n, T=1.0):
    steps = int(round(T / dt))
    ji = np.linalg.inv(j)
    q, w = q0[None], w0[None]
    for _ in range(steps):
        q, w = dyn.integrate(q, w, tau[None], j[None], ji[None], dt, n)
    sol = solve_ivp(_rhs(j, tau), (0.0, T), np.concatenate((q0, w0)), method="DOP853", rtol=1e-13, atol=1e-15)
    q_ref = sol.y[:4, -1] / np.linalg.norm(sol.y[:4, -1])
    return float(so3.relative_angle(q[0], q_ref)), float(np.abs(w[0] - sol.y[4:, -1]).max())


def main() -> None:
    rng = np.random.default_rng(0)
    a = rng.standard_normal((3, 3))
    rot = np.linalg.qr(a)[0]
    inertias = {
        "default": np.array(DEFAULT_INERTIA),
        "non-diagonal, moments 5x apart": rot @ np.diag([0.01, 0.03, 0.05]) @ rot.T,
        "thin (0.005, 0.02, 0.021)": np.diag([0.005, 0.02, 0.021]),
    }
    dt = 0.01
    worst = 0.0
    print(f"{'inertia':32s} {'s':>5s} {'w':>6s} {'n':>4s} {'w h':>7s} {'att err [rad]':>13s} {'C':>9s}")
    for name, j in inertias.items():
        s = dyn.shape_factor(j)
        for rate in (10.0, 50.0, 100.0, 300.0, 1000.0):
            for theta in (0.3, 0.1, 0.05):
                n = max(1, int(np.ceil(rate * dt / theta)))
                for _ in range(2):
                    d = rng.standard_normal(3)
                    w0 = rate * d / np.linalg.norm(d)
                    err, _ = attitude_error(j, so3.random_quat(rng), w0, np.zeros(3), dt, n)
                    wh = rate * dt / n
                    c = err / (rate * (s * wh) ** 4)
                    # below ~1e-10 rad the reference and rounding dominate: not a truncation-error sample
                    if err > 1e-10:
                        worst = max(worst, c)
                    print(f"{name:32s} {s:5.2f} {rate:6.0f} {n:4d} {wh:7.3f} {err:13.3e} {c:9.2e}")
    print(f"largest C = {worst:.3g} (dynamics.RK4_ERROR_CONSTANT = {dyn.RK4_ERROR_CONSTANT:g})")


if __name__ == "__main__":
    main()
