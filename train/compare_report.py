"""The report of :mod:`train.compare`: the ranked Markdown table, the plots and the result files.

``write_outputs`` writes ``results.md``, ``results.csv`` and ``results.json``; ``plot_trajectories``,
``plot_success`` and ``plot_learning_curves`` the figures; each file appears complete or not at all and
an existing one is never overwritten (:mod:`train.atomic`).
"""

from __future__ import annotations

import csv
import json
import os
import platform
import re
import subprocess
import sys
import textwrap
import warnings
import zipfile
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import evaluate as ev
from .atomic import save_atomic, write_atomic

_REPO = Path(__file__).resolve().parents[1]


def _ci(row: dict[str, Any], key: str, fmt: str) -> str:
    lo, hi = row[key + "_ci"]
    return f"{fmt.format(row[key])} [{fmt.format(lo)}, {fmt.format(hi)}]"


def _pct(row: dict[str, Any], key: str) -> str:
    lo, hi = row[key + "_ci"]
    return f"{100 * row[key]:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def _policy_only(fn: Any) -> Any:
    """A cell of a policy's metric; ``-`` in the plant-limit row (a bound on the time, not a policy)."""
    return lambda r: "-" if r.get("kind") == "bound" else fn(r)


COLUMNS: list[tuple[str, Any]] = [
    ("rank", lambda r: str(r["rank"])),
    ("policy", lambda r: r["policy"]),
    ("seeds", _policy_only(lambda r: str(r["seeds"]))),
    ("success 1 deg [95% CI]", _policy_only(lambda r: _pct(r, "success_1deg"))),
    ("success 0.1 deg [95% CI]", _policy_only(lambda r: _pct(r, "success_0.1deg"))),
    ("median time to 1 deg [s]", lambda r: _ci(r, "median_time_to_1deg_s", "{:.2f}")),
    ("median time to 0.1 deg [s]", lambda r: f"{r['median_time_to_0.1deg_s']:.2f}"),
    ("steady error IQM [deg]", _policy_only(lambda r: _ci(r, "iqm_steady_error_deg", "{:.2g}"))),
    ("median steady error [deg]", _policy_only(lambda r: f"{r['median_steady_error_deg']:.2g}")),
    ("return", _policy_only(lambda r: f"{r['mean_return']:.3f}")),
    ("score", _policy_only(lambda r: f"{r['score']:.3f}")),
    ("effort", _policy_only(lambda r: f"{r['mean_effort']:.3g}")),
    ("saturation", _policy_only(lambda r: f"{r['mean_saturation']:.3f}")),
]


def markdown_table(rows: list[dict[str, Any]]) -> str:
    lines = ["| " + " | ".join(c[0] for c in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        lines.append("| " + " | ".join(c[1](r) for c in COLUMNS) + " |")
    return "\n".join(lines)


CONVENTION = (
    "Ranked by success at 1 deg, then success at 0.1 deg, then median time to 1 deg, then median time to 0.1 deg, "
    "then return. Success at a threshold theta: the desired set of the paper (synchronisation error, i.e. max edge "
    "angle and in leader-follower mode max angle to Q_d, below theta; every body rate below theta per second, "
    "relative to the reference's rate) holds over the final 5 s of the episode up to 5% of its samples; time to "
    "theta: the first time in the set from which no more than that allowance of samples lies outside it (inf if "
    "never; the median is inf when half the episodes or more never settle). Steady error: the 95th percentile of the "
    "synchronisation error over the final 5 s. Intervals: 95% stratified bootstrap (rliable) over the pooled "
    "episodes (training seeds x initial conditions). Tuned rows: gains from python -m train.tune_gains on training "
    "initial conditions. Plant limit: a per-episode lower bound on the time from the torque box, inertias and "
    "initial state (baselines/plant_limit.py), its interval column the 2.5-97.5% range over episodes. Return: the "
    "paper's quadratic reward (per-agent episode return); score = (R - R_zero) / (R_paper - R_zero), kept as a "
    "column only: a policy that never synchronises can score above 1."
)


SHORT: dict[str, str] = {
    "plant limit (lower bound on the time, not a policy)": "plant limit",
    "velocity-free slew law (saturation-aware), tuned": "slew, tuned",
    "velocity-free slew law (saturation-aware) (untuned)": "slew",
    "velocity-free slew law + disturbance observer, tuned": "slew + observer, tuned",
    "velocity-free slew law + disturbance observer": "slew + observer",
    "velocity-free slew law + rate feed-forward, tuned": "slew + feed-forward, tuned",
    "velocity-free slew law + rate feed-forward": "slew + feed-forward",
    "velocity-free by differentiation (raw), tuned": "diff. raw, tuned",
    "velocity-free by differentiation (raw)": "diff. raw",
    "velocity-free by differentiation (low-pass), tuned": "diff. low-pass, tuned",
    "velocity-free by differentiation (low-pass)": "diff. low-pass",
    "rate feedback (REFERENCE: measures omega), tuned": "rate ref., tuned",
    "rate feedback (REFERENCE: measures omega)": "rate ref.",
    "velocity-free, paper (eqs. 16/40), tuned": "paper, tuned",
    "velocity-free, paper (eqs. 16/40)": "paper",
    "independent regulation (reads no neighbour), tuned": "regulation (no graph), tuned",
    "independent regulation (reads no neighbour) (untuned)": "regulation (no graph)",
    "zero torque (floor)": "zero torque",
}
"""The short name of each analytic row (plots and the README's summary table)."""


def short_labels(policies: list[str]) -> dict[str, str]:
    """A short, distinct name for each row label: :data:`SHORT` for the analytic rows, ``learned 1``,
    ``learned 2``, ... (in the order given) for the rest, whose recipes the figures list in a legend."""
    out: dict[str, str] = {}
    for name in policies:
        if name not in out:
            out[name] = SHORT.get(name) or f"learned {sum(1 for v in out.values() if v.startswith('learned ')) + 1}"
    return out


def _recipe_legend(fig: Any, labels: dict[str, str]) -> float:
    """Write ``learned k: <its table label>`` under the axes of ``fig``; returns the height it takes [in]."""
    learned = [(short, name) for name, short in labels.items() if short.startswith("learned ")]
    if not learned:
        return 0.0
    width = max(40, int(16 * fig.get_figwidth()) - 4)  # monospace 7 pt: about 17 characters per inch
    lines = [textwrap.fill(f"{short}: {name}", width, subsequent_indent="    ") for short, name in learned]
    text = "\n".join(lines)
    fig.text(0.01, 0.01, text, fontsize=7, family="monospace", va="bottom", ha="left")
    return 0.16 * text.count("\n") + 0.35


def plot_trajectories(all_series: dict[str, dict[str, dict[str, NDArray]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(all_series)
    labels = short_labels([name for series in all_series.values() for name in series])
    colours = {name: f"C{k % 10}" for k, name in enumerate(labels)}
    styles = {name: ("-", "--", ":")[k // 10 % 3] for k, name in enumerate(labels)}
    fig, axes = plt.subplots(1, n, figsize=(7 * n, 4.5), squeeze=False)
    for ax, (scen, series) in zip(axes[0], all_series.items(), strict=True):
        for name, res in series.items():
            if "error_deg" not in res:
                continue
            e = np.maximum(res["error_deg"], 1e-6)
            lo, med, hi = np.percentile(e, [25, 50, 75], axis=0)
            ax.semilogy(res["t"], med, color=colours[name], ls=styles[name], label=labels[name])
            ax.fill_between(res["t"], lo, hi, color=colours[name], alpha=0.12)
        for thr in ev.THRESHOLDS_DEG:
            ax.axhline(thr, color="0.5", ls=":", lw=1)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("synchronisation error [deg] (floored at 1e-6)")
        ax.set_title(f"{scen}: median and quartiles over held-out episodes")
        ax.legend(fontsize=7, ncol=2)
    extra = _recipe_legend(fig, labels)
    fig.set_figheight(4.5 + extra)
    fig.tight_layout(rect=(0, extra / (4.5 + extra), 1, 1))
    save_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110), overwrite=False)
    plt.close(fig)


def plot_success(tables: dict[str, list[dict[str, Any]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(tables)
    labels = short_labels([r["policy"] for rows in tables.values() for r in rows if r.get("kind") != "bound"])
    height = 0.4 * max(len(r) for r in tables.values()) + 1.5
    fig, axes = plt.subplots(1, n, figsize=(6 * n, height), squeeze=False)
    for ax, (scen, rows) in zip(axes[0], tables.items(), strict=True):
        rows = [r for r in rows if r.get("kind") != "bound"]
        y = np.arange(len(rows))
        for j, (key, lab) in enumerate((("success_1deg", "1 deg"), ("success_0.1deg", "0.1 deg"))):
            v = np.array([100 * r[key] for r in rows])
            ci = np.array(
                [[100 * r[key] - 100 * r[key + "_ci"][0], 100 * r[key + "_ci"][1] - 100 * r[key]] for r in rows]
            )
            ax.barh(y + 0.2 * (1 - 2 * j), v, height=0.38, xerr=ci.T, label=f"success at {lab}", color=f"C{j}")
        ax.set_yticks(y, [labels[r["policy"]] for r in rows], fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel("held-out episodes that synchronise [%] (95% CI)")
        ax.set_xlim(0, 105)
        ax.set_title(f"{scen}: ranked best first")
        ax.legend(fontsize=7)
    extra = _recipe_legend(fig, labels)
    fig.set_figheight(height + extra)
    fig.tight_layout(rect=(0, extra / (height + extra), 1, 1))
    save_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110), overwrite=False)
    plt.close(fig)


def _reward_name(run_dir: Path) -> str:
    """What a run's periodic evaluation sums: its training reward, named from its ``config.json``."""
    try:
        meta = json.loads((run_dir / "config.json").read_text())
        cfg = meta.get("eval_sync_config") or meta["sync_config"]
        w, dt, steps = float(cfg.get("w_precision") or 0.0), float(cfg["dt"]), int(cfg["max_steps"])
    except (OSError, ValueError, KeyError, TypeError):
        return "the training reward"
    term = f" + precision term (w_precision={w:g})" if w else ""
    return f"the paper's quadratic reward{term}, {steps * dt:g} s episodes"


def learning_curves(run_dirs: list[str]) -> list[dict[str, Any]]:
    """Periodic evaluation curves of run folders (``eval/evaluations.npz``: the training reward, precision
    term included when the run used one)."""
    curves = []
    for d in run_dirs:
        path = Path(d) / "eval" / "evaluations.npz"
        if not path.is_file():
            continue  # no periodic evaluation (--eval-freq 0, or an RLlib run)
        try:
            with np.load(path) as npz:
                data = {k: npz[k] for k in ("timesteps", "results")}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
            warnings.warn(f"skipping unreadable {str(path)!r} ({type(e).__name__}: {e})", stacklevel=2)
            continue
        curves.append(
            {
                "run": Path(d).name,
                "reward": _reward_name(Path(d)),
                "timesteps": data["timesteps"].tolist(),
                "mean": data["results"].mean(axis=1).tolist(),
                "min": data["results"].min(axis=1).tolist(),
                "max": data["results"].max(axis=1).tolist(),
            }
        )
    return curves


def plot_learning_curves(
    curves: list[dict[str, Any]], path: Path, tables: dict[str, list[dict[str, Any]]] | None = None
) -> None:
    """One line per run: the mean return of its periodic deterministic evaluation (band: min-max over the
    evaluation episodes) on a linear axis. A run is labelled as its row in ``tables`` is in the other
    figures (``learned k``, its seed; the recipes under the axes), else by its folder name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for rs in (tables or {}).values() for r in rs if r.get("kind") != "bound"]
    labels = short_labels([r["policy"] for r in rows])
    of_run: dict[str, list[str]] = {}
    for r in rows:  # a learned row's note lists its run folders ("1 seed(s): NAME, ..."): best and final share one
        if labels[r["policy"]].startswith("learned "):
            for run in str(r.get("note", "")).split(": ", 1)[-1].split(", "):
                of_run.setdefault(run.strip(), []).append(r["policy"])
    fig, ax = plt.subplots(figsize=(8, 4.8))
    for k, c in enumerate(curves):
        ts, m = np.array(c["timesteps"]) / 1e6, np.array(c["mean"])
        mine = of_run.get(c["run"], [])
        seed = re.search(r"__(\d+)__\d{8}-\d{6}", c["run"])
        name = " / ".join(labels[p] for p in mine) or c["run"]
        name += f", seed {seed.group(1)}" if mine and seed else ""
        ax.plot(ts, m, "o-", ms=3, color=f"C{k % 10}", label=name)
        ax.fill_between(ts, c["min"], c["max"], color=f"C{k % 10}", alpha=0.2)
    if not curves:
        ax.text(0.5, 0.5, "no evaluations in the given run folders", ha="center", transform=ax.transAxes)
    rewards = sorted({c.get("reward", "the training reward") for c in curves})
    ax.set_xlabel("agent-steps of training [millions]")
    ax.set_ylabel("evaluation return per agent\n(mean over episodes; band: min-max)")
    ax.grid(True, alpha=0.3)
    ax.set_title("Learning curves: " + ("; ".join(rewards) if rewards else "no runs"), fontsize=9)
    if curves:
        ax.legend(fontsize=7)
    extra = _recipe_legend(fig, {p: labels[p] for ps in of_run.values() for p in ps})
    fig.set_figheight(4.8 + extra)
    fig.tight_layout(rect=(0, extra / (4.8 + extra), 1, 1))
    save_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110), overwrite=False)
    plt.close(fig)


def _git(*cmd: str) -> str | None:
    try:
        done = subprocess.run(["git", *cmd], cwd=_REPO, capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip()


def provenance() -> dict[str, str]:
    """Where a results file came from: the commit of this checkout (``-dirty`` with uncommitted changes to
    tracked files; ``unknown`` outside a git checkout), the machine, the UTC date and time, the command."""
    commit = _git("rev-parse", "--short", "HEAD") or "unknown"
    if commit != "unknown" and _git("status", "--porcelain", "--untracked-files=no"):
        commit += "-dirty"
    argv0 = Path(sys.argv[0]) if sys.argv and sys.argv[0] else Path("python")
    # `python -m train.X` puts train/X.py in argv[0]: name the module as the user typed it
    head = f"python -m train.{argv0.stem}" if argv0.parent.name == "train" else argv0.name
    machine = f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()}, Python {platform.python_version()}"
    return {
        "commit": commit,
        "machine": machine,
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "command": " ".join([head, *sys.argv[1:]]),
    }


def write_outputs(out: Path, args: Any, tables: dict[str, list[dict[str, Any]]], configs, curves) -> None:
    def md(fh) -> None:
        fh.write("# Comparison on held-out initial conditions\n\n")
        fh.write(f"{args.episodes} episodes per policy and training seed, initial conditions seeded {args.seed} + b, ")
        fh.write("identical for every policy.\n\n" + CONVENTION + "\n\n")
        labels = short_labels([r["policy"] for rows in tables.values() for r in rows if r.get("kind") != "bound"])
        learned = [(v, k) for k, v in labels.items() if v.startswith("learned ")]
        if learned:
            fh.write("The figures name the learned rows:\n\n| in the figures | row of the table |\n|---|---|\n")
            fh.write("".join(f"| {v} | {k} |\n" for v, k in learned) + "\n")
        for scen, rows in tables.items():
            cfg = configs[scen]
            fh.write(f"## `{scen}` ({cfg.horizon} control periods of {cfg.dt:g} s, {cfg.mode})\n\n")
            fh.write(markdown_table(rows) + "\n\n")
            for r in rows:
                extra = (
                    f" success at 1 deg per seed: {r['success_1deg_per_seed']}" if "success_1deg_per_seed" in r else ""
                )
                if r["note"] or extra:
                    fh.write(f"- {r['policy']}: {r['note']}{extra}\n")
            fh.write("\n")

    flat = [{"scenario": s, **{k: v for k, v in r.items()}} for s, rows in tables.items() for r in rows]

    def csv_(fh) -> None:
        keys = list(dict.fromkeys(k for r in flat for k in r))
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(flat)

    def json_(fh) -> None:
        json.dump(
            {
                "provenance": provenance(),
                "args": {k: getattr(args, k) for k in args.__dataclass_fields__},
                "convention": CONVENTION,
                "sync_configs": {s: c.to_dict() for s, c in configs.items()},
                "tables": tables,
                "learning_curves": curves,
            },
            fh,
            indent=2,
            default=str,
        )

    # each file appears complete or not at all (train/atomic.py); existing ones are never overwritten
    write_atomic(out / "results.md", md, overwrite=False)
    write_atomic(out / "results.csv", csv_, overwrite=False, newline="")
    write_atomic(out / "results.json", json_, overwrite=False)
