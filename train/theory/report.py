"""The printed report and the figures of ``python -m train.verify_theory``, one section per study."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from train.atomic import save_atomic

from .common import MODES, fmt


def print_a(r: dict[str, Any], log=print) -> None:
    log("(a) Lyapunov functions Lyap2 (23) / elf_lyapunov")
    log("  continuous time, dV/dt (central difference) vs -k_P |psi|^2 (v3 (29) / v4l (47)) at random states:")
    for x in r["identity"]:
        log(
            f"    {x['mode']:<16} {x['n_states']} states: max |error| {x['max_abs_error']:.2e} W "
            f"(rates up to {x['max_abs_rate']:.3g} W; relative {x['max_rel_error']:.1e})"
        )
    log(f"  sampled-data loop through the env, paper scenarios, {r['seconds']:g} s:")
    log(
        f"    {'mode':<16} {'dt':>6} {'V0 [J]':>9} {'max step dV/V0':>15} {'sum dV>0 / V0':>14} "
        f"{'FD-rate mismatch (rel)':>23}"
    )
    for x in r["trajectories"]:
        log(
            f"    {x['mode']:<16} {x['dt']:>6.3f} {x['V0']:>9.4f} {x['max_step_increase_rel_V0']:>15.2e} "
            f"{x['sum_increases_rel_V0']:>14.2e} {x['fd_rate_mismatch_rel']:>23.2e}"
        )


def print_mc(mc: dict[str, Any], log=print) -> None:
    log(
        f"  {'mode':<16} {'synchronised':>13} {'desired set':>12} "
        f"{'t(1 deg) min / median / p90 / max [s]':>40} {'t(desired set) median / max [s]':>32}"
    )
    for mode, s in mc["summary"]["modes"].items():
        tt, td = s["time_to_1deg_s"], s["time_to_desired_set_s"]
        log(
            f"  {mode:<16} {s['n_synchronised']:>6}/{s['n']:<6} {s['n_desired_set']:>5}/{s['n']:<6} "
            f"{fmt(tt['min'], '.1f'):>12} / {fmt(tt['median'], '.1f')} / {fmt(tt['p90'], '.1f')} / "
            f"{fmt(tt['max'], '.1f'):<8} {fmt(td['median'], '.1f'):>20} / {fmt(td['max'], '.1f')}"
        )
        by_n = ", ".join(f"{n}: {v:.0f}" for n, v in s["median_time_to_1deg_by_n_agents_s"].items())
        log(f"    median t(1 deg) [s] by number of agents: {by_n}")
        (ks, ns), (ku, nu) = s["desired_set_if_sampled_loop_stable"], s["desired_set_if_sampled_loop_unstable"]
        log(
            f"    sampled loop at dt = {mc['summary']['dt_s']:g} s, linearised at each run's desired equilibrium: "
            f"spectral radius < 1 on {ns} runs ({ks} reach the desired set), >= 1 on {nu} ({ku} reach it); "
            f"largest radius {s['sampled_loop_spectral_radius_max']:.7f}"
        )
    for r in mc.get("reruns", []):
        b, a = r["before"], r["after"]
        log(
            f"  {r['mode']} tree of {r['n_agents']} agents (tree_seed {r['tree_seed']}): at dt = {b['dt_s']:g} s "
            f"{b['n_desired_set']}/{b['n']} reach the desired set (sampled loop radius "
            f"{b['sampled_loop_spectral_radius_range'][0]:.7f}-{b['sampled_loop_spectral_radius_range'][1]:.7f}); "
            f"at dt = {a['dt_s']:g} s {a['n_desired_set']}/{a['n']} (radius "
            f"{a['sampled_loop_spectral_radius_range'][0]:.7f}-{a['sampled_loop_spectral_radius_range'][1]:.7f})"
        )


def print_c(r: dict[str, Any], log=print) -> None:
    log("(c) undesired equilibria (Theorem 1 leaderless_uss, Theorem 2 ittem2), gains with W eigenvalues (1, 2, 3)")
    log(
        f"  {'mode':<16} {'case':<8} {'idx':>3} {'eig':>3} {'max Re(lambda)':>15} {'paper Jacobian':>15} "
        f"{'spectra match':>14} {'residual':>9}"
    )
    for x in r["equilibria"]:
        log(
            f"  {x['mode']:<16} {x['case']:<8} {x['index']:>3} {x['eig']:>3} {x['max_real_eig']:>15.4f} "
            f"{x['paper_jacobian_max_real_eig']:>15.4f} {x['spectra_match']:>14.1e} {x['residual']:>9.1e}"
        )
    log("  perturbation of 1e-6 along the unstable eigenvector, env + controller at dt = 0.01 s:")
    log(
        f"  {'mode':<16} {'case':<7} {'lambda_max':>10} {'fitted rate':>11} {'t(10 deg away)':>15} "
        f"{'angle start -> end [deg]':>25} {'V* -> V_end [J]':>20}"
    )
    for p in r["perturbations"]:
        log(
            f"  {p['mode']:<16} {p['case']:<7} {p['lambda_max']:>10.4f} {fmt(p['fitted_growth_rate'], '.4f'):>11} "
            f"{fmt(p['time_to_depart_10deg_s'], '.2f'):>15} {p['case_angle_start_deg']:>11.2f} -> "
            f"{p['case_angle_end_deg']:<10.3g} {p['V_star']:>9.4f} -> {p['V_end']:.2e}"
        )
    log("  with the paper's own gains (W eigenvalues (c, c, 2c)): pi about an eigenvector of the repeated")
    log("  eigenvalue (eig 0: one point of a circle of equilibria) or of the simple one (eig 2). Leaderless")
    log("  counts include the 3 zero eigenvalues of the free common attitude.")
    for x in r["paper_gains"]:
        log(
            f"  {x['mode']:<16} {x['case']:<8} eig {x['eig']}: max Re(lambda) = {x['max_real_eig']:.4f}, "
            f"{x['n_zero']} zero eigenvalues, paper Jacobian {x['paper_jacobian_max_real_eig']:.4f}"
        )


def print_d(r: dict[str, Any], log=print) -> None:
    log(f"(d) sampled-data margin: paper scenarios, {r['seconds']:g} s, RK4 substeps of at most 0.01 s")
    log(
        f"  {'mode':<16} {'dt [s]':>7} {'error at 30 s':>14} {'max, last 10 s':>15} {'max |w|, last 10 s':>19} "
        f"{'t(1 deg) [s]':>13}"
    )
    for x in r["sweep"]:
        log(
            f"  {x['mode']:<16} {x['dt']:>7.3f} {x['angle_at_30s_deg']:>14.4g} {x['max_angle_last_10s_deg']:>15.4g} "
            f"{x['max_omega_last_10s']:>19.3g} {fmt(x['time_to_1deg_s'], '.1f'):>13}"
        )
    for mode, m in r["margin"].items():
        log(
            f"  {mode}: settles within 1 deg up to dt = {fmt(m['largest_converging_dt'])} s, "
            f"fails from dt = {fmt(m['smallest_failing_dt'])} s"
        )


def print_e(r: dict[str, Any], log=print) -> None:
    log("(e) the tree assumption (as2) is necessary: twisted equilibria of graphs with one cycle")
    log(
        f"  {'graph':<11} {'gains':<9} {'eig':>3} {'edge [deg]':>10} {'residual':>9} {'max Re(lambda)':>15} "
        f"{'# Re>0':>6} {'# zero':>6} {'max Re, nonzero':>16}"
    )
    for x in r["linearisation"]:
        log(
            f"  {x['graph']:<11} {x['gains']:<9} {x['eig']:>3} {x['edge_angle_deg']:>10.4g} {x['residual']:>9.1e} "
            f"{x['max_real_eig']:>15.2e} {x['n_positive']:>6} {x['n_zero']:>6} {x['max_real_nonzero_eig']:>16.4f}"
        )
    log("  basin: random attitudes and P_i(0), rates <= 0.5 rad/s, paper gains, dt = 0.01 s")
    log(
        f"  {'graph':<11} {'starts':>6} {'twisted':>8} {'synchronised':>13} {'other':>6} "
        f"{'twisted fraction [95% Wilson]':>31}"
    )
    for b in r["basin"]:
        lo, hi = b["twisted_fraction_ci95_wilson"]
        log(
            f"  {b['graph']:<11} {b['n_starts']:>6} {b['n_twisted']:>8} {b['n_synchronised']:>13} {b['n_other']:>6} "
            f"{b['twisted_fraction']:>12.3f} [{lo:.3f}, {hi:.3f}]  at {b['twisted_edge_angle_deg']:.4g} deg "
            f"({b['horizon_s']:g} s)"
        )


def print_f(r: dict[str, Any], log=print) -> None:
    log("(f) stability map over dt and neighbour delay k: S/u = predicted stable/unstable (spectral radius of the")
    log("    linearised sampled, delayed loop), c/d = simulated converge/diverge (env + controller)")
    for mode, m in r["modes"].items():
        rho = np.asarray(m["spectral_radius"])
        conv = np.asarray(m["converged"])
        log(f"  {mode}: rows dt [s], columns k = {' '.join(f'{k:>2}' for k in r['delays'])}")
        for i, dt in enumerate(r["dts"]):
            cells = " ".join(
                ("S" if rho[i, j] < 1 else "u") + ("c" if conv[i, j] else "d") for j in range(rho.shape[1])
            )
            log(f"    {dt:6.3f}  {cells}")
        a = m["agreement"]
        log(
            f"    {a['cells_agree']}/{a['cells']} cells agree; largest boundary gap {a['max_boundary_gap_steps']} grid "
            f"step(s); within one step: {a['within_one_step']}"
        )
    if "paper_start" in r:
        log("  leaderless from the paper's initial conditions: max edge angle [deg] at 30 / 60 / 90 / 120 s")
        for x in r["paper_start"]:
            at = " / ".join(f"{v:.3g}" for v in x["error_at_deg"].values())
            log(
                f"    dt = {x['dt']:g} s, delay {x['delay_periods']:>2} periods: {at}; "
                f"max over the last 10 s {x['max_last_10s_deg']:.3g}"
            )
    if "max_degree" in r:
        log("  leaderless, trees of ten agents by maximum degree: largest stable dt predicted / simulated [s]")
        for g in r["max_degree"]:
            pairs = ", ".join(
                f"k = {k}: {fmt(p)} / {fmt(q)}"
                for k, p, q in zip(
                    g["delays"], g["largest_stable_dt_per_delay"], g["largest_converging_dt_per_delay"], strict=True
                )
            )
            log(f"    {g['graph']:<11} (max degree {g['max_degree']}): {pairs}")


def print_g(r: dict[str, Any], log=print) -> None:
    log("(g) leader-follower reproduction (se7) with Q_d away from P_i(0) = identity:")
    log(
        f"  {'Q_d angle':>9} {'at 30 s':>9} {'at 40 s':>9} {'at 60 s':>9} {'t(1 deg)':>9} {'t(desired)':>11} "
        f"{'final P~ [deg]':>15} {'final |w|':>10}"
    )
    for x in r["far_reference"]:
        log(
            f"  {x['quat_d_angle_deg']:>9.0f} {x['error_at_30s_deg']:>9.3g} {x['error_at_40s_deg']:>9.3g} "
            f"{x['error_at_60s_deg']:>9.3g} {fmt(x['time_to_1deg_s'], '.1f'):>9} "
            f"{fmt(x['time_to_desired_set_s'], '.1f'):>11} {x['final_aux_error_deg']:>15.2e} "
            f"{x['final_max_omega']:>10.2e}"
        )
    log("  Monte Carlo with gains whose W have distinct eigenvalues (1, 2, 3):")
    print_mc(r["monte_carlo_distinct"], log)


def plots(run_dir: Path, results: dict[str, Any], private: dict[str, Any]) -> None:
    """Figures of (b), (c), (d) and (f) when those studies ran."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def save(fig, name: str) -> None:
        fig.tight_layout()
        save_atomic(run_dir / name, lambda tmp: fig.savefig(tmp, dpi=110))
        plt.close(fig)

    if private.get("c"):
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for pr in private["c"]:
            ax.semilogy(pr["_t"], pr["_dist"], lw=2.0, label=f"{pr['mode']}, {pr['case']}")
            t = pr["_t"][pr["_t"] < np.log(1.0 / pr["eps"]) / pr["lambda_max"]]
            ax.semilogy(t, pr["eps"] * np.exp(pr["lambda_max"] * t), ls=(0, (2, 3)), color="k", lw=0.9)
        ax.set_ylim(1e-7, 1e2)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("distance from the equilibrium (chart norm)")
        ax.set_title("Leaving undesired equilibria (dashes: eps exp(lambda_max t))", fontsize=11)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        save(fig, "undesired_equilibria.png")
    if "d" in results:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for mode in MODES:
            rs = [r for r in results["d"]["sweep"] if r["mode"] == mode]
            ax.loglog([r["dt"] for r in rs], [r["angle_at_30s_deg"] for r in rs], "o-", label=f"{mode}, at 30 s")
            ax.loglog(
                [r["dt"] for r in rs],
                [r["max_angle_last_10s_deg"] for r in rs],
                "s--",
                label=f"{mode}, max over last 10 s",
            )
        ax.axhline(1.0, color="k", lw=0.6, ls=":")
        ax.set_xlabel("control period dt [s]")
        ax.set_ylabel("synchronisation error [deg]")
        ax.set_title("Sampled-data margin of the velocity-free controller")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3, which="both")
        save(fig, "dt_margin.png")
    if "b" in results:
        recs = results["b"]["records"]
        fig, ax = plt.subplots(figsize=(7, 4.5))
        all_t = [r["time_to_1deg_s"] for r in recs if r["synchronised"]]
        bins = np.linspace(0.0, max(all_t) if all_t else 1.0, 41)
        for mode in MODES:
            tt = [r["time_to_1deg_s"] for r in recs if r["mode"] == mode and r["synchronised"]]
            if tt:
                ax.hist(tt, bins=bins, alpha=0.6, label=f"{mode} ({len(tt)} runs)")
        ax.set_xlabel("time to 1 deg [s]")
        ax.set_ylabel("count")
        ax.set_title("Monte Carlo: random trees (3-10 agents), uniform attitudes and P(0)")
        ax.legend(fontsize=8)
        save(fig, "monte_carlo_times.png")
    if "f" in results:
        f = results["f"]
        modes = list(f["modes"])
        fig, axes = plt.subplots(1, len(modes), figsize=(6.0 * len(modes), 4.8), squeeze=False)
        for ax, mode in zip(axes[0], modes, strict=True):
            rate = np.asarray(f["modes"][mode]["predicted_rate_per_s"])
            conv = np.asarray(f["modes"][mode]["converged"])
            im = ax.imshow(rate, origin="lower", aspect="auto", cmap="RdBu_r", vmin=-0.5, vmax=0.5)
            ax.contour(rate, levels=[0.0], colors="k", linewidths=1.5)
            for i in range(conv.shape[0]):
                for j in range(conv.shape[1]):
                    ax.text(j, i, "o" if conv[i, j] else "x", ha="center", va="center", fontsize=7)
            ax.set_xticks(range(len(f["delays"])), [str(k) for k in f["delays"]])
            ax.set_yticks(range(len(f["dts"])), [f"{d:g}" for d in f["dts"]])
            ax.set_xlabel("neighbour delay k [control periods]")
            ax.set_ylabel("dt [s]")
            ax.set_title(f"{mode}", fontsize=10)
        fig.colorbar(im, ax=axes[0].tolist(), label="predicted rate ln(rho) / dt [1/s]")
        fig.suptitle(
            "Linearised sampled, delayed loop (line: rho = 1); o / x: simulated converge / diverge", fontsize=10
        )
        save_atomic(run_dir / "stability_map.png", lambda tmp: fig.savefig(tmp, dpi=110))
        plt.close(fig)
