"""(d) Sampled-data margin: the paper's scenarios at control periods from 0.005 s to 0.1 s (the paper's
analysis is in continuous time; the env holds the torque ``lt`` and ``beta`` ``eq:auxiliary`` over ``dt``).

A period **converges** when the synchronisation error settles below 1 deg within the run, by the rule of
:mod:`train.evaluate` (strictly below from some sample to the end).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from quatsync_env import Simulator
from quatsync_env.scenarios import make_scenario
from train import evaluate

from .common import MODES, controller, substeps


def dt_sweep(mode: str, dts: list[float], seconds: float = 90.0) -> list[dict[str, Any]]:
    """The paper scenario at each control period; the synchronisation error at 30 s, over the last 10 s,
    and the time from which it stays below 1 deg."""
    out = []
    for dt in dts:
        cfg = make_scenario(f"paper_{mode}", dt=dt, substeps=substeps(dt))
        sim = Simulator(cfg)
        obs = sim.reset()
        ctrl = controller(cfg)
        steps = int(round(seconds / dt))
        err = np.empty(steps + 1)
        err[0] = evaluate.sync_error_deg(sim)[0]
        wmax = np.empty(steps)
        peak = 0.0
        for k in range(steps):
            obs, _, _, info = sim.step(ctrl.act_batch(obs))
            peak = max(peak, float(np.abs(ctrl.last_torque).max()))
            err[k + 1] = evaluate.step_error_deg(info, cfg.leader_follower)[0]
            wmax[k] = info["max_omega"][0]
        t = np.arange(steps + 1) * dt
        t_1 = float(evaluate.settle_time(err[None], t, 1.0)[0])
        out.append(
            {
                "mode": mode,
                "dt": dt,
                "substeps": cfg.substeps,
                "angle_at_30s_deg": float(err[int(round(30 / dt))]),
                "angle_end_deg": float(err[-1]),
                "max_angle_last_10s_deg": float(err[t > seconds - 10].max()),
                "max_omega_last_10s": float(wmax[t[1:] > seconds - 10].max()),
                "peak_torque_component_Nm": peak,
                "saturation_count": ctrl.saturation_count,
                "time_to_1deg_s": t_1 if np.isfinite(t_1) else None,
                "converging": bool(np.isfinite(t_1)),
                "quantity": "synchronisation error (train.evaluate)",
            }
        )
    return out


def run(quick: bool) -> dict[str, Any]:
    """Study (d): both modes over the grid of periods; the margin is the largest converging period."""
    dts = [0.01, 0.05] if quick else [0.005, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08, 0.1]
    secs = 60.0 if quick else 90.0
    sweep = [r for mode in MODES for r in dt_sweep(mode, dts, secs)]
    margin = {}
    for mode in MODES:
        rs = [r for r in sweep if r["mode"] == mode]
        ok = [r["dt"] for r in rs if r["converging"]]
        bad = [r["dt"] for r in rs if not r["converging"]]
        margin[mode] = {
            "largest_converging_dt": max(ok) if ok else None,
            "smallest_failing_dt": min(bad) if bad else None,
        }
    return {"sweep": sweep, "margin": margin, "seconds": secs}
