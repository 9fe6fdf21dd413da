"""Check the paper's theory numerically with the velocity-free controller in the loop.

(a) Lyapunov: eq. (22) (leaderless) / eq. (35) (leader-follower) from the true state and the
    controller's ``P_i``. In continuous time its rate must equal ``-k_P |psi|^2`` (eqs. 25, 37): checked
    by a central difference along the closed-loop vector field at random states. Along sampled-data
    trajectories (torque and ``beta`` held over ``dt``) ``V`` must be non-increasing up to a
    discretisation error that shrinks with ``dt``: the largest one-step increase and the mismatch of the
    finite difference ``(V_{n+1} - V_n) / dt`` against the trapezoid of ``-k_P |psi|^2`` are reported for
    several ``dt``.
(b) Almost-global convergence, Monte Carlo: random trees of 3 to 10 agents, attitudes and ``P_i(0)``
    uniform on SO(3), rates uniform in a ball, random ``Q_d``; both modes with the paper's gains. The
    fraction that synchronises within the horizon and the distribution of times to 1 deg, by the
    convention of :mod:`train.evaluate` (the max edge angle and, leader-follower, the max angle to ``Q_d``
    stay below 1 deg from that time on). Copies are batched per
    tree; a group stops early only once every copy's ``V`` is below a level that certifies (V being
    non-increasing) that no edge or leader angle can exceed 1 deg again.
(c) Undesired equilibria, Theorems 1(ii) and 2(ii): with gains whose ``W`` have distinct eigenvalues,
    equilibria of each kind are built (an edge at a pi rotation about an eigenvector of ``W_rho``, an
    auxiliary error ``P~_i`` at pi about one of ``W_gamma``, the leader at pi from ``Q_d`` about one of
    ``W_d``); the continuous closed loop is linearised by finite differences on a minimal chart, its
    largest real part reported and compared with the paper's analytic Jacobian (eqs. 37 / 56); a
    perturbation of 1e-6 along the unstable eigenvector is simulated through the env and leaves.
(d) Sampled-data margin: the paper's scenarios at control periods from 0.005 s to 0.1 s.

Usage: ``python -m train.verify_theory [--quick] [--only a,b,c,d] [--out runs]``; writes
``results.json`` (and figures) to a new run folder ``runs/verify_theory__<time>/``.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from baselines import Gains, RepeatedEigenvalueWarning, VelocityFreeController
from baselines import theory as th
from quatsync_env import Simulator, SyncConfig, graph, so3
from quatsync_env.scenarios import PAPER_INERTIA, make_scenario
from train import evaluate
from train.atomic import save_atomic, write_atomic
from train.reproduce_paper import make_run_dir

DISTINCT_GAINS = {
    "leaderless": Gains(k_q=0.04, k_p=0.1, c_rho=(1.0, 2.0), c_gamma=(1.0, 2.0)),
    "leader_follower": Gains(k_q=0.08, k_p=0.1, k_1=0.16, c_rho=(1.0, 2.0), c_gamma=(1.0, 2.0), c_d=(2.0, 1.0)),
}
"""Section VII's k gains with c = (1, 2) (``c_d = (2, 1)``): W eigenvalues (1, 2, 3), all distinct."""
MODES = ("leaderless", "leader_follower")


def _controller(config: SyncConfig, gains: Gains | None = None, n_envs: int = 1) -> VelocityFreeController:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RepeatedEigenvalueWarning)
        return VelocityFreeController(config, gains=gains, n_envs=n_envs)


def _substeps(dt: float) -> int:
    """RK4 substeps of at most 0.01 s (as the independent sampled-data measurement of docs/baselines.md)."""
    return max(1, int(np.ceil(dt / 0.01 - 1e-9)))


# ----------------------------------------------------------------------------------------------
# (a) Lyapunov
def lyapunov_identity(mode: str, n_states: int = 50, seed: int = 0) -> dict[str, Any]:
    """Continuous time: numerical dV/dt along the vector field against ``-k_P |psi|^2`` at random states."""
    cfg = make_scenario(f"paper_{mode}")
    gains = Gains.for_config(cfg)
    rng = np.random.default_rng(seed)
    n = cfg.n_agents
    quat = so3.random_quat(rng, (n_states, n))
    aux = so3.random_quat(rng, (n_states, n))
    omega = 0.5 * rng.standard_normal((n_states, n, 3))
    qd = so3.random_quat(rng, n_states) if cfg.leader_follower else None
    num = th.numerical_lyapunov_rate(cfg, gains, quat, aux, omega, qd)
    paper = th.lyapunov_rate(cfg, gains, quat, aux)
    err = np.abs(num - paper)
    return {
        "mode": mode,
        "n_states": n_states,
        "max_abs_error": float(err.max()),
        "max_rel_error": float((err / np.maximum(np.abs(paper), 1e-300)).max()),
        "max_abs_rate": float(np.abs(paper).max()),
    }


def lyapunov_trajectory(mode: str, dt: float, seconds: float) -> dict[str, Any]:
    """Sampled-data loop through the env: V along the trajectory and its finite-difference rate."""
    cfg = make_scenario(f"paper_{mode}", dt=dt, substeps=_substeps(dt))
    gains = Gains.for_config(cfg)
    sim = Simulator(cfg)
    obs = sim.reset()
    ctrl = _controller(cfg)
    steps = int(round(seconds / dt))
    v = np.empty(steps + 1)
    vdot = np.empty(steps + 1)
    for k in range(steps + 1):
        # P_i(t_k) is ctrl.aux_quat before the k-th call; the state is sim's at t_k
        v[k] = th.lyapunov(cfg, gains, sim.quat[0], ctrl.aux_quat[0], sim.omega[0], sim.quat_d[0])
        vdot[k] = th.lyapunov_rate(cfg, gains, sim.quat[0], ctrl.aux_quat[0])
        if k < steps:
            obs, _, _, _ = sim.step(ctrl.act_batch(obs))
    dv = np.diff(v)
    mismatch = np.abs(dv / dt - 0.5 * (vdot[:-1] + vdot[1:]))
    return {
        "mode": mode,
        "dt": dt,
        "seconds": seconds,
        "V0": float(v[0]),
        "V_end": float(v[-1]),
        "max_step_increase": float(dv.max()),
        "max_step_increase_rel_V0": float(dv.max() / v[0]),
        "sum_increases_rel_V0": float(dv[dv > 0].sum() / v[0]),
        "n_increasing_steps": int((dv > 0).sum()),
        "fd_rate_mismatch_max": float(mismatch.max()),
        "fd_rate_mismatch_rel": float(mismatch.max() / np.abs(vdot).max()),
    }


# ----------------------------------------------------------------------------------------------
# (b) Monte Carlo
def _certificate(config: SyncConfig, gains: Gains, angle_deg: float = 1.0) -> float:
    """A level of V below which no edge angle (nor, leader-follower, leader angle) can reach ``angle_deg``:
    one edge at angle a contributes at least ``2 k_Q lambda_min(W_rho) sin^2(a/2)`` to V (and the leader
    ``2 k_1 lambda_min(W_d) sin^2(a/2)``). Halved as a margin for the O(dt) increases of sampled V."""
    w = gains.weight_matrices(config.ref_vectors)
    s2 = np.sin(np.deg2rad(angle_deg) / 2.0) ** 2
    level = 2.0 * gains.k_q * np.linalg.eigvalsh(w["rho"])[0] * s2
    if config.leader_follower:
        level = min(level, 2.0 * gains.k_1 * np.linalg.eigvalsh(w["d"])[0] * s2)
    return 0.5 * level


def monte_carlo_group(
    mode: str, n_agents: int, tree_seed: int, n_ics: int, seed: int, horizon: float, max_rate: float, dt: float = 0.01
) -> list[dict[str, Any]]:
    """One tree, ``n_ics`` random initial conditions batched in one Simulator; paper gains for the mode."""
    edges = graph.random_tree_edges(n_agents, tree_seed)
    steps = int(round(horizon / dt))
    cfg = SyncConfig(
        n_agents=n_agents,
        mode=mode,
        edges=edges,
        inertia=PAPER_INERTIA,
        dt=dt,
        substeps=_substeps(dt),
        init_attitude="uniform",
        init_max_rate=max_rate,
        max_steps=steps,
        controller_gains=Gains.paper(mode).to_dict(),
    )
    gains = Gains.paper(mode)
    sim = Simulator(cfg, n_envs=n_ics)
    obs = sim.reset(seed=seed)
    ctrl = _controller(cfg, n_envs=n_ics)
    rng = np.random.default_rng(seed + 7919)
    ctrl.set_aux_quat(so3.random_quat(rng, (n_ics, n_agents)))  # P_i(0) uniform on SO(3)
    q0, qd0 = sim.quat.copy(), sim.quat_d.copy()
    v0 = th.lyapunov(cfg, gains, sim.quat, ctrl.aux_quat, sim.omega, sim.quat_d)
    cert = _certificate(cfg, gains)
    error = np.empty((n_ics, steps + 1), dtype=np.float32)  # the synchronisation error of train.evaluate
    error[:, 0] = evaluate.sync_error_deg(sim)
    k = 0
    for k in range(steps):
        obs, _, _, info = sim.step(ctrl.act_batch(obs))
        error[:, k + 1] = evaluate.step_error_deg(info, cfg.leader_follower)
        if k % 100 == 99 and not (error[:, k + 1] >= 1.0).any():
            v = th.lyapunov(cfg, gains, sim.quat, ctrl.aux_quat, sim.omega, sim.quat_d)
            if np.all(v < cert):
                break  # V below the certificate level: no angle can reach 1 deg again
    ran = (k + 1) * dt
    t_1deg = evaluate.settle_time(error[:, : k + 2], dt * np.arange(k + 2), 1.0)
    out = []
    for e in range(n_ics):
        synced = bool(np.isfinite(t_1deg[e]))
        rec = {
            "mode": mode,
            "n_agents": n_agents,
            "tree_seed": tree_seed,
            "edges": [list(x) for x in edges],
            "synchronised": bool(synced),
            "time_to_1deg_s": float(t_1deg[e]) if synced else None,
            "simulated_s": ran,
            "final_max_edge_angle_deg": float(info["max_edge_angle_deg"][e]),
            "initial_max_edge_angle_deg": float(
                np.rad2deg(so3.relative_angle(q0[e, edges_arr(edges)[:, 0]], q0[e, edges_arr(edges)[:, 1]]).max())
            ),
            "V0": float(v0[e]),
            "saturation_count": int(ctrl.saturation_counts[e]),
        }
        if cfg.leader_follower:
            rec["final_leader_angle_deg"] = float(info["leader_angle_deg"][e])
            rec["initial_leader_angle_deg"] = float(np.rad2deg(so3.relative_angle(qd0[e], q0[e, 0])))
        out.append(rec)
    return out


def edges_arr(edges: Any) -> np.ndarray:
    return np.asarray(edges, dtype=np.int64).reshape(-1, 2)


def monte_carlo(
    n_per_mode: int,
    group_size: int,
    horizon: float,
    max_rate: float,
    seed: int = 0,
    modes=MODES,
    log=print,
    sizes: tuple[int, ...] = tuple(range(3, 11)),
) -> dict[str, Any]:
    """``n_per_mode`` initial conditions per mode in groups of ``group_size``, one random tree per group;
    the groups' numbers of agents cycle through ``sizes`` (default 3..10)."""
    rng = np.random.default_rng(seed)
    records: list[dict[str, Any]] = []
    for mode in modes:
        left, g = n_per_mode, 0
        while left > 0:
            b = min(group_size, left)
            n = int(sizes[g % len(sizes)])  # every tree size in turn; the tree itself is random
            t0 = time.time()
            recs = monte_carlo_group(
                mode, n, int(rng.integers(1 << 30)), b, int(rng.integers(1 << 30)), horizon, max_rate
            )
            records += recs
            ok = sum(r["synchronised"] for r in recs)
            log(
                f"  MC {mode:<15} group {g:>2}: N = {n:>2}, {ok}/{b} synchronised, ran {recs[0]['simulated_s']:.0f} s "
                f"({time.time() - t0:.1f} s wall)"
            )
            left -= b
            g += 1
    summary: dict[str, Any] = {"horizon_s": horizon, "max_rate_rad_s": max_rate, "dt_s": 0.01, "modes": {}}
    for mode in modes:
        rs = [r for r in records if r["mode"] == mode]
        times = np.array([r["time_to_1deg_s"] for r in rs if r["synchronised"]])
        summary["modes"][mode] = {
            "n": len(rs),
            "n_synchronised": int(sum(r["synchronised"] for r in rs)),
            "fraction": float(np.mean([r["synchronised"] for r in rs])),
            "time_to_1deg_s": {
                q: float(np.percentile(times, p)) if times.size else None
                for q, p in (("min", 0), ("p10", 10), ("median", 50), ("p90", 90), ("max", 100))
            },
            "saturation_count": int(sum(r["saturation_count"] for r in rs)),
            "n_agents_range": [min(r["n_agents"] for r in rs), max(r["n_agents"] for r in rs)],
            "median_time_to_1deg_by_n_agents_s": {
                str(n): float(np.median([r["time_to_1deg_s"] for r in rs if r["n_agents"] == n and r["synchronised"]]))
                for n in sorted({r["n_agents"] for r in rs if r["synchronised"]})
            },
        }
    return {"summary": summary, "records": records}


# ----------------------------------------------------------------------------------------------
# (c) undesired equilibria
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


def analyse_equilibrium(config: SyncConfig, gains: Gains, case: str, index: int, eig: int) -> dict[str, Any]:
    """Linearise at one equilibrium: finite-difference chart Jacobian vs the paper's analytic one."""
    eq = th.undesired_equilibrium(config, gains, case, index=index, eig=eig)
    a = th.chart_jacobian(config, gains, eq)
    ev = np.linalg.eigvals(a)
    evp = np.linalg.eigvals(th.paper_jacobian(config, gains, eq))
    match = float(np.max(np.min(np.abs(evp[:, None] - ev[None, :]), axis=1)))
    top = ev[np.argmax(ev.real)]
    return {
        "case": case,
        "index": index,
        "eig": eig,
        "detail": eq.detail,
        "residual": th.equilibrium_residual(config, gains, eq),
        "max_real_eig": float(top.real),
        "max_real_eig_imag": float(top.imag),
        "n_positive": int((ev.real > 1e-7).sum()),
        "n_zero": int((np.abs(ev) < 1e-7).sum()),
        "paper_jacobian_max_real_eig": float(evp.real.max()),
        "spectra_match": match,
        "V_star": float(th.lyapunov(config, gains, eq.quat, eq.aux, eq.omega, eq.quat_d)),
        "_eq": eq,
        "_jac": a,
    }


def _case_angle(config: SyncConfig, eq: th.Equilibrium, quat, aux, quat_d) -> np.ndarray:
    """The angle [deg] that sits at 180 at the equilibrium: that edge's, that agent's P~, or the leader's."""
    if eq.case == "edge":
        k = int(eq.detail.split()[1])
        s, d = config.graph_obj.edges[k]
        return np.rad2deg(so3.relative_angle(quat[..., s, :], quat[..., d, :]))
    if eq.case == "aux":
        i = int(eq.detail.split()[3])
        return np.rad2deg(so3.relative_angle(aux[..., i, :], quat[..., i, :]))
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
    ctrl = _controller(config, gains)
    ctrl.set_aux_quat(aux)
    steps = int(round(seconds / config.dt))
    dist = np.empty(steps + 1)
    ang = np.empty(steps + 1)
    for n in range(steps + 1):
        x = th.state_to_chart(eq, sim.quat[0], ctrl.aux_quat[0], sim.omega[0])
        dist[n] = np.linalg.norm(x)
        ang[n] = _case_angle(config, eq, sim.quat[0], ctrl.aux_quat[0], sim.quat_d[0])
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


# ----------------------------------------------------------------------------------------------
# (d) sampled-data margin
def dt_sweep(mode: str, dts: list[float], seconds: float = 90.0) -> list[dict[str, Any]]:
    """The paper scenario at each control period; edge (or reference) angle at 30 s and at the end."""
    out = []
    for dt in dts:
        cfg = make_scenario(f"paper_{mode}", dt=dt, substeps=_substeps(dt))
        sim = Simulator(cfg)
        obs = sim.reset()
        ctrl = _controller(cfg)
        steps = int(round(seconds / dt))
        key = "max_angle_to_ref_deg" if cfg.leader_follower else "max_edge_angle_deg"
        err = np.empty(steps)
        wmax = np.empty(steps)
        peak = 0.0
        for k in range(steps):
            obs, _, _, info = sim.step(ctrl.act_batch(obs))
            peak = max(peak, float(np.abs(ctrl.last_torque).max()))
            err[k] = info[key][0]
            wmax[k] = info["max_omega"][0]
        t = (np.arange(steps) + 1) * dt

        late = float(err[t > seconds - 10].max())
        earlier = float(err[(t > seconds - 30) & (t <= seconds - 20)].max())
        out.append(
            {
                "mode": mode,
                "dt": dt,
                "substeps": cfg.substeps,
                "angle_at_30s_deg": float(err[int(round(30 / dt)) - 1]),
                "angle_end_deg": float(err[-1]),
                "max_angle_last_10s_deg": late,
                "max_angle_20_to_30s_before_end_deg": earlier,
                "max_omega_last_10s": float(wmax[t > seconds - 10].max()),
                "peak_torque_component_Nm": peak,
                "saturation_count": ctrl.saturation_count,
                "converging": bool(late < 1.0 and late < earlier),
                "quantity": key,
            }
        )
    return out


# ----------------------------------------------------------------------------------------------
def _fmt(x: Any, spec: str = ".3g") -> str:
    return "-" if x is None else format(x, spec)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__
    )
    p.add_argument("--quick", action="store_true", help="small run (16 Monte Carlo initial conditions per mode, ...)")
    p.add_argument("--only", default="a,b,c,d", help="comma-separated subset of the checks a,b,c,d")
    p.add_argument("--mc-per-mode", type=int, default=None, help="Monte Carlo initial conditions per mode (200)")
    p.add_argument("--mc-horizon", type=float, default=300.0, help="Monte Carlo horizon [s] (300)")
    p.add_argument("--mc-rate", type=float, default=0.5, help="initial rates uniform in a ball of this radius [rad/s]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs", help="parent folder of the run folder")
    p.add_argument("--name", default="verify_theory")
    p.add_argument("--no-plots", action="store_true")
    args = p.parse_args(argv)
    only = {s.strip() for s in args.only.split(",") if s.strip()}
    if not only <= {"a", "b", "c", "d"}:
        raise ValueError(f"--only takes a subset of a,b,c,d, got {args.only!r}")
    mc_n = args.mc_per_mode if args.mc_per_mode is not None else (16 if args.quick else 200)
    if mc_n < 1 or not args.mc_horizon > 0:
        raise ValueError(f"--mc-per-mode and --mc-horizon must be positive, got {mc_n}, {args.mc_horizon}")
    run_dir = make_run_dir(args.out, args.name)
    results: dict[str, Any] = {"quick": args.quick}
    figs: dict[str, Any] = {}

    if "a" in only:
        print("(a) Lyapunov function eq. (22) / eq. (35)")
        ident = [lyapunov_identity(m, 20 if args.quick else 100, args.seed) for m in MODES]
        print("  continuous time, dV/dt (central difference) vs -k_P |psi|^2 at random states:")
        for r in ident:
            print(
                f"    {r['mode']:<16} {r['n_states']} states: max |error| {r['max_abs_error']:.2e} W "
                f"(rates up to {r['max_abs_rate']:.3g} W; relative {r['max_rel_error']:.1e})"
            )
        dts = [0.02, 0.01] if args.quick else [0.04, 0.02, 0.01, 0.005]
        secs = 10.0 if args.quick else 30.0
        traj = [lyapunov_trajectory(m, dt, secs) for m in MODES for dt in dts]
        print(f"  sampled-data loop through the env, paper scenarios, {secs:g} s:")
        print(
            f"    {'mode':<16} {'dt':>6} {'V0 [J]':>9} {'max step dV/V0':>15} {'sum dV>0 / V0':>14} "
            f"{'FD-rate mismatch (rel)':>23}"
        )
        for r in traj:
            print(
                f"    {r['mode']:<16} {r['dt']:>6.3f} {r['V0']:>9.4f} {r['max_step_increase_rel_V0']:>15.2e} "
                f"{r['sum_increases_rel_V0']:>14.2e} {r['fd_rate_mismatch_rel']:>23.2e}"
            )
        results["a"] = {"identity": ident, "trajectories": traj}

    if "b" in only:
        print(f"(b) Monte Carlo: {mc_n} initial conditions per mode, horizon {args.mc_horizon:g} s, dt = 0.01 s")
        mc = monte_carlo(mc_n, 8 if args.quick else 10, args.mc_horizon, args.mc_rate, args.seed)
        print(f"  {'mode':<16} {'synchronised':>13} {'fraction':>9} {'t(1 deg) min / median / p90 / max [s]':>40}")
        for mode, s in mc["summary"]["modes"].items():
            tt = s["time_to_1deg_s"]
            print(
                f"  {mode:<16} {s['n_synchronised']:>6}/{s['n']:<6} {s['fraction']:>9.3f} "
                f"{_fmt(tt['min'], '.1f'):>12} / {_fmt(tt['median'], '.1f')} / {_fmt(tt['p90'], '.1f')} / "
                f"{_fmt(tt['max'], '.1f')}"
            )
            by_n = ", ".join(f"{n}: {v:.0f}" for n, v in s["median_time_to_1deg_by_n_agents_s"].items())
            print(f"    median t(1 deg) [s] by number of agents: {by_n}")
        results["b"] = mc
        figs["b"] = mc

    if "c" in only:
        print("(c) undesired equilibria (Theorems 1(ii), 2(ii)), gains with distinct W eigenvalues (1, 2, 3)")
        print(
            f"  {'mode':<16} {'case':<8} {'idx':>3} {'eig':>3} {'max Re(lambda)':>15} {'paper Jacobian':>15} "
            f"{'spectra match':>14} {'residual':>9}"
        )
        rows, perts = [], []
        for mode in MODES:
            cfg = make_scenario(f"paper_{mode}")
            gains = DISTINCT_GAINS[mode]
            for case, idx, e in equilibrium_cases(mode, args.quick):
                r = analyse_equilibrium(cfg, gains, case, idx, e)
                r["mode"] = mode
                print(
                    f"  {mode:<16} {case:<8} {idx:>3} {e:>3} {r['max_real_eig']:>15.4f} "
                    f"{r['paper_jacobian_max_real_eig']:>15.4f} {r['spectra_match']:>14.1e} {r['residual']:>9.1e}"
                )
                rows.append(r)
            for case in ("edge", "aux", "leader"):
                cand = [r for r in rows if r["mode"] == mode and r["case"] == case]
                if cand:
                    pr = perturbation_run(cfg, gains, cand[0], settle=40.0 if args.quick else 60.0)
                    pr.update(mode=mode, case=case, detail=cand[0]["detail"])
                    perts.append(pr)
        print("  perturbation of 1e-6 along the unstable eigenvector, env + controller at dt = 0.01 s:")
        print(
            f"  {'mode':<16} {'case':<7} {'lambda_max':>10} {'fitted rate':>11} {'t(10 deg away)':>15} "
            f"{'angle start -> end [deg]':>25} {'V* -> V_end [J]':>20}"
        )
        for pr in perts:
            print(
                f"  {pr['mode']:<16} {pr['case']:<7} {pr['lambda_max']:>10.4f} "
                f"{_fmt(pr['fitted_growth_rate'], '.4f'):>11} "
                f"{_fmt(pr['time_to_depart_10deg_s'], '.2f'):>15} "
                f"{pr['case_angle_start_deg']:>11.2f} -> {pr['case_angle_end_deg']:<10.3g} "
                f"{pr['V_star']:>9.4f} -> {pr['V_end']:.2e}"
            )
        # the paper's own gains (repeated eigenvalues): the equilibria are not isolated but still unstable
        paper_rows = []
        for mode in MODES:
            cfg = make_scenario(f"paper_{mode}")
            gains = Gains.paper(mode)
            for case in ("edge", "aux") + (("leader",) if mode == "leader_follower" else ()):
                for e in (0, 2):
                    r = analyse_equilibrium(cfg, gains, case, 0, e)
                    r["mode"] = mode
                    paper_rows.append(r)
        print("  with the paper's own gains (W eigenvalues (c, c, 2c)): pi about an eigenvector of the repeated")
        print("  eigenvalue (eig 0: one point of a circle of equilibria) or of the simple one (eig 2). Leaderless")
        print("  counts include the 3 zero eigenvalues of the free common attitude.")
        for r in paper_rows:
            print(
                f"  {r['mode']:<16} {r['case']:<8} eig {r['eig']}: max Re(lambda) = {r['max_real_eig']:.4f}, "
                f"{r['n_zero']} zero eigenvalues, paper Jacobian {r['paper_jacobian_max_real_eig']:.4f}"
            )
        strip = lambda d: {k: v for k, v in d.items() if not k.startswith("_")}  # noqa: E731
        results["c"] = {
            "gains": {m: g.to_dict() for m, g in DISTINCT_GAINS.items()},
            "equilibria": [strip(r) for r in rows],
            "perturbations": [strip(r) for r in perts],
            "paper_gains": [strip(r) for r in paper_rows],
        }
        figs["c"] = perts

    if "d" in only:
        dts = [0.01, 0.05] if args.quick else [0.005, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08, 0.1]
        secs = 60.0 if args.quick else 90.0
        print(f"(d) sampled-data margin: paper scenarios, {secs:g} s, RK4 substeps of at most 0.01 s")
        print(
            f"  {'mode':<16} {'dt [s]':>7} {'angle at 30 s':>14} {'max, last 10 s':>15} {'max |w|, last 10 s':>19} "
            f"{'converging':>11}"
        )
        sweep = []
        for mode in MODES:
            for r in dt_sweep(mode, dts, secs):
                sweep.append(r)
                print(
                    f"  {mode:<16} {r['dt']:>7.3f} {r['angle_at_30s_deg']:>14.4g} {r['max_angle_last_10s_deg']:>15.4g} "
                    f"{r['max_omega_last_10s']:>19.3g} {str(r['converging']):>11}"
                )
        margin = {}
        for mode in MODES:
            rs = [r for r in sweep if r["mode"] == mode]
            ok = [r["dt"] for r in rs if r["converging"]]
            bad = [r["dt"] for r in rs if not r["converging"]]
            margin[mode] = {
                "largest_converging_dt": max(ok) if ok else None,
                "smallest_failing_dt": min(bad) if bad else None,
            }
            print(
                f"  {mode}: converges up to dt = {_fmt(margin[mode]['largest_converging_dt'])} s, "
                f"fails from dt = {_fmt(margin[mode]['smallest_failing_dt'])} s"
            )
        results["d"] = {"sweep": sweep, "margin": margin, "seconds": secs}
        figs["d"] = sweep

    write_atomic(run_dir / "results.json", lambda f: json.dump(results, f, indent=2))
    if not args.no_plots:
        _plots(run_dir, figs)
    print(f"results written to {run_dir}")
    return results


def _plots(run_dir: Path, figs: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if "c" in figs and figs["c"]:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for pr in figs["c"]:
            line = ax.semilogy(pr["_t"], pr["_dist"], lw=2.0, label=f"{pr['mode']}, {pr['case']}")[0]
            t = pr["_t"][pr["_t"] < np.log(1.0 / pr["eps"]) / pr["lambda_max"]]
            ax.semilogy(t, pr["eps"] * np.exp(pr["lambda_max"] * t), ls=(0, (2, 3)), color="k", lw=0.9)
            del line
        ax.set_ylim(1e-7, 1e2)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("distance from the equilibrium (chart norm)")
        ax.set_title("Leaving undesired equilibria (dashes: eps exp(lambda_max t))", fontsize=11)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        save_atomic(run_dir / "undesired_equilibria.png", lambda tmp: fig.savefig(tmp, dpi=110))
        plt.close(fig)
    if "d" in figs and figs["d"]:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for mode in MODES:
            rs = [r for r in figs["d"] if r["mode"] == mode]
            ax.loglog([r["dt"] for r in rs], [r["angle_at_30s_deg"] for r in rs], "o-", label=f"{mode}, at 30 s")
            ax.loglog(
                [r["dt"] for r in rs],
                [r["max_angle_last_10s_deg"] for r in rs],
                "s--",
                label=f"{mode}, max over last 10 s",
            )
        ax.axhline(1.0, color="k", lw=0.6, ls=":")
        ax.set_xlabel("control period dt [s]")
        ax.set_ylabel("max edge angle / angle to Q_d [deg]")
        ax.set_title("Sampled-data margin of the velocity-free controller")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3, which="both")
        fig.tight_layout()
        save_atomic(run_dir / "dt_margin.png", lambda tmp: fig.savefig(tmp, dpi=110))
        plt.close(fig)
    if "b" in figs:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        all_t = [r["time_to_1deg_s"] for r in figs["b"]["records"] if r["synchronised"]]
        bins = np.linspace(0.0, max(all_t) if all_t else 1.0, 41)
        for mode in MODES:
            tt = [r["time_to_1deg_s"] for r in figs["b"]["records"] if r["mode"] == mode and r["synchronised"]]
            if tt:
                ax.hist(tt, bins=bins, alpha=0.6, label=f"{mode} ({len(tt)} runs)")
        ax.set_xlabel("time to 1 deg [s]")
        ax.set_ylabel("count")
        ax.set_title("Monte Carlo: random trees (3-10 agents), uniform attitudes and P(0)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        save_atomic(run_dir / "monte_carlo_times.png", lambda tmp: fig.savefig(tmp, dpi=110))
        plt.close(fig)


if __name__ == "__main__":
    main()
