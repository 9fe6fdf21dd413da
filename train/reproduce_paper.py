"""Reproduce Section VII of the paper: both ten-agent scenarios under the velocity-free controller.

Runs ``paper_leaderless`` (``eq:distributed_torque2``) and ``paper_leader_follower`` (``lt``) through the
environment (the batched ``Simulator``, or the PettingZoo ``parallel_env`` with ``--frontend
parallel_env``) with the controller in the loop at ``dt = 0.01 s``, and writes to a new run folder
``runs/<name>__<time>/``:

- ``fig2_leaderless.png``: ``|q_i|`` of each body (the paper's caption), each body's attitude error to
  agent 1 (``agent_0``) and ``|omega_i|`` against time (the paper's Fig. 2);
- ``fig3_leader_follower.png``: ``|omega_i|`` and each body's attitude error to ``Q_d`` (Fig. 3);
- ``summary.json``: final max edge and leader angles, time to 1 deg, peak torque, saturation count;
- ``trajectories.npz``: time, quaternions, rates, torques of both runs.

Our choices, not the paper's (it omits them): the tree ``1-2, 1-3, 2-4, 2-5, 3-6, 3-7, 4-8, 5-9, 6-10``
and ``Q_d = identity``. Usage: ``python -m train.reproduce_paper [--duration 40] [--out runs]``.
"""

from __future__ import annotations

import argparse
import json
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from baselines import RepeatedEigenvalueWarning, VelocityFreeController
from quatsync_env import Simulator, SyncConfig, parallel_env, so3
from quatsync_env.rewards import angles_to_reference, edge_angles
from quatsync_env.scenarios import make_scenario
from train import cli
from train.atomic import save_atomic, write_atomic
from train.common import fresh_dir, substeps_for


def make_run_dir(out: str | os.PathLike, name: str) -> Path:
    """A new folder ``<out>/<name>__<UTC time>`` (suffix ``_2``, ``_3``... if taken); never reuses one."""
    return fresh_dir(out, name)


def settle_time(t: np.ndarray, err: np.ndarray, threshold: float) -> float | None:
    """:func:`train.evaluate.settle_time` of one series (None instead of inf when it never settles)."""
    from train.evaluate import settle_time as settle

    out = float(settle(np.asarray(err)[None], t, threshold)[0])
    return out if np.isfinite(out) else None


def run_scenario(config: SyncConfig, duration: float, frontend: str = "simulator") -> dict[str, Any]:
    """Run one scenario with the velocity-free controller; returns the recorded trajectory.

    Returns a dict of arrays: ``t`` (T+1,) [s], ``quat`` (T+1, N, 4), ``omega`` (T+1, N, 3),
    ``torque`` (T, N, 3) [N m] (the controller's, before any clipping), ``quat_d`` (4,), and
    ``saturation_count``.
    """
    steps = int(round(duration / config.dt))
    config = config.replace(max_steps=max(steps, 1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RepeatedEigenvalueWarning)  # the paper's gains: eigenvalues 2, 2, 4
        ctrl = VelocityFreeController(config)
    ctrl.reset()
    quat, omega, torque = [], [], []
    if frontend == "simulator":
        sim = Simulator(config)
        obs = sim.reset()
        for _ in range(steps):
            quat.append(sim.quat[0].copy())
            omega.append(sim.omega[0].copy())
            obs, _, _, _ = sim.step(ctrl.act_batch(obs))
            torque.append(ctrl.last_torque[0].copy())
    elif frontend == "parallel_env":
        env = parallel_env(config)
        sim = env.sim
        obs_d, _ = env.reset()
        for _ in range(steps):
            quat.append(sim.quat[0].copy())
            omega.append(sim.omega[0].copy())
            obs_d, _, _, _, _ = env.step(ctrl(obs_d))
            torque.append(ctrl.last_torque[0].copy())
    else:
        raise ValueError(f"frontend must be 'simulator' or 'parallel_env', got {frontend!r}")
    quat.append(sim.quat[0].copy())
    omega.append(sim.omega[0].copy())
    return {
        "t": np.arange(steps + 1) * config.dt,
        "quat": np.array(quat),
        "omega": np.array(omega),
        "torque": np.array(torque),
        "quat_d": sim.quat_d[0].copy(),
        "saturation_count": ctrl.saturation_count,
        "gains": ctrl.gains.to_dict(),
    }


def summarise(config: SyncConfig, run: dict[str, Any], checkpoints: tuple[float, ...]) -> dict[str, Any]:
    """Numbers of one run: angles [deg] at the end and at checkpoints, time to 1 deg, peak torque."""
    g = config.graph_obj
    t = run["t"]
    edge = np.rad2deg(edge_angles(run["quat"], g.src, g.dst)).max(axis=-1)
    w = np.linalg.norm(run["omega"], axis=-1).max(axis=-1)
    out: dict[str, Any] = {
        "duration_s": float(t[-1]),
        "dt_s": config.dt,
        "rk4_substeps": config.substeps,
        "final_max_edge_angle_deg": float(edge[-1]),
        "final_max_omega_rad_s": float(w[-1]),
        "time_to_1deg_edges_s": settle_time(t, edge, 1.0),
        "peak_torque_norm_Nm": float(np.linalg.norm(run["torque"], axis=-1).max()),
        "peak_torque_component_Nm": float(np.abs(run["torque"]).max()),
        "max_torque_Nm": config.max_torque,
        "saturation_count": int(run["saturation_count"]),
        "gains": run["gains"],
    }
    sync = edge
    if config.leader_follower:
        ref = np.rad2deg(angles_to_reference(run["quat"], run["quat_d"]))
        out["final_leader_angle_deg"] = float(ref[-1, 0])
        out["final_max_angle_to_ref_deg"] = float(ref[-1].max())
        out["time_to_1deg_ref_s"] = settle_time(t, ref.max(axis=-1), 1.0)
        out["quat_d"] = run["quat_d"].tolist()
        sync = ref.max(axis=-1)
    cps = {}
    for c in checkpoints:
        k = int(round(c / config.dt))
        if k < len(t):
            entry = {"max_edge_angle_deg": float(edge[k]), "max_omega_rad_s": float(w[k])}
            if config.leader_follower:
                entry["max_angle_to_ref_deg"] = float(sync[k])
                entry["leader_angle_deg"] = float(ref[k, 0])
            cps[f"{c:g}s"] = entry
    out["at"] = cps
    return out


def plot_leaderless(config: SyncConfig, run: dict[str, Any], path: Path) -> None:
    """Fig. 2 equivalent: ``|q_i|``, attitude error to agent 1 and ``|omega_i|`` against time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, quat = run["t"], run["quat"]
    n = config.n_agents
    q_norm = np.linalg.norm(np.where(quat[..., 3:] < 0, -quat, quat)[..., :3], axis=-1)
    rel = np.rad2deg(so3.relative_angle(quat, quat[:, :1]))
    w = np.linalg.norm(run["omega"], axis=-1)
    fig, ax = plt.subplots(3, 1, figsize=(7.5, 8.5), sharex=True)
    colours = plt.cm.tab10(np.arange(n) % 10)
    for i in range(n):
        ax[0].plot(t, q_norm[:, i], color=colours[i], lw=1.2, label=f"{i + 1}")
        if i > 0:
            ax[1].semilogy(t, np.maximum(rel[:, i], 1e-6), color=colours[i], lw=1.2)
        ax[2].plot(t, w[:, i], color=colours[i], lw=1.2)
    ax[0].set_ylabel(r"$\|q_i\|$ (absolute)")
    ax[0].set_title(f"Leaderless velocity-free controller, eqs. (16)-(17): Section VII, dt = {config.dt:g} s")
    ax[0].legend(ncol=10, fontsize=7, loc="upper right", title="agent (paper numbering)", title_fontsize=7)
    ax[1].set_ylabel("angle of $Q_i \\odot Q_1^{-1}$ [deg]")
    ax[1].axhline(1.0, color="k", lw=0.6, ls=":")
    ax[2].set_ylabel(r"$\|\omega_i\|$ [rad/s]")
    ax[2].set_xlabel("t [s]")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    save_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110))
    plt.close(fig)


def plot_leader_follower(config: SyncConfig, run: dict[str, Any], path: Path) -> None:
    """Fig. 3 equivalent: ``|omega_i|`` and each body's attitude error to ``Q_d`` against time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = run["t"]
    n = config.n_agents
    ref = np.rad2deg(angles_to_reference(run["quat"], run["quat_d"]))
    w = np.linalg.norm(run["omega"], axis=-1)
    fig, ax = plt.subplots(3, 1, figsize=(7.5, 8.5), sharex=True)
    colours = plt.cm.tab10(np.arange(n) % 10)
    for i in range(n):
        lab = f"{i + 1}" + (" (leader)" if i == 0 else "")
        ax[0].plot(t, w[:, i], color=colours[i], lw=1.2, label=lab)
        ax[1].plot(t, ref[:, i], color=colours[i], lw=1.2)
        ax[2].semilogy(t, np.maximum(ref[:, i], 1e-6), color=colours[i], lw=1.2)
    ax[0].set_ylabel(r"$\|\omega_i\|$ [rad/s]")
    ax[0].set_title("Leader-follower velocity-free controller, eq. (40): Section VII, $Q_d$ = identity")
    ax[0].legend(ncol=5, fontsize=7, loc="upper right", title="agent (paper numbering)", title_fontsize=7)
    ax[1].set_ylabel("angle of $Q_d \\odot Q_i^{-1}$ [deg]")
    ax[2].set_ylabel("same, log scale [deg]")
    ax[2].axhline(1.0, color="k", lw=0.6, ls=":")
    ax[2].set_xlabel("t [s]")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    save_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110))
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = cli.parser(__name__, __doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=40.0, help="simulated time per scenario [s] (default 40)")
    p.add_argument("--dt", type=float, default=0.01, help="control period [s] (default 0.01, the env's)")
    p.add_argument(
        "--frontend",
        choices=("simulator", "parallel_env"),
        default="simulator",
        help="run through the batched Simulator (float64) or the PettingZoo parallel_env (dict form)",
    )
    p.add_argument("--out", default="runs", help="parent folder of the run folder (default runs/)")
    p.add_argument("--name", default="reproduce_paper", help="run folder prefix")
    p.add_argument("--plots", action=argparse.BooleanOptionalAction, default=True, help="write the PNG figures")
    args = cli.parse(p, argv)
    if not args.duration > 0 or not args.dt > 0:
        raise ValueError(f"--duration and --dt must be positive, got {args.duration}, {args.dt}")
    run_dir = make_run_dir(args.out, args.name)
    substeps = substeps_for(args.dt)  # RK4 substeps of at most 0.01 s
    summary: dict[str, Any] = {
        "choices_not_in_paper": {
            "graph": "tree 1-2, 1-3, 2-4, 2-5, 3-6, 3-7, 4-8, 5-9, 6-10 (1-based; agent 1 = agent_0 = leader)",
            "quat_d": "identity",
        },
        "frontend": args.frontend,
    }
    arrays: dict[str, np.ndarray] = {}
    for key, scen, cps in (
        ("leaderless", "paper_leaderless", (10.0, 20.0, 30.0, 40.0)),
        ("leader_follower", "paper_leader_follower", (10.0, 20.0, 30.0, 40.0)),
    ):
        cfg = make_scenario(scen, dt=args.dt, substeps=substeps)
        run = run_scenario(cfg, args.duration, args.frontend)
        summary[key] = summarise(cfg, run, cps)
        summary[key]["edges"] = [list(e) for e in cfg.edges]
        for name in ("t", "quat", "omega", "torque"):
            arrays[f"{key}_{name}"] = run[name]
        if args.plots:
            if key == "leaderless":
                plot_leaderless(cfg, run, run_dir / "fig2_leaderless.png")
            else:
                plot_leader_follower(cfg, run, run_dir / "fig3_leader_follower.png")
    save_atomic(run_dir / "trajectories.npz", lambda tmp: np.savez_compressed(tmp, **arrays))
    write_atomic(run_dir / "summary.json", lambda f: json.dump(summary, f, indent=2))
    ll, lf = summary["leaderless"], summary["leader_follower"]
    print(
        f"{'scenario':<16} {'t_end':>6} {'max edge [deg]':>15} {'to Q_d [deg]':>13} {'t(1 deg) [s]':>13} "
        f"{'peak |tau| [N m]':>17} {'saturated':>10}"
    )
    for name, s in (("leaderless", ll), ("leader_follower", lf)):
        t1 = s.get("time_to_1deg_ref_s", s["time_to_1deg_edges_s"])
        ref = s.get("final_max_angle_to_ref_deg")
        print(
            f"{name:<16} {s['duration_s']:>6.1f} {s['final_max_edge_angle_deg']:>15.4f} "
            f"{'-' if ref is None else f'{ref:.4f}':>13} {'never' if t1 is None else f'{t1:.2f}':>13} "
            f"{s['peak_torque_norm_Nm']:>17.3f} {s['saturation_count']:>10d}"
        )
    print(f"results written to {run_dir}")
    return summary


if __name__ == "__main__":
    cli.run(main)
