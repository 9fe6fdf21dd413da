"""Where each law wins: the paper's velocity-free law against velocity from differentiated measurements.

``python -m train.crossover --help``. Differentiating the measurements amplifies their noise by about
``sqrt(2) sigma / dt``; the paper's auxiliary system avoids that. This study measures the trade-off on
held-out initial conditions (:mod:`train.evaluate`): success at 1 deg and the final error of

- the paper's law (``baselines.VelocityFreeController``),
- velocity-free by differentiation, raw and low-pass (``baselines.DifferentiatedRateController``),
- optionally learned policies (``--models RUN`` or ``RUN::best|final|pretrained``, run folders of
  ``train.ppo``), all trained without noise,

against the measurement-noise std (``--noise``) at the scenario's dt, and against the control period
(``--dts``) without noise, on each scenario given. The **crossover** is the smallest noise std at which
the paper's law ends closer to synchronisation than a differentiated law on the same episodes (same
initial conditions and the same noise draws): the median over episodes of
``log10(final_paper / final_diff)`` below 0 with its 95% bootstrap interval entirely below 0; the
largest std at which the interval is entirely above 0 brackets it from below.

Writes ``crossover.md``, ``crossover.json`` and ``crossover.png`` to a new results folder.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import cli, common
from . import evaluate as ev
from .atomic import save_atomic, write_atomic


@dataclass
class Args:
    scenario: list[str] = field(
        default_factory=lambda: ["default", "paper_leaderless"], metadata={"help": "scenario names"}
    )
    override: list[str] = field(default_factory=list, metadata={"help": "SyncConfig overrides key=value (JSON)"})
    noise: list[str] = field(
        default_factory=lambda: [
            "0",
            "1e-4",
            "3e-4",
            "1e-3",
            "3e-3",
            "0.01",
            "0.02",
            "0.04",
            "0.07",
            "0.1",
        ],
        metadata={"help": "measurement-noise std values"},
    )
    dts: list[str] = field(
        default_factory=lambda: ["0.005", "0.01", "0.02", "0.03", "0.04", "0.05"],
        metadata={"help": "control periods [s] (no noise)"},
    )
    models: list[str] = field(
        default_factory=list, metadata={"help": "learned policies: RUN or RUN::best|final|pretrained"}
    )
    episodes: int = field(default=40, metadata={"help": "held-out episodes per point"})
    seed: int = field(default=ev.EVAL_SEED, metadata={"help": "seed of the initial conditions and noise"})
    reps: int = field(default=2000, metadata={"help": "bootstrap resamples"})
    out_dir: str | None = field(default=None, metadata={"help": "results folder (must not exist)"})
    out_root: str = field(default="results", metadata={"help": "parent of auto-named results folders"})
    plots: bool = field(default=True, metadata={"help": "write crossover.png"})


PAPER = "paper"
RAW = "diff raw"
LOWPASS = "diff low-pass"


def _floats(name: str, items: list[str], positive: bool) -> list[float]:
    out = []
    for s in items:
        try:
            v = float(s)
        except ValueError:
            raise ValueError(f"--{name} values must be numbers, got {s!r}") from None
        if not np.isfinite(v) or v < 0 or (positive and v == 0):
            raise ValueError(f"--{name} values must be finite and {'> 0' if positive else '>= 0'}, got {s!r}")
        out.append(v)
    if not out:
        raise ValueError(f"--{name} needs at least one value")
    return out


def _policies(config, episodes: int, models: list[str]) -> dict[str, Any]:
    from baselines import DifferentiatedRateController, VelocityFreeController
    from baselines.differentiated import DEFAULT_FILTER_TIME

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the paper's repeated eigenvalues, documented
        out: dict[str, Any] = {
            PAPER: VelocityFreeController(config, n_envs=episodes),
            RAW: DifferentiatedRateController(config, n_envs=episodes),
            LOWPASS: DifferentiatedRateController(config, filter_time=DEFAULT_FILTER_TIME, n_envs=episodes),
        }
    from .policy import LoadedPolicy

    for spec in models:
        path, which, _ = common.resolve_model(spec)
        out[f"learned {Path(path).name} [{which}]"] = LoadedPolicy(
            path, which=which, n_envs=episodes, n_agents=config.n_agents
        )
    return out


def _paired(final_a: np.ndarray, final_b: np.ndarray, reps: int) -> dict[str, Any]:
    """Median of ``log10(a / b)`` over paired episodes with its 95% bootstrap interval (rliable)."""
    d = np.log10(np.maximum(final_a, 1e-12) / np.maximum(final_b, 1e-12))
    from rliable import library as rly

    saved = np.random.get_state()  # noqa: NPY002 (rliable uses the legacy global generator)
    try:
        np.random.seed(0)  # noqa: NPY002
        point, ci = rly.get_interval_estimates({"d": d[:, None]}, lambda s: np.array([np.median(s)]), reps=reps)
    finally:
        np.random.set_state(saved)  # noqa: NPY002
    lo, hi = (float(v) for v in ci["d"][:, 0])
    return {"median_log10_ratio": float(point["d"][0]), "ci": (lo, hi)}


def sweep(args: Args, scenario: str, key: str, values: list[float]) -> list[dict[str, Any]]:
    """One row per value of ``key`` (``measurement_noise_std`` or ``dt``) with every policy's metrics."""
    rows = []
    base = common.make_config(scenario, args.override)
    seconds = base.horizon * base.dt
    for v in values:
        cfg = common.make_config(scenario, [*args.override, f"{key}={json.dumps(v)}"])
        if key == "dt":  # the same simulated time, RK4 steps of at most 0.01 s
            cfg = cfg.replace(max_steps=max(1, round(seconds / v)), substeps=common.substeps_for(v))
        row: dict[str, Any] = {key: v, "policies": {}}
        finals = {}
        t0 = time.time()
        for name, pol in _policies(cfg, args.episodes, args.models).items():
            res = ev.rollout(pol, cfg, args.episodes, args.seed)
            agg = ev.aggregate(ev.pool([res]), reps=args.reps)
            row["policies"][name] = {
                k: agg[k]
                for k in ("success_1deg", "success_1deg_ci", "median_steady_error_deg", "iqm_steady_error_deg")
            }
            row["policies"][name]["median_steady_error_deg_ci"] = agg["median_steady_error_deg_ci"]
            finals[name] = res["final_error_deg"]
        for other in (RAW, LOWPASS):
            row[f"paper_vs_{other}"] = _paired(finals[PAPER], finals[other], args.reps)
        rows.append(row)
        print(
            f"  {scenario} {key}={v:g}: "
            + ", ".join(f"{n} {p['median_steady_error_deg']:.3g} deg" for n, p in row["policies"].items())
            + f" ({time.time() - t0:.0f} s)",
            flush=True,
        )
    return rows


def crossover(rows: list[dict[str, Any]], other: str) -> dict[str, Any]:
    """Bracket of the noise std where the paper's law starts to beat ``other`` (paired final errors)."""
    key = f"paper_vs_{other}"
    wins = [r["measurement_noise_std"] for r in rows if r[key]["ci"][1] < 0]
    loses = [r["measurement_noise_std"] for r in rows if r[key]["ci"][0] > 0]
    first_win = min(wins) if wins else None
    below = [s for s in loses if first_win is None or s < first_win]
    return {"paper_wins_from": first_win, "other_wins_up_to": max(below) if below else None}


def _fmt_ci(p: dict[str, Any], key: str, fmt: str) -> str:
    lo, hi = p[key + "_ci"]
    return f"{fmt.format(p[key])} [{fmt.format(lo)}, {fmt.format(hi)}]"


def markdown(results: dict[str, Any]) -> str:
    out = []
    for scen, res in results.items():
        for key, rows in (("measurement_noise_std", res["noise"]), ("dt", res["dt"])):
            names = list(rows[0]["policies"])
            out.append(f"### `{scen}`: against {'noise std' if key != 'dt' else 'dt [s]'}\n")
            out.append(
                "| " + key + " | " + " | ".join(f"{n}: success 1 deg / median final [deg]" for n in names) + " |"
            )
            out.append("|" + "---|" * (len(names) + 1))
            for r in rows:
                cells = [
                    f"{100 * p['success_1deg']:.0f}% / {_fmt_ci(p, 'median_steady_error_deg', '{:.2g}')}"
                    for p in r["policies"].values()
                ]
                out.append(f"| {r[key]:g} | " + " | ".join(cells) + " |")
            out.append("")
        for other in (RAW, LOWPASS):
            c = res["crossover"][other]
            out.append(
                f"- `{scen}`, paper's law vs {other}: the paper's law ends closer (95% interval of the paired median "
                f"log ratio below 0) from noise std {c['paper_wins_from']}; {other} ends closer up to "
                f"{c['other_wins_up_to']}."
            )
        out.append("")
    return "\n".join(out)


def plot(results: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    fig, axes = plt.subplots(2, n, figsize=(6.5 * n, 8), squeeze=False)
    for j, (scen, res) in enumerate(results.items()):
        for i, (key, rows, xlabel) in enumerate(
            (("measurement_noise_std", res["noise"], "measurement-noise std"), ("dt", res["dt"], "dt [s]"))
        ):
            ax = axes[i, j]
            x = np.array([r[key] for r in rows], dtype=float)
            xs = np.where(x == 0, x[x > 0].min() / 3 if (x > 0).any() else 1e-5, x) if key != "dt" else x
            for k, name in enumerate(rows[0]["policies"]):
                med = np.array([r["policies"][name]["median_steady_error_deg"] for r in rows])
                lo = np.array([r["policies"][name]["median_steady_error_deg_ci"][0] for r in rows])
                hi = np.array([r["policies"][name]["median_steady_error_deg_ci"][1] for r in rows])
                ax.plot(xs, np.maximum(med, 1e-7), "o-", color=f"C{k}", label=name)
                ax.fill_between(xs, np.maximum(lo, 1e-7), np.maximum(hi, 1e-7), color=f"C{k}", alpha=0.15)
            ax.set_yscale("log")
            if key != "dt":
                ax.set_xscale("log")
            ax.axhline(1.0, color="0.5", ls=":", lw=1)
            ax.set_xlabel(xlabel + (" (0 drawn at the left)" if key != "dt" else ""))
            ax.set_ylabel("median final error [deg] (95% CI)")
            ax.set_title(f"{scen}")
            ax.legend(fontsize=7)
    fig.tight_layout()
    save_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110), overwrite=False)
    plt.close(fig)


def check_args(args: Args) -> None:
    """``ValueError`` naming the flag for a bad argument (a usage error on the command line)."""
    _floats("noise", args.noise, positive=False)
    _floats("dts", args.dts, positive=True)
    if args.episodes < 2:
        raise ValueError(f"--episodes must be >= 2 (intervals), got {args.episodes}")
    for name in args.scenario:
        common.make_config(name, args.override)
    for m in args.models:  # every model file there and loadable, before any rollout
        common.resolve_model(m)


def run(args: Args) -> tuple[Path, dict[str, Any]]:
    check_args(args)
    noise = _floats("noise", args.noise, positive=False)
    dts = _floats("dts", args.dts, positive=True)
    if args.out_dir is not None and Path(args.out_dir).exists():
        raise FileExistsError(f"results folder {args.out_dir!r} already exists; refusing to overwrite it")
    for m in args.models:
        print(f"[crossover] model {m}: {common.resolve_model(m)[2]}", flush=True)
    results: dict[str, Any] = {}
    for scen in args.scenario:
        print(f"[crossover] {scen}: {args.episodes} held-out episodes per point", flush=True)
        rows_noise = sweep(args, scen, "measurement_noise_std", noise)
        rows_dt = sweep(args, scen, "dt", dts)
        results[scen] = {
            "noise": rows_noise,
            "dt": rows_dt,
            "crossover": {o: crossover(rows_noise, o) for o in (RAW, LOWPASS)},
        }
    out = common.fresh_dir(args.out_root, "crossover", args.out_dir, what="results")
    text = markdown(results)
    intro = "\n\n".join(__doc__.split("\n\n")[1:-1]).replace("``python -m train.crossover --help``. ", "")
    head = "# The paper's law against differentiated measurements\n\n" + intro + "\n\n"
    # each file appears complete or not at all (train/atomic.py); existing ones are never overwritten
    write_atomic(out / "crossover.md", lambda fh: fh.write(head + text), overwrite=False)
    write_atomic(
        out / "crossover.json",
        lambda fh: json.dump({"args": vars(args), "results": results}, fh, indent=2, default=str),
        overwrite=False,
    )
    if args.plots:
        plot(results, out / "crossover.png")
    print(text)
    print(f"results written to {out}/ (crossover.md, crossover.json, crossover.png)")
    return out, results


def main(argv: list[str] | None = None) -> Path:
    return run(cli.parse_args(Args, argv, __doc__, validate=check_args))[0]


if __name__ == "__main__":
    cli.run(main)
