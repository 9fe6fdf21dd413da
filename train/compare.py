"""Compare policies on one seeded set of initial conditions. ``python -m train.compare --help``.

Policies: the paper's velocity-free controller (eqs. 16/30, ``baselines.VelocityFreeController``),
zero torque, the rate-feedback reference **with rate gyros** (evaluated on an
``include_angular_velocity=True`` copy of the scenario, same initial conditions: it sees more than
the others, so it is labelled as a reference, not a competitor), and any saved models (run
folders of :mod:`train.ppo` / :mod:`train.sac`, evaluated with the frame stack and VecNormalize
statistics they were trained with).

All episodes of a policy run as B copies of one ``Simulator`` reset with the same seed, so every
policy sees the same B initial conditions. Metrics per policy (mean and std over the episodes):

- ``return``: sum over the episode of the agents' mean reward ``-dt * cost`` (per-agent return;
  the same quantity EvalCallback logs during training, since every slot is one agent);
- ``score``: ``(R - R_zero) / (R_baseline - R_zero)`` on the mean returns (baseline 1, zero 0);
- ``final_max_edge_deg``: the largest relative attitude angle over the graph's edges at the end;
- ``time_to_1deg_s``: first time after which the max edge angle stays below 1 deg (episodes that
  never settle are counted in ``reached_1deg``, and excluded from the mean);
- ``effort``: ``(1/N) sum_i int |tau_i|^2 dt`` [N^2 m^2 s];
- ``saturation``: fraction of torque components at the action bound (|a| = 1).

Writes ``results.md``, ``results.csv``, ``results.json``, ``learning_curves.png`` and
``trajectories.png`` to a new results folder (never overwrites).
"""

from __future__ import annotations

import csv
import json
import sys
import time
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from quatsync_env.config import SyncConfig
from quatsync_env.core import Simulator

from . import common
from .atomic import save_atomic, write_atomic

BASELINE = "velocity-free baseline (paper)"
ZERO = "zero torque"
RATE = "rate feedback (REFERENCE, measures omega)"


@dataclass
class Args:
    scenario: str = field(default="default", metadata={"help": "scenario name (quatsync_env.scenarios)"})
    override: list[str] = field(default_factory=list, metadata={"help": "SyncConfig overrides key=value (JSON)"})
    models: list[str] = field(default_factory=list, metadata={"help": "run folders of trained models"})
    which: str = field(default="best", metadata={"help": "model of each run folder: best or final"})
    episodes: int = field(default=20, metadata={"help": "episodes (initial conditions) per policy"})
    seed: int = field(default=12345, metadata={"help": "seed of the initial conditions (copy b: seed + b)"})
    include_rate_reference: bool = field(default=True, metadata={"help": "evaluate the rate-feedback reference"})
    out_dir: str | None = field(default=None, metadata={"help": "results folder (must not exist)"})
    out_root: str = field(default="results", metadata={"help": "parent of auto-named results folders"})
    curve_episodes: int = field(default=8, metadata={"help": "episodes for the baseline level in learning curves"})
    plots: bool = field(default=True, metadata={"help": "write the PNG plots"})


# ----------------------------------------------------------------------------------------------
def settling_time(series: NDArray, t: NDArray, threshold: float) -> NDArray:
    """First sample time after which ``series`` (B, T) stays at or below ``threshold`` (``t`` (T,) are the
    sample times): ``t[0]`` if no sample is above, ``inf`` if the last sample is still above."""
    above = np.asarray(series) > threshold
    T = above.shape[1]
    any_above = above.any(axis=1)
    last_above = np.where(any_above, T - 1 - np.argmax(above[:, ::-1], axis=1), -1)
    out = np.where(last_above < 0, t[0], t[np.minimum(last_above + 1, T - 1)]).astype(float)
    out[last_above >= T - 1] = np.inf
    return out


def rollout(policy: Any, config: SyncConfig, episodes: int, seed: int) -> dict[str, NDArray]:
    """Run ``episodes`` copies for the full horizon under ``policy.act_batch`` (B, N, d) -> (B, N, 3).

    Returns per-episode arrays: ``return`` (B,), ``effort`` (B,), ``saturation`` (B,),
    ``final_max_edge_deg`` (B,), ``time_to_1deg_s`` (B,) (inf if never), and the time series
    ``max_edge_deg`` (B, T) and ``t`` (T,) [s].
    """
    sim = Simulator(config, n_envs=episodes)
    obs = sim.reset(seed=seed)
    policy.reset()
    T, N, dt = config.horizon, config.n_agents, config.dt
    ret = np.zeros(episodes)
    effort = np.zeros(episodes)
    sat = np.zeros(episodes)
    edge = np.zeros((episodes, T))
    ref = np.zeros((episodes, T)) if config.leader_follower else None
    for k in range(T):
        act = np.asarray(policy.act_batch(obs), dtype=np.float64)
        sat += (np.abs(act) >= 1.0 - 1e-9).sum(axis=(1, 2))
        tau = config.max_torque * np.clip(act, -1.0, 1.0)
        effort += dt * (tau * tau).sum(axis=(1, 2)) / N
        obs, r, _trunc, info = sim.step(act)
        ret += r.mean(axis=-1)
        edge[:, k] = info["max_edge_angle_deg"]
        if ref is not None:
            ref[:, k] = info["max_angle_to_ref_deg"]
    t = dt * np.arange(1, T + 1)
    t1 = settling_time(edge, t, 1.0)
    out = {
        "return": ret,
        "effort": effort,
        "saturation": sat / (T * N * 3),
        "final_max_edge_deg": edge[:, -1],
        "time_to_1deg_s": t1,
        "max_edge_deg": edge,
        "t": t,
    }
    if ref is not None:
        out["final_max_angle_to_ref_deg"] = ref[:, -1]
    return out


def summarize(results: dict[str, dict[str, NDArray]]) -> list[dict[str, Any]]:
    """Per-policy rows with the normalised score ``(R - R_zero) / (R_baseline - R_zero)``."""
    if BASELINE not in results or ZERO not in results:
        raise ValueError("summarize needs the baseline and zero-torque results")
    r_base = float(results[BASELINE]["return"].mean())
    r_zero = float(results[ZERO]["return"].mean())
    if r_base == r_zero:
        raise ValueError(f"baseline and zero torque have the same mean return {r_base}: the score is undefined")
    rows = []
    for name, res in results.items():
        r = res["return"]
        t1 = res["time_to_1deg_s"]
        finite = np.isfinite(t1)
        row = {
            "policy": name,
            "episodes": int(r.size),
            "return_mean": float(r.mean()),
            "return_std": float(r.std()),
            "score": (float(r.mean()) - r_zero) / (r_base - r_zero),
            "final_max_edge_deg": float(res["final_max_edge_deg"].mean()),
            "time_to_1deg_s": float(t1[finite].mean()) if finite.any() else float("inf"),
            "reached_1deg": f"{int(finite.sum())}/{r.size}",
            "effort": float(res["effort"].mean()),
            "saturation": float(res["saturation"].mean()),
        }
        if "final_max_angle_to_ref_deg" in res:
            row["final_max_angle_to_ref_deg"] = float(res["final_max_angle_to_ref_deg"].mean())
        rows.append(row)
    return rows


COLUMNS = [
    ("policy", "policy", "{}"),
    ("return_mean", "return (mean)", "{:.3f}"),
    ("return_std", "return (std)", "{:.3f}"),
    ("score", "score", "{:.3f}"),
    ("final_max_edge_deg", "final max edge [deg]", "{:.3g}"),
    ("time_to_1deg_s", "time to 1 deg [s]", "{:.2f}"),
    ("reached_1deg", "reached 1 deg", "{}"),
    ("effort", "effort [N^2 m^2 s]", "{:.4g}"),
    ("saturation", "saturation", "{:.3f}"),
]


def markdown_table(rows: list[dict[str, Any]]) -> str:
    cols = list(COLUMNS)
    if any("final_max_angle_to_ref_deg" in r for r in rows):
        cols.insert(5, ("final_max_angle_to_ref_deg", "final max angle to Q_d [deg]", "{:.3g}"))
    lines = ["| " + " | ".join(c[1] for c in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(c[2].format(r.get(c[0], float("nan"))) for c in cols) + " |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
def _baseline_policies(config: SyncConfig, episodes: int):
    from baselines import VelocityFreeController, ZeroTorquePolicy

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the paper's repeated-eigenvalue warning, reported elsewhere
        return {
            BASELINE: (VelocityFreeController(config, n_envs=episodes), config),
            ZERO: (ZeroTorquePolicy(config, n_envs=episodes), config),
        }


def evaluate_all(args: Args, config: SyncConfig) -> tuple[dict[str, dict[str, NDArray]], dict[str, str]]:
    from .common import LoadedPolicy

    notes: dict[str, str] = {}
    policies = _baseline_policies(config, args.episodes)
    if args.include_rate_reference:
        from baselines import RateFeedbackController

        rate_cfg = config.replace(include_angular_velocity=True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            policies[RATE] = (RateFeedbackController(rate_cfg, n_envs=args.episodes), rate_cfg)
        notes[RATE] = "observes omega_i (include_angular_velocity=True copy, same initial conditions)"
    for path in args.models:
        pol = LoadedPolicy(path, which=args.which, n_envs=args.episodes, n_agents=config.n_agents)
        if pol.config.include_angular_velocity != config.include_angular_velocity:
            raise ValueError(
                f"model {path!r} was trained with include_angular_velocity={pol.config.include_angular_velocity}, "
                f"the comparison scenario has {config.include_angular_velocity}"
            )
        sim_dim = Simulator(config, 1).obs_dim
        if pol.obs_dim != sim_dim:
            raise ValueError(
                f"model {path!r} takes per-agent observations of size {pol.obs_dim}, the comparison scenario "
                f"gives {sim_dim} (different max degree or number of reference vectors)"
            )
        name = f"{Path(path).name} [{pol.model_path.stem}]"
        policies[name] = (pol, config)
        notes[name] = (
            f"{pol.algo}, frame_diff={pol.frame_diff}, frame_stack={pol.frame_stack}, recurrent={pol.recurrent}, "
            f"action_scale={pol.action_scale}, model {pol.model_path}"
        )
    results = {}
    for name, (pol, cfg) in policies.items():
        t0 = time.time()
        results[name] = rollout(pol, cfg, args.episodes, args.seed)
        print(f"  evaluated {name}: {args.episodes} episodes in {time.time() - t0:.1f} s", flush=True)
    return results, notes


def learning_curves(run_dirs: list[str], n_episodes: int) -> list[dict[str, Any]]:
    """Eval curves of run folders (``eval/evaluations.npz``) and the baseline / zero-torque levels on
    each run's evaluation scenario (per-agent episode return, the unit of the curves)."""
    curves = []
    for d in run_dirs:
        meta = common.read_config_json(d)
        path = Path(d) / "eval" / "evaluations.npz"
        if not path.is_file():
            continue
        try:
            with np.load(path) as npz:
                data = {k: npz[k] for k in ("timesteps", "results")}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
            warnings.warn(f"skipping unreadable {str(path)!r} ({type(e).__name__}: {e})", stacklevel=2)
            continue
        cfg = SyncConfig.from_dict(meta.get("eval_sync_config") or meta["sync_config"])
        levels = {}
        for name, (pol, c) in _baseline_policies(cfg, n_episodes).items():
            levels[name] = float(rollout(pol, c, n_episodes, seed=777)["return"].mean())
        curves.append(
            {
                "run": Path(d).name,
                "timesteps": data["timesteps"].tolist(),
                "mean": data["results"].mean(axis=1).tolist(),
                "std": data["results"].std(axis=1).tolist(),
                "min": data["results"].min(axis=1).tolist(),
                "max": data["results"].max(axis=1).tolist(),
                "levels": levels,
            }
        )
    return curves


def plot_learning_curves(curves: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for k, c in enumerate(curves):
        col = f"C{k}"
        ts, m = np.array(c["timesteps"]), np.array(c["mean"])
        ax.plot(ts, m, "o-", color=col, label=f"{c['run']} (mean; band: min-max over agents x episodes)")
        ax.fill_between(ts, c["min"], c["max"], color=col, alpha=0.2)
        ax.axhline(c["levels"][BASELINE], color=col, ls="--", lw=1, label=f"{BASELINE}, on this run's eval scenario")
        ax.axhline(c["levels"][ZERO], color=col, ls=":", lw=1, label=f"{ZERO}, on this run's eval scenario")
    if not curves:
        ax.text(0.5, 0.5, "no evaluations in the given run folders", ha="center", transform=ax.transAxes)
    ax.set_xlabel("agent-steps")
    ax.set_ylabel("per-agent episode return (eval)")
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_title("Learning curves (periodic deterministic evaluation)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110), overwrite=False)
    plt.close(fig)


def plot_trajectories(results: dict[str, dict[str, NDArray]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for k, (name, res) in enumerate(results.items()):
        ax.semilogy(res["t"], np.maximum(res["max_edge_deg"][0], 1e-4), color=f"C{k}", label=name)
    ax.axhline(1.0, color="0.5", ls=":", lw=1)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("max edge angle [deg] (floored at 1e-4)")
    ax.set_title("Episode 0 (same initial condition for every policy)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110), overwrite=False)
    plt.close(fig)


def write_outputs(out: Path, args: Args, config: SyncConfig, rows, notes, curves) -> None:
    table = markdown_table(rows)

    def md(fh) -> None:
        fh.write(f"# Comparison on scenario `{args.scenario}` {' '.join(args.override)}\n\n")
        fh.write(
            f"{args.episodes} episodes of {config.horizon} control periods ({config.horizon * config.dt:g} s), "
            f"initial conditions seeded {args.seed} (copy b: {args.seed} + b), identical for every policy.\n\n"
        )
        fh.write(table + "\n\n")
        fh.write(
            "score = (R - R_zero) / (R_baseline - R_zero) on mean returns. Zero torque's return is far below the "
            "others', so scores of good policies crowd near 1: compare their returns and times to 1 deg too.\n\n"
        )
        for k, v in notes.items():
            fh.write(f"- {k}: {v}\n")

    def csv_(fh) -> None:
        keys = sorted(
            {k for r in rows for k in r},
            key=lambda k: [c[0] for c in COLUMNS].index(k) if k in [c[0] for c in COLUMNS] else 99,
        )
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)

    def json_(fh) -> None:
        json.dump(
            {
                "args": {k: getattr(args, k) for k in args.__dataclass_fields__},
                "sync_config": config.to_dict(),
                "rows": rows,
                "notes": notes,
                "learning_curves": curves,
            },
            fh,
            indent=2,
        )

    # each file appears complete or not at all (train/atomic.py); existing ones are never overwritten
    write_atomic(out / "results.md", md, overwrite=False)
    write_atomic(out / "results.csv", csv_, overwrite=False, newline="")
    write_atomic(out / "results.json", json_, overwrite=False)


def main(argv: list[str] | None = None) -> Path:
    args = common.parse_args(Args, argv, __doc__.splitlines()[0])
    if args.episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {args.episodes}")
    config = common.make_config(args.scenario, args.override)
    if args.out_dir is not None and Path(args.out_dir).exists():
        raise FileExistsError(f"results folder {args.out_dir!r} already exists; refusing to overwrite it")
    results, notes = evaluate_all(args, config)
    out = common.new_results_dir(args.out_root, args.out_dir)
    rows = summarize(results)
    curves = learning_curves(args.models, args.curve_episodes) if args.models else []
    write_outputs(out, args, config, rows, notes, curves)
    if args.plots:
        plot_learning_curves(curves, out / "learning_curves.png")
        plot_trajectories(results, out / "trajectories.png")
    print(markdown_table(rows))
    print(f"results written to {out}/ (results.md, results.csv, results.json, learning_curves.png, trajectories.png)")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
