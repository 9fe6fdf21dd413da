"""(b) Almost-global convergence, Theorem 1 item ``leaderless_ss`` and Theorem 2 item ``ittem3``: Monte Carlo.

Random trees of 3 to 10 agents, attitudes and ``P_i(0)`` uniform on SO(3), rates uniform in a ball, random
``Q_d``; both modes, with the paper's gains and (g) with gains whose ``W`` have distinct eigenvalues (the
hypothesis stated below ``eq:auxiliary``, which the paper's own gains miss). A run **synchronises** when its
synchronisation error settles below 1 deg by the rule of :mod:`train.evaluate`; it **reaches the desired
set** (``Gamma_Q`` / ``Gamma_d``: also ``omega -> 0`` and ``P~_i -> identity``) when in addition every
``P~_i`` settles below 1 deg and ``max |omega_i|`` below :data:`~train.theory.common.OMEGA_TOL`, by the same
rule. Copies are batched per tree; a group stops early only once every copy's ``V`` is below a level that
certifies (V being non-increasing, ``v3`` (29) / ``v4l`` (47)) that none of these can leave again.

The theorems are in continuous time; the env holds the torque and ``beta`` over each period ``dt``. Beside
each run's outcome the study records the spectral radius of the loop it ran, linearised at its desired
equilibrium and sampled at its ``dt`` (:func:`train.theory.stability_map.sampled_loop_radius`: at its ``Q_d``
in leader-follower mode, at the attitude agent 0 ends at leaderless). Above 1 the desired set is unstable
for the sampled loop whatever the theorem says. With ``rerun_dt``, every group with a run that missed the
desired set is run again at that smaller period (same tree, same initial conditions).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from baselines import Gains
from baselines import theory as th
from quatsync_env import Simulator, SyncConfig, graph, so3
from quatsync_env.scenarios import PAPER_INERTIA
from train import evaluate

from .common import MODES, OMEGA_TOL, aux_error_deg, controller, desired_set_times, substeps
from .stability_map import sampled_loop_radius


def certificate(config: SyncConfig, gains: Gains, angle_deg: float = 1.0) -> float:
    """A level of V below which no edge angle (nor, leader-follower, leader angle), no ``P~_i`` angle can
    reach ``angle_deg`` and no ``|omega_i|`` :data:`OMEGA_TOL`: one edge at angle a contributes at least
    ``2 k_Q lambda_min(W_rho) sin^2(a/2)`` to V (likewise ``k_P, W_gamma`` and ``k_1, W_d``), a rate w at
    least ``lambda_min(J) w^2 / 2``. Halved as a margin for the O(dt) increases of sampled V."""
    w = gains.weight_matrices(config.ref_vectors)
    s2 = np.sin(np.deg2rad(angle_deg) / 2.0) ** 2
    levels = [
        2.0 * gains.k_q * np.linalg.eigvalsh(w["rho"])[0] * s2,
        2.0 * gains.k_p * np.linalg.eigvalsh(w["gamma"])[0] * s2,
        0.5 * float(np.linalg.eigvalsh(np.asarray(config.inertia)).min()) * OMEGA_TOL**2,
    ]
    if config.leader_follower:
        levels.append(2.0 * gains.k_1 * np.linalg.eigvalsh(w["d"])[0] * s2)
    return 0.5 * min(levels)


def edges_arr(edges: Any) -> np.ndarray:
    return np.asarray(edges, dtype=np.int64).reshape(-1, 2)


def monte_carlo_group(
    mode: str,
    n_agents: int,
    tree_seed: int,
    n_ics: int,
    seed: int,
    horizon: float,
    max_rate: float,
    dt: float = 0.01,
    gains: Gains | None = None,
) -> list[dict[str, Any]]:
    """One tree, ``n_ics`` random initial conditions batched in one Simulator (paper gains by default)."""
    gains = Gains.paper(mode) if gains is None else gains
    edges = graph.random_tree_edges(n_agents, tree_seed)
    steps = int(round(horizon / dt))
    cfg = SyncConfig(
        n_agents=n_agents,
        mode=mode,
        edges=edges,
        inertia=PAPER_INERTIA,
        dt=dt,
        substeps=substeps(dt),
        init_attitude="uniform",
        init_max_rate=max_rate,
        max_steps=steps,
    )
    sim = Simulator(cfg, n_envs=n_ics)
    obs = sim.reset(seed=seed)
    ctrl = controller(cfg, gains, n_envs=n_ics)
    rng = np.random.default_rng(seed + 7919)
    ctrl.set_aux_quat(so3.random_quat(rng, (n_ics, n_agents)))  # P_i(0) uniform on SO(3)
    q0, qd0 = sim.quat.copy(), sim.quat_d.copy()
    v0 = th.lyapunov(cfg, gains, sim.quat, ctrl.aux_quat, sim.omega, sim.quat_d)
    cert = certificate(cfg, gains)
    error = np.empty((n_ics, steps + 1), dtype=np.float32)  # the synchronisation error of train.evaluate
    aux = np.empty_like(error)
    wmax = np.empty_like(error)
    error[:, 0] = evaluate.sync_error_deg(sim)
    aux[:, 0] = aux_error_deg(sim.quat, ctrl.aux_quat)
    wmax[:, 0] = np.linalg.norm(sim.omega, axis=-1).max(axis=-1)
    k = 0
    for k in range(steps):
        obs, _, _, info = sim.step(ctrl.act_batch(obs))
        error[:, k + 1] = evaluate.step_error_deg(info, cfg.leader_follower)
        aux[:, k + 1] = aux_error_deg(sim.quat, ctrl.aux_quat)
        wmax[:, k + 1] = np.linalg.norm(sim.omega, axis=-1).max(axis=-1)
        if k % 100 == 99 and not (error[:, k + 1] >= 1.0).any():
            v = th.lyapunov(cfg, gains, sim.quat, ctrl.aux_quat, sim.omega, sim.quat_d)
            if np.all(v < cert):
                break  # V below the certificate level: no angle nor rate can leave its bound again
    ran = (k + 1) * dt
    n_t = k + 2
    times = desired_set_times(error[:, :n_t], aux[:, :n_t], wmax[:, :n_t], dt * np.arange(n_t))
    e_idx = edges_arr(edges)
    # where each run's desired equilibrium is: its Q_d, or (leaderless) the attitude agent 0 ends at
    at = qd0 if cfg.leader_follower else sim.quat[:, 0]
    out = []
    for e in range(n_ics):
        synced = bool(np.isfinite(times["sync"][e]))
        desired = bool(np.isfinite(times["desired"][e]))
        rec = {
            "mode": mode,
            "n_agents": n_agents,
            "tree_seed": tree_seed,
            "edges": [list(x) for x in edges],
            "synchronised": synced,
            "time_to_1deg_s": float(times["sync"][e]) if synced else None,
            "desired_set": desired,
            "time_to_desired_set_s": float(times["desired"][e]) if desired else None,
            "simulated_s": ran,
            "final_max_edge_angle_deg": float(info["max_edge_angle_deg"][e]),
            "final_max_aux_error_deg": float(aux[e, n_t - 1]),
            "final_max_omega": float(wmax[e, n_t - 1]),
            "initial_max_edge_angle_deg": float(
                np.rad2deg(so3.relative_angle(q0[e, e_idx[:, 0]], q0[e, e_idx[:, 1]]).max())
            ),
            "V0": float(v0[e]),
            "saturation_count": int(ctrl.saturation_counts[e]),
            "dt_s": dt,
            "sampled_loop_spectral_radius": sampled_loop_radius(cfg, gains, dt, at[e]),
        }
        if cfg.leader_follower:
            rec["final_leader_angle_deg"] = float(info["leader_angle_deg"][e])
            rec["initial_leader_angle_deg"] = float(np.rad2deg(so3.relative_angle(qd0[e], q0[e, 0])))
        out.append(rec)
    return out


def _percentiles(x: list[float]) -> dict[str, float | None]:
    a = np.asarray(x, dtype=float)
    return {
        q: float(np.percentile(a, p)) if a.size else None
        for q, p in (("min", 0), ("p10", 10), ("median", 50), ("p90", 90), ("max", 100))
    }


def _group_summary(recs: list[dict[str, Any]]) -> dict[str, Any]:
    rho = [r["sampled_loop_spectral_radius"] for r in recs]
    return {
        "n": len(recs),
        "n_synchronised": int(sum(r["synchronised"] for r in recs)),
        "n_desired_set": int(sum(r["desired_set"] for r in recs)),
        "sampled_loop_spectral_radius_range": [min(rho), max(rho)],
        "n_sampled_loop_unstable": int(sum(x >= 1.0 for x in rho)),
    }


def monte_carlo(
    n_per_mode: int,
    group_size: int,
    horizon: float,
    max_rate: float,
    seed: int = 0,
    modes=MODES,
    log=print,
    sizes: tuple[int, ...] = tuple(range(3, 11)),
    gains: dict[str, Gains] | None = None,
    dt: float = 0.01,
    rerun_dt: float | None = None,
) -> dict[str, Any]:
    """``n_per_mode`` initial conditions per mode in groups of ``group_size``, one random tree per group;
    the groups' numbers of agents cycle through ``sizes`` (default 3..10). ``gains``: per mode (default the
    paper's). ``rerun_dt``: run every group with a run that missed the desired set again at this period
    (``reruns`` in the result: the group before and after, each with its sampled loop's spectral radii)."""
    rng = np.random.default_rng(seed)
    records: list[dict[str, Any]] = []
    reruns: list[dict[str, Any]] = []
    for mode in modes:
        g_mode = None if gains is None else gains[mode]
        left, g = n_per_mode, 0
        while left > 0:
            b = min(group_size, left)
            n = int(sizes[g % len(sizes)])  # every tree size in turn; the tree itself is random
            tree_seed, ic_seed = int(rng.integers(1 << 30)), int(rng.integers(1 << 30))
            t0 = time.time()
            recs = monte_carlo_group(mode, n, tree_seed, b, ic_seed, horizon, max_rate, dt=dt, gains=g_mode)
            records += recs
            ok = sum(r["synchronised"] for r in recs)
            rho = [r["sampled_loop_spectral_radius"] for r in recs]
            log(
                f"  MC {mode:<15} group {g:>2}: N = {n:>2}, {ok}/{b} synchronised, ran {recs[0]['simulated_s']:.0f} s, "
                f"sampled loop radius {min(rho):.7f}-{max(rho):.7f} ({time.time() - t0:.1f} s wall)"
            )
            if rerun_dt is not None and not all(r["desired_set"] for r in recs):
                t0 = time.time()
                again = monte_carlo_group(mode, n, tree_seed, b, ic_seed, horizon, max_rate, dt=rerun_dt, gains=g_mode)
                reruns.append(
                    {
                        "mode": mode,
                        "n_agents": n,
                        "tree_seed": tree_seed,
                        "ic_seed": ic_seed,
                        "before": {"dt_s": dt, **_group_summary(recs)},
                        "after": {"dt_s": rerun_dt, **_group_summary(again)},
                        "records_after": again,
                    }
                )
                s = reruns[-1]["after"]
                log(
                    f"    again at dt = {rerun_dt:g} s: {s['n_desired_set']}/{b} reach the desired set, sampled loop "
                    f"radius {s['sampled_loop_spectral_radius_range'][0]:.7f}-"
                    f"{s['sampled_loop_spectral_radius_range'][1]:.7f} ({time.time() - t0:.1f} s wall)"
                )
            left -= b
            g += 1
    summary: dict[str, Any] = {"horizon_s": horizon, "max_rate_rad_s": max_rate, "dt_s": dt, "modes": {}}
    for mode in modes:
        rs = [r for r in records if r["mode"] == mode]
        stable = [r for r in rs if r["sampled_loop_spectral_radius"] < 1.0]
        unstable = [r for r in rs if r["sampled_loop_spectral_radius"] >= 1.0]
        summary["modes"][mode] = {
            "gains": (Gains.paper(mode) if gains is None else gains[mode]).to_dict(),
            "n": len(rs),
            "n_synchronised": int(sum(r["synchronised"] for r in rs)),
            "fraction": float(np.mean([r["synchronised"] for r in rs])),
            "n_desired_set": int(sum(r["desired_set"] for r in rs)),
            "time_to_1deg_s": _percentiles([r["time_to_1deg_s"] for r in rs if r["synchronised"]]),
            "time_to_desired_set_s": _percentiles([r["time_to_desired_set_s"] for r in rs if r["desired_set"]]),
            "saturation_count": int(sum(r["saturation_count"] for r in rs)),
            "n_agents_range": [min(r["n_agents"] for r in rs), max(r["n_agents"] for r in rs)],
            "median_time_to_1deg_by_n_agents_s": {
                str(n): float(np.median([r["time_to_1deg_s"] for r in rs if r["n_agents"] == n and r["synchronised"]]))
                for n in sorted({r["n_agents"] for r in rs if r["synchronised"]})
            },
            # the outcome beside the sampled loop's stability: [runs reaching the desired set, runs]
            "desired_set_if_sampled_loop_stable": [int(sum(r["desired_set"] for r in stable)), len(stable)],
            "desired_set_if_sampled_loop_unstable": [int(sum(r["desired_set"] for r in unstable)), len(unstable)],
            "sampled_loop_spectral_radius_max": float(max(r["sampled_loop_spectral_radius"] for r in rs)),
        }
    return {"summary": summary, "records": records, "reruns": reruns}
