"""(g) The leader-follower reproduction of Section VII (``se7``) with ``Q_d`` far from ``P_i(0)``.

The paper's scenario (our choice ``Q_d = identity``) starts every ``P_i(0) = identity = Q_d``, which flatters
the loop: the auxiliary error ``P~_i`` then starts near the attitude error. Here ``Q_d`` is a rotation by
60, 120 and 170 deg about :data:`AXIS` (everything else as in the paper's scenario: attitudes, rates,
gains, ``P_i(0) = identity``, dt = 0.01 s). Reported per angle: the synchronisation error of
:mod:`train.evaluate` (max edge angle and max angle to ``Q_d``) at 30, 40 and 60 s, the time from which it
stays below 1 deg and the time from which the run stays near the desired set ``Gamma_d`` (also every
``P~_i`` below 1 deg and ``|omega|`` below ``OMEGA_TOL``), both by the settle rule of :mod:`train.evaluate`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from quatsync_env import Simulator, so3
from quatsync_env.scenarios import make_scenario
from train import evaluate

from .common import aux_error_deg, controller, desired_set_times

AXIS = (1.0, 1.0, 1.0)
"""The axis of ``Q_d`` [unnormalised]."""
ANGLES_DEG = (0.0, 60.0, 120.0, 170.0)


def far_reference(angles_deg=ANGLES_DEG, seconds: float = 300.0) -> list[dict[str, Any]]:
    """One batched run of the paper's leader-follower scenario per ``Q_d`` angle."""
    cfg = make_scenario("paper_leader_follower", max_steps=int(round(seconds / 0.01)))
    b = len(angles_deg)
    axis = np.asarray(AXIS, dtype=float) / np.linalg.norm(AXIS)
    qd = np.stack([so3.axis_angle(axis, np.deg2rad(a)) for a in angles_deg])
    sim = Simulator(cfg, n_envs=b)
    sim.reset()
    obs = sim.set_state(quat_d=qd)
    ctrl = controller(cfg, n_envs=b)
    steps = cfg.max_steps
    err = np.empty((b, steps + 1))
    aux = np.empty_like(err)
    wmax = np.empty_like(err)
    err[:, 0] = evaluate.sync_error_deg(sim)
    aux[:, 0] = aux_error_deg(sim.quat, ctrl.aux_quat)
    wmax[:, 0] = np.linalg.norm(sim.omega, axis=-1).max(axis=-1)
    for k in range(steps):
        obs, _, _, info = sim.step(ctrl.act_batch(obs))
        err[:, k + 1] = evaluate.step_error_deg(info, True)
        aux[:, k + 1] = aux_error_deg(sim.quat, ctrl.aux_quat)
        wmax[:, k + 1] = np.linalg.norm(sim.omega, axis=-1).max(axis=-1)
    t = cfg.dt * np.arange(steps + 1)
    times = desired_set_times(err, aux, wmax, t)

    def at(x: np.ndarray, s: float) -> float:
        return float(x[int(round(s / cfg.dt))])

    out = []
    for e, ang in enumerate(angles_deg):
        fin = {k: float(v[e]) for k, v in times.items()}
        out.append(
            {
                "quat_d_angle_deg": float(ang),
                "quat_d": qd[e].tolist(),
                "error_at_30s_deg": at(err[e], 30.0),
                "error_at_40s_deg": at(err[e], 40.0),
                "error_at_60s_deg": at(err[e], 60.0),
                "final_error_deg": float(err[e, -1]),
                "final_aux_error_deg": float(aux[e, -1]),
                "final_max_omega": float(wmax[e, -1]),
                "time_to_1deg_s": fin["sync"] if np.isfinite(fin["sync"]) else None,
                "time_to_desired_set_s": fin["desired"] if np.isfinite(fin["desired"]) else None,
                "seconds": seconds,
                "saturation_count": int(ctrl.saturation_counts[e]),
            }
        )
    return out
