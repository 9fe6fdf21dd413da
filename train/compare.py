"""Compare learned and analytic policies on held-out initial conditions. ``python -m train.compare --help``.

Policies, on every scenario compared (each row is labelled):

- the paper's velocity-free law (eqs. 16/40, ``baselines.VelocityFreeController``);
- velocity-free by differentiation, raw and low-pass (``baselines.DifferentiatedRateController``): rate
  feedback with the rate estimated from the frame difference of the agent's own measurements;
- learned policies: run folders of :mod:`train.ppo` / :mod:`train.sac` (``--models``). Runs that differ
  only in their seed are one policy (its seeds pooled); each is evaluated with the wrappers it was
  trained with (frame difference, stack, error scaling, VecNormalize statistics);
- zero torque (the floor) and the rate-feedback reference **with rate gyros** (it measures omega, so it
  is a reference, not a competitor).

Scenarios: ``--scenario`` (one or more names, with ``--override``); without it, each model's own
training scenario (its ``--scenario`` and ``--override``, less the training-only keys ``max_steps``,
``w_precision`` and ``precision_eps``: the comparison runs the scenario's full episodes with the
paper's quadratic reward); with neither, ``default``.

The evaluation (metrics, settling convention, ranking, intervals, held-out seeds) is
:mod:`train.evaluate`. Writes ``results.md``, ``results.csv``, ``results.json``, ``trajectories.png``,
``success.png`` and ``learning_curves.png`` to a new results folder (never overwrites).
"""

from __future__ import annotations

import json
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from numpy.typing import NDArray

from quatsync_env.config import SyncConfig
from quatsync_env.scenarios import SCENARIOS

from . import cli, common
from . import evaluate as ev
from .compare_report import (
    learning_curves,
    markdown_table,
    plot_learning_curves,
    plot_success,
    plot_trajectories,
    write_outputs,
)

BASELINE = "velocity-free, paper (eqs. 16/40)"
DIFF_RAW = "velocity-free by differentiation (raw)"
DIFF_LP = "velocity-free by differentiation (low-pass)"
ZERO = "zero torque (floor)"
RATE = "rate feedback (REFERENCE: measures omega)"
TRAINING_ONLY_KEYS = ("max_steps", "w_precision", "precision_eps")
BOOKKEEPING_ARGS = {
    "seed",
    "run_dir",
    "runs_root",
    "resume",
    "progress_bar",
    "progress_every",
    "verbose",
    "torch_threads",
    "eval_freq",
    "eval_copies",
    "checkpoint_freq",
}


@dataclass
class Args:
    scenario: list[str] = field(
        default_factory=list, metadata={"help": "scenario names (default: each model's own training scenario)"}
    )
    override: list[str] = field(default_factory=list, metadata={"help": "SyncConfig overrides key=value (JSON)"})
    models: list[str] = field(
        default_factory=list,
        metadata={"help": "trained models: RUN or RUN::best|final|pretrained (RUN alone: --which)"},
    )
    which: str | None = field(
        default=None,
        metadata={
            "help": "model of a RUN given alone: best, final or pretrained (default: best, or final for a run "
            "trained without periodic evaluation)"
        },
    )
    episodes: int = field(default=100, metadata={"help": "held-out episodes (initial conditions) per policy"})
    seed: int = field(default=ev.EVAL_SEED, metadata={"help": "seed of the initial conditions (copy b: seed + b)"})
    reps: int = field(default=2000, metadata={"help": "bootstrap resamples of the confidence intervals"})
    include_rate_reference: bool = field(default=True, metadata={"help": "evaluate the rate-feedback reference"})
    include_differentiation: bool = field(default=True, metadata={"help": "evaluate the differentiated laws"})
    include_regulation: bool = field(
        default=True,
        metadata={"help": "evaluate the regulator that reads no neighbour (leaderless scenarios)"},
    )
    include_tuned: bool = field(
        default=True, metadata={"help": "also evaluate each law with the gains tuned for the scenario"}
    )
    include_limit: bool = field(default=True, metadata={"help": "add the plant-limit row (a lower bound on the time)"})
    out_dir: str | None = field(default=None, metadata={"help": "results folder (must not exist)"})
    out_root: str = field(default="results", metadata={"help": "parent of auto-named results folders"})
    plots: bool = field(default=True, metadata={"help": "write the PNG plots"})


# ----------------------------------------------------------------------------------------------
# which scenario, which policies


def evaluation_config(meta: dict[str, Any]) -> tuple[str, list[str]]:
    """A run's evaluation scenario: its training ``(scenario, overrides)`` less the training-only keys."""
    args = meta["args"]
    keep = [o for o in args.get("override", []) if o.split("=", 1)[0].strip() not in TRAINING_ONLY_KEYS]
    return args.get("scenario", "default"), keep


PPO_PHASE_ARGS = {"total_timesteps", "max_minutes"}
"""Budget of the PPO phase: irrelevant to a run's ``pretrained_model.zip`` (``--which pretrained``)."""


def recipe_key(meta: dict[str, Any], which: str = "best") -> str:
    """Runs with the same key differ only in their seed (and bookkeeping): one policy, seeds pooled."""
    skip = BOOKKEEPING_ARGS | (PPO_PHASE_ARGS if which == "pretrained" else set())
    # a run saved before an option existed ran with that option's default
    merged = {**_default_args(meta["algo"]), **meta["args"]}
    args = {k: v for k, v in merged.items() if k not in skip}
    return json.dumps({"algo": meta["algo"], "args": args}, sort_keys=True, default=str)


def _defaults(algo: str) -> Any:
    """The ``Args()`` of ``train.<algo>`` (None for another algorithm), its budget the one a new run gets."""
    import dataclasses

    from . import apg, ppo, sac

    if algo == apg.ALGO:
        return apg.Args()
    mod = {"ppo": ppo, "sac": sac}.get(algo)
    if mod is None:
        return None
    d = mod.Args()
    return dataclasses.replace(d, total_timesteps=mod.DEFAULT_TOTAL_TIMESTEPS) if d.total_timesteps is None else d


def _default_args(algo: str) -> dict[str, Any]:
    import dataclasses

    d = _defaults(algo)
    return json.loads(json.dumps(dataclasses.asdict(d), default=str)) if d is not None else {}


def recipe_label(meta: dict[str, Any], which: str = "best") -> str:
    """``ppo (error_scaling, w_precision=1, ...)``: the algorithm and the settings that differ from its defaults
    (``[pretrained]``: the behaviour-cloned model before PPO, ``--which pretrained``)."""
    algo = meta["algo"]
    d = _defaults(algo)
    parts: list[str] = []
    if d is not None:
        for k, v in meta["args"].items():
            # max_minutes: a wall-time safety cap, not part of the recipe (it stays in recipe_key)
            if k in BOOKKEEPING_ARGS or k in ("scenario", "max_minutes") or not hasattr(d, k) or getattr(d, k) == v:
                continue
            if k == "override":
                parts += [o for o in v if o.split("=", 1)[0] not in ("max_steps",)]
            elif isinstance(v, bool):
                parts.append(k if v else f"no {k}")
            else:
                parts.append(f"{k}={v}")
    if which == "pretrained":
        parts = [p for p in parts if p.split("=", 1)[0] not in PPO_PHASE_ARGS]
    label = f"{algo} ({', '.join(parts)})" if parts else algo
    return label + (" [pretrained]" if which == "pretrained" else "")


def check_held_out(meta: dict[str, Any], seed: int, episodes: int, path: str) -> None:
    """Refuse a comparison whose initial-condition seeds overlap the run's training streams."""
    a = meta["args"]
    used = ev.training_seed_range(a.get("seed", 0), a.get("n_copies", 1), a.get("eval_copies", 0))
    if seed < used.stop and used.start < seed + episodes:
        raise ValueError(
            f"--seed {seed} (+{episodes} episodes) overlaps the generator seeds {used.start}..{used.stop - 1} that "
            f"run {path!r} trained on; use the default held-out seed {ev.EVAL_SEED}"
        )


TUNED = ", tuned"
"""Suffix of the label of a law's row with the gains tuned for the scenario (:mod:`train.tune_gains`)."""
LIMIT = "plant limit (lower bound on the time, not a policy)"
SLEW = "velocity-free slew law (saturation-aware)"
SLEW_DOB = "velocity-free slew law + disturbance observer"
SLEW_FF = "velocity-free slew law + rate feed-forward"
REGULATION = "independent regulation (reads no neighbour)"


def _params_note(params: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.3g}" for k, v in params.items())


def _analytic_policies(
    config: SyncConfig, episodes: int, args: Args, scenario: str | None = None
) -> dict[str, tuple[Any, SyncConfig, str]]:
    """The analytic rows: each law at its untuned (paper's) gains and, where ``scenario`` names a scenario with
    tuned gains (``baselines/tuned_gains.json``), at those; the slew laws only tuned (untuned where they were not
    tuned), zero torque. The slew law's options come where they act or were tuned: the disturbance observer
    on a disturbed plant, the rate feed-forward on a turning reference."""
    from baselines import ZeroTorquePolicy
    from baselines.tuned import LAWS, OWN_DEFAULTS, default_params, make_law, tuned_entry

    laws = ["paper"]
    if args.include_differentiation:
        laws += ["diff_raw", "diff_lp"]
    if args.include_rate_reference:
        laws += ["rate_ref"]
    laws += ["slew"]
    if config.disturbed or (scenario and tuned_entry("slew_dob", scenario)):
        laws += ["slew_dob"]
    moving = bool((config.quat_d_rate != 0.0).any())
    if config.leader_follower and (moving or (scenario and tuned_entry("slew_ff", scenario))):
        laws += ["slew_ff"]
    if args.include_regulation and not config.leader_follower:
        laws += ["regulation"]
    out: dict[str, tuple[Any, SyncConfig, str]] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the paper's repeated-eigenvalue warning, documented in docs/baselines.md
        for law in laws:
            label = LAWS[law].label
            cfg = config.replace(include_angular_velocity=True) if LAWS[law].measures_omega else config
            entry = tuned_entry(law, scenario) if (scenario and args.include_tuned) else None
            if law not in OWN_DEFAULTS or entry is None:
                base = default_params(law, config)
                name = label + (" (untuned)" if law in OWN_DEFAULTS else "")
                out[name] = (make_law(law, config, base, n_envs=episodes), cfg, "untuned: " + _params_note(base))
            if entry is not None:
                p = entry["params"]
                b = entry["budget"]
                note = f"tuned: {_params_note(p)} ({b['trials']} trials x {b['episodes']} training episodes)"
                out[label + TUNED] = (make_law(law, config, p, n_envs=episodes), cfg, note)
        out[ZERO] = (ZeroTorquePolicy(config, n_envs=episodes), config, "")
    return out


def limit_row(config: SyncConfig, episodes: int, seed: int, reps: int) -> tuple[dict[str, Any], dict[str, NDArray]]:
    """The plant-limit row (:mod:`baselines.plant_limit`) on the comparison's initial conditions."""
    import numpy as np

    from baselines.plant_limit import time_bound
    from quatsync_env.core import Simulator

    sim = Simulator(config, n_envs=episodes)
    sim.reset(seed=seed)
    qd = sim.quat_d if config.leader_follower else None
    times = {thr: time_bound(config, sim.quat, sim.omega, qd, thr) for thr in ev.THRESHOLDS_DEG}
    t1 = times[1.0]
    row: dict[str, Any] = {"policy": LIMIT, "kind": "bound", "seeds": 1, "episodes": episodes, "note": ""}
    row["median_time_to_1deg_s"] = float(np.median(t1))
    lo, hi = np.percentile(t1, [2.5, 97.5])
    row["median_time_to_1deg_s_ci"] = (float(lo), float(hi))
    row["median_time_to_0.1deg_s"] = float(np.median(times[0.1]))
    row["note"] = "per-episode lower bound from the torque box, inertias and initial state; CI column: 2.5-97.5% range"
    per = {f"time_to_{ev.threshold_key(k)}_s": v for k, v in times.items()}
    return row, per


# ----------------------------------------------------------------------------------------------
# one scenario


def evaluate_scenario(
    config: SyncConfig, groups: dict[str, list[str]], labels: dict[str, str], args: Args, scenario: str | None = None
) -> tuple[list[dict[str, Any]], dict[str, dict[str, NDArray]]]:
    """Rows (ranked, the plant-limit row first) and per-policy results of every policy on one scenario
    (``scenario``: its name, for the tuned gains; None when the config carries overrides)."""
    rows: list[dict[str, Any]] = []
    series: dict[str, dict[str, NDArray]] = {}
    pooled: dict[str, dict[str, NDArray]] = {}
    notes: dict[str, str] = {}
    for name, (pol, cfg, note) in _analytic_policies(config, args.episodes, args, scenario).items():
        t0 = time.time()
        res = ev.rollout(pol, cfg, args.episodes, args.seed)
        print(f"  {name}: {args.episodes} episodes in {time.time() - t0:.1f} s", flush=True)
        pooled[name] = ev.pool([res])
        series[name] = res
        notes[name] = note
    per_seed: dict[str, list[float]] = {}
    for key, paths in groups.items():
        name = labels[key]
        results = []
        for spec in paths:
            path, which = model_spec(spec, args.which)
            pol = load_trained(path, which, args.episodes, config.n_agents)
            _check_layout(pol, config, path)
            t0 = time.time()
            results.append(ev.rollout(pol, config, args.episodes, args.seed))
            print(f"  {name} [{Path(path).name}]: {args.episodes} episodes in {time.time() - t0:.1f} s", flush=True)
        pooled[name] = ev.pool(results)
        series[name] = results[0]
        per_seed[name] = [float(r["success_1deg"].mean()) for r in results]
        notes[name] = f"{len(paths)} seed(s): " + ", ".join(Path(model_spec(p, "best")[0]).name for p in paths)
    r_base = float(pooled[BASELINE]["return"].mean())
    r_zero = float(pooled[ZERO]["return"].mean())
    for name, p in pooled.items():
        row = {"policy": name, **ev.aggregate(p, reps=args.reps)}
        row["score"] = (row["mean_return"] - r_zero) / (r_base - r_zero) if r_base != r_zero else math.nan
        row["seeds"] = len(per_seed.get(name, [1]))
        if name in per_seed:
            row["success_1deg_per_seed"] = per_seed[name]
        row["note"] = notes.get(name, "")
        rows.append(row)
    ranked = ev.rank(rows)
    if args.include_limit:
        row, per = limit_row(config, args.episodes, args.seed, args.reps)
        row["rank"] = "-"
        series[LIMIT] = per
        ranked = [row, *ranked]
    return ranked, series


def load_trained(path: str, which: str | None, n_envs: int, n_agents: int) -> Any:
    """The trained policy of run folder ``path``: :class:`train.apg.APGPolicy` for an APG run,
    :class:`train.rllib_policy.RLlibPolicy` for an RLlib run (loaded without Ray), else
    :class:`train.policy.LoadedPolicy` (SB3)."""
    algo = common.read_config_json(path)["algo"]
    if algo == common.APG_ALGO:
        from .apg import APGPolicy

        return APGPolicy(path, which=which, n_envs=n_envs, n_agents=n_agents)
    if algo == common.RLLIB_ALGO:
        from .rllib_policy import RLlibPolicy

        return RLlibPolicy(path, which=which, n_envs=n_envs, n_agents=n_agents)
    from .policy import LoadedPolicy

    return LoadedPolicy(path, which=which, n_envs=n_envs, n_agents=n_agents)


def _check_layout(pol: Any, config: SyncConfig, path: str) -> None:
    check_layout(pol.meta, config, path)


def check_layout(meta: dict[str, Any], config: SyncConfig, path: str) -> None:
    """``ValueError`` unless run ``path`` (its ``config.json`` ``meta``) takes the observations ``config`` gives."""
    from quatsync_env.core import ObsLayout

    trained = SyncConfig.from_dict(meta["sync_config"])
    if trained.include_angular_velocity != config.include_angular_velocity:
        raise ValueError(
            f"model {path!r} was trained with include_angular_velocity={trained.include_angular_velocity}, "
            f"the comparison scenario has {config.include_angular_velocity}"
        )
    layout = ObsLayout.from_config(trained)
    if layout != ObsLayout.from_config(config):
        raise ValueError(
            f"model {path!r} takes per-agent observations of layout {layout} (training scenario "
            f"{meta['args'].get('scenario')!r} {meta['args'].get('override', [])}); the comparison scenario "
            f"has {ObsLayout.from_config(config)}: compare it on its own scenario (omit --scenario)"
        )


# ----------------------------------------------------------------------------------------------


WHICH = common.WHICH
SPEC_SEP = common.SPEC_SEP
model_spec = common.model_spec  # the one parser of RUN::best|final|pretrained (train.common)


def plan(args: Args) -> tuple[dict[str, SyncConfig], dict[str, dict[str, list[str]]], dict[str, str]]:
    """Scenarios to run, the model groups on each, and the groups' labels (validates before any rollout)."""
    specs = [model_spec(m, args.which) for m in args.models]
    specs = [(p, which if which is not None else common.default_which(p)) for p, which in specs]
    metas = {p: common.read_config_json(p) for p, _ in specs}
    groups: dict[str, list[str]] = {}
    labels: dict[str, str] = {}
    for p, which in specs:
        meta = metas[p]
        check_held_out(meta, args.seed, args.episodes, p)
        key = recipe_key(meta, which) + "|" + which
        groups.setdefault(key, []).append(f"{p}{SPEC_SEP}{which}")
        if key not in labels:
            label = recipe_label(meta, which)
            n = sum(1 for v in labels.values() if v == label or v.startswith(label + " #"))
            labels[key] = label if n == 0 else f"{label} #{n + 1}"  # two recipes alike but for hidden settings
    configs: dict[str, SyncConfig] = {}
    per_scenario: dict[str, dict[str, list[str]]] = {}
    if args.scenario:
        for name in args.scenario:
            title = " ".join([name, *args.override])
            configs[title] = common.make_config(name, args.override)
            per_scenario[title] = groups
    elif groups:
        for key, paths in groups.items():
            name, ov = evaluation_config(metas[model_spec(paths[0], args.which)[0]])
            title = " ".join([name, *ov, *args.override])
            configs[title] = common.make_config(name, ov + list(args.override))
            per_scenario.setdefault(title, {})[key] = paths
    else:
        title = " ".join(["default", *args.override])
        configs[title] = common.make_config("default", args.override)
        per_scenario[title] = {}
    return configs, per_scenario, labels


def check_args(args: Args) -> None:
    """``ValueError`` naming the flag for a bad argument (a usage error on the command line)."""
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.reps < 1:
        raise ValueError(f"--reps must be >= 1, got {args.reps}")
    if args.which is not None and args.which not in WHICH:
        raise ValueError(f"--which must be 'best', 'final' or 'pretrained', got {args.which!r}")
    for name in args.scenario or ["default"]:
        common.make_config(name, args.override)
    for m in args.models:  # every model file there and loadable, before any rollout
        common.resolve_model(m, args.which)


def prepare_out_dir(args: Args) -> Path:
    """The new results folder, created and checked writable before any rollout (an unwritable ``--out-root``
    or an existing ``--out-dir`` fails at once, not after the evaluation)."""
    if args.out_dir is not None and Path(args.out_dir).exists():
        raise FileExistsError(f"results folder {args.out_dir!r} already exists; refusing to overwrite it")
    try:
        out = common.new_results_dir(args.out_root, args.out_dir)
    except OSError as e:
        where = args.out_dir if args.out_dir is not None else args.out_root
        raise ValueError(f"cannot create the results folder under {where!r}: {e.strerror or e}") from None
    probe = out / ".write-test"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        out.rmdir()
        raise ValueError(f"cannot write to the results folder {str(out)!r}: {e.strerror or e}") from None
    return out


def run(args: Args) -> tuple[Path, dict[str, list[dict[str, Any]]]]:
    check_args(args)
    configs, per_scenario, labels = plan(args)
    for title, cfg in configs.items():  # every model fits every scenario it is compared on, before any rollout
        for paths in per_scenario[title].values():
            for spec in paths:
                check_layout(common.read_config_json(model_spec(spec)[0]), cfg, model_spec(spec)[0])
    for m in args.models:
        print(f"[compare] model {m}: {common.resolve_model(m, args.which)[2]}", flush=True)
    out = prepare_out_dir(args)
    try:
        tables: dict[str, list[dict[str, Any]]] = {}
        all_series: dict[str, dict[str, dict[str, NDArray]]] = {}
        for title, cfg in configs.items():
            print(
                f"[compare] scenario {title}: {args.episodes} held-out episodes of {cfg.horizon * cfg.dt:g} s",
                flush=True,
            )
            name = title if title in SCENARIOS else None  # tuned gains belong to a named scenario without overrides
            tables[title], all_series[title] = evaluate_scenario(cfg, per_scenario[title], labels, args, name)
    except BaseException:
        if not any(out.iterdir()):
            out.rmdir()  # no half-empty results folder after a failed or interrupted evaluation
        raise
    curves = learning_curves(list(dict.fromkeys(model_spec(m, args.which)[0] for m in args.models)))
    write_outputs(out, args, tables, configs, curves)
    if args.plots:
        plot_trajectories(all_series, out / "trajectories.png")
        plot_success(tables, out / "success.png")
        plot_learning_curves(curves, out / "learning_curves.png", tables)
    for title, rows in tables.items():
        print(f"\n## {title}\n" + markdown_table(rows))
    print(f"\nresults written to {out}/ (results.md, results.csv, results.json, trajectories.png, success.png, ...)")
    return out, tables


def main(argv: list[str] | None = None) -> Path:
    args = cli.parse_args(Args, argv, __doc__, validate=check_args)
    return run(args)[0]


if __name__ == "__main__":
    cli.run(main)
