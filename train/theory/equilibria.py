"""(c) Undesired equilibria, Theorem 1 item ``leaderless_uss`` and Theorem 2 item ``ittem2``.

With gains whose ``W`` have distinct eigenvalues, equilibria of each kind are built (an edge at a pi
rotation about an eigenvector of ``W_rho``, the set ``qpho``; an auxiliary error ``P~_i`` at pi about one
of ``W_gamma``, ``qgama``; the leader at pi from ``Q_d`` about one of ``W_d``, ``qd``); the continuous closed
loop is linearised by finite differences on a minimal chart, its largest real part reported and compared
with the paper's analytic Jacobian (``eq:jacobian_undesired2`` / ``jacobian_d``); a perturbation of 1e-6
along the unstable eigenvector is simulated through the env and leaves.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from baselines import Gains
from baselines import theory as th
from quatsync_env import Simulator, SyncConfig, so3
from quatsync_env.scenarios import make_scenario

from .common import DISTINCT_GAINS, MODES, controller, public


def equilibrium_cases(mode: str, quick: bool) -> list[tuple[str, int, int]]:
    """(case, index, eigenvector) triples on the ten-agent paper tree."""
    eigs = (0,) if quick else (0, 1, 2)
    cases = [("desired", 0, 0)]
    for e in eigs:
        cases += [("edge", 0, e), ("aux", 0, e)]
        if not quick:
            cases += [("edge", 6, e), ("aux", 9, e)]
        if mode == "leader_follower":
            cases.append(("leader", 0, e))
    return cases


def linearise(config: SyncConfig, gains: Gains, eq: th.Equilibrium, tol: float = 1e-7) -> dict[str, Any]:
    """Spectrum of the continuous closed loop's chart Jacobian at ``eq``: its largest real part, the number
    of eigenvalues with real part above ``tol`` and of eigenvalues within ``tol`` of zero."""
    a = th.chart_jacobian(config, gains, eq)
    ev = np.linalg.eigvals(a)
    top = ev[np.argmax(ev.real)]
    return {
        "residual": th.equilibrium_residual(config, gains, eq),
        "max_real_eig": float(top.real),
        "max_real_eig_imag": float(top.imag),
        "n_positive": int((ev.real > tol).sum()),
        "n_zero": int((np.abs(ev) < tol).sum()),
        "_jac": a,
        "_eigvals": ev,
    }


def analyse_equilibrium(config: SyncConfig, gains: Gains, case: str, index: int, eig: int) -> dict[str, Any]:
    """Linearise at one equilibrium: finite-difference chart Jacobian vs the paper's analytic one."""
    eq = th.undesired_equilibrium(config, gains, case, index=index, eig=eig)
    lin = linearise(config, gains, eq)
    ev = lin["_eigvals"]
    evp = np.linalg.eigvals(th.paper_jacobian(config, gains, eq))
    match = float(np.max(np.min(np.abs(evp[:, None] - ev[None, :]), axis=1)))
    return {
        "case": case,
        "index": eq.index,
        "eig": eq.eig,
        "detail": eq.detail,
        **lin,
        "paper_jacobian_max_real_eig": float(evp.real.max()),
        "spectra_match": match,
        "V_star": float(th.lyapunov(config, gains, eq.quat, eq.aux, eq.omega, eq.quat_d)),
        "_eq": eq,
    }


def case_angle(config: SyncConfig, eq: th.Equilibrium, quat, aux, quat_d) -> np.ndarray:
    """The angle [deg] that sits at 180 at the equilibrium: that edge's, that agent's P~, or the leader's."""
    if eq.case == "edge":
        s, d = config.graph_obj.edges[eq.index]
        return np.rad2deg(so3.relative_angle(quat[..., s, :], quat[..., d, :]))
    if eq.case == "aux":
        return np.rad2deg(so3.relative_angle(aux[..., eq.index, :], quat[..., eq.index, :]))
    if eq.case == "leader":
        return np.rad2deg(so3.relative_angle(quat_d, quat[..., 0, :]))
    return np.zeros(np.shape(quat)[:-2])


def perturbation_run(
    config: SyncConfig, gains: Gains, res: dict[str, Any], eps: float = 1e-6, settle: float = 20.0
) -> dict[str, Any]:
    """Start at the equilibrium plus ``eps`` along the unstable eigenvector; run the env + controller for
    ``ln(1 / eps) / lambda_max + settle`` seconds (the time to grow to O(1), then ``settle`` more)."""
    eq, a = res["_eq"], res["_jac"]
    ev, vec = np.linalg.eig(a)
    k = int(np.argmax(ev.real))
    seconds = min(150.0, float(np.log(1.0 / eps) / ev[k].real) + settle)
    v = np.real(vec[:, k]) if abs(ev[k].imag) < 1e-12 else np.real(vec[:, k] + vec[:, k].conj())
    v /= np.linalg.norm(v)
    quat, aux, omega = th.chart_to_state(eq, eps * v)
    sim = Simulator(config)
    sim.reset()
    obs = sim.set_state(quat=quat[None], omega=omega[None], quat_d=None if eq.quat_d is None else eq.quat_d[None])
    ctrl = controller(config, gains)
    ctrl.set_aux_quat(aux)
    steps = int(round(seconds / config.dt))
    dist = np.empty(steps + 1)
    ang = np.empty(steps + 1)
    for n in range(steps + 1):
        x = th.state_to_chart(eq, sim.quat[0], ctrl.aux_quat[0], sim.omega[0])
        dist[n] = np.linalg.norm(x)
        ang[n] = case_angle(config, eq, sim.quat[0], ctrl.aux_quat[0], sim.quat_d[0])
        if n < steps:
            obs, _, _, info = sim.step(ctrl.act_batch(obs))
    t = np.arange(steps + 1) * config.dt
    win = (dist > 10 * eps) & (dist < 1000 * eps)
    rate = float(np.polyfit(t[win], np.log(dist[win]), 1)[0]) if win.sum() > 5 else None
    left = np.flatnonzero(np.abs(ang - ang[0]) > 10.0)
    v_end = th.lyapunov(config, gains, sim.quat[0], ctrl.aux_quat[0], sim.omega[0], sim.quat_d[0])
    return {
        "eps": eps,
        "lambda_max": float(ev[k].real),
        "fitted_growth_rate": rate,
        "time_to_depart_10deg_s": float(t[left[0]]) if left.size else None,
        "case_angle_start_deg": float(ang[0]),
        "case_angle_end_deg": float(ang[-1]),
        "final_max_edge_angle_deg": float(info["max_edge_angle_deg"][0]),
        "V_star": res["V_star"],
        "V_end": float(v_end),
        "_t": t,
        "_dist": dist,
    }


def run(quick: bool) -> dict[str, Any]:
    """Study (c): every case with distinct-eigenvalue gains, a perturbation run per kind, and the paper's
    own gains (repeated eigenvalues: the equilibria are not isolated but still unstable)."""
    rows, perts = [], []
    for mode in MODES:
        cfg = make_scenario(f"paper_{mode}")
        gains = DISTINCT_GAINS[mode]
        for case, idx, e in equilibrium_cases(mode, quick):
            rows.append({"mode": mode, **analyse_equilibrium(cfg, gains, case, idx, e)})
        for case in ("edge", "aux", "leader"):
            cand = [r for r in rows if r["mode"] == mode and r["case"] == case]
            if cand:
                pr = perturbation_run(cfg, gains, cand[0], settle=40.0 if quick else 60.0)
                pr.update(mode=mode, case=case, detail=cand[0]["detail"])
                perts.append(pr)
    paper_rows = []
    for mode in MODES:
        cfg = make_scenario(f"paper_{mode}")
        gains = Gains.paper(mode)
        for case in ("edge", "aux") + (("leader",) if mode == "leader_follower" else ()):
            for e in (0, 2):
                paper_rows.append({"mode": mode, **analyse_equilibrium(cfg, gains, case, 0, e)})
    return {
        "gains": {m: g.to_dict() for m, g in DISTINCT_GAINS.items()},
        "equilibria": [public(r) for r in rows],
        "perturbations": [public(r) for r in perts],
        "paper_gains": [public(r) for r in paper_rows],
        "_perturbations": perts,
    }
