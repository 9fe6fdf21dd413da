"""Tune every analytic law on every named scenario: ``python -m train.tune_gains``.

For each (scenario, law) pair, an Optuna TPE search (seeded, so a rerun gives the same gains) over the
law's parameters (:mod:`baselines.tuned`; log-uniform ranges below) minimises, on ``--episodes``
*training* initial conditions (generator seeds ``--seed + b``, below the held-out streams of
:mod:`train.evaluate`),

    objective = median time to 0.1 deg  +  2 H (1 - success at 0.1 deg)  +  2 H (1 - success at 1 deg)

with the convention of :mod:`train.evaluate` (the desired set: attitudes and rates; ``H`` the horizon
[s], a time that never comes counting ``2 H``): success is the constraint, time to 0.1 deg the aim. The
law's untuned parameters are the first trial (moved to the edge of a range they lie outside of, as a
``filter_time`` of 0 for a log-uniform range), so the tuned row is never worse than that start on the
search episodes. Results are written, with the command, budget and seeds, into
``baselines/tuned_gains.json`` (updated in place under a file lock, one pair at a time, so several
processes can tune different scenarios at once).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import platform
import subprocess
import time
import warnings
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from baselines import tuned
from quatsync_env.scenarios import SCENARIOS, make_scenario

from . import atomic, cli
from . import evaluate as ev

TUNE_SEED = 50_000_000
"""Generator seeds of the search's initial conditions: ``TUNE_SEED + b`` (training streams, not held out)."""

SCENARIO_SET = (
    "default",
    "default_leader_follower",
    "coarse_sampling",
    "delayed_links",
    "lossy_links",
    "ring",
    "rotating_reference",
    "disturbed_weak_actuators",
    "noisy_biased_sensors",
)

RANGES: dict[str, tuple[float, float]] = {
    "k_q": (1e-3, 20.0),
    "k_p": (1e-3, 10.0),
    "k_1": (1e-3, 20.0),
    "k_w": (1e-3, 5.0),
    "filter_time": (2e-3, 0.5),
    "k_e": (0.1, 50.0),
    "a_c": (0.1, 300.0),
    "slew_k_w": (1.0, 95.0),
    "k_d": (0.1, 10.0),
    "dob_k_w": (5.0, 150.0),
    "l_w": (0.5, 1.99),
    "t_d": (0.05, 5.0),
    "regulation_k_w": (0.1, 150.0),
}
"""Log-uniform search ranges (the slew laws' ``k_w`` is a rate-loop gain in 1/s: ``slew_k_w``; with the
disturbance observer up to past the dead-beat ``1 / dt``: ``dob_k_w``; the regulator's ``k_w`` is in 1/s too:
``regulation_k_w``)."""

EXTRA_STARTS: dict[str, list[dict[str, float]]] = {
    "diff_raw": [{"k_q": 4.0, "k_w": 0.5}, {"k_q": 1.2, "k_w": 0.274}],
    "rate_ref": [{"k_q": 4.0, "k_w": 0.5}],
    "slew": [{"k_e": 15.0, "a_c": 5.0, "k_w": 40.0}],
    "slew_dob": [{"k_e": 3.0, "a_c": 1.5}],
    "slew_ff": [{"k_e": 22.0, "a_c": 56.0, "k_w": 15.5, "k_d": 2.57}],
    "regulation": [{"k_q": 4.0, "k_w": 20.0}, {"k_q": 2.0, "k_w": 20.0}, {"k_q": 2.0, "k_w": 60.0}],
}
"""Further starting trials besides the untuned parameters (a plain grid's best points)."""


def objective_value(res: dict[str, np.ndarray], horizon_s: float) -> float:
    """The search objective of one evaluation (module docstring); smaller is better."""
    t = np.where(np.isfinite(res["time_to_0.1deg_s"]), res["time_to_0.1deg_s"], 2.0 * horizon_s)
    miss = (1.0 - res["success_0.1deg"].mean()) + (1.0 - res["success_1deg"].mean())
    return float(np.median(t) + 2.0 * horizon_s * miss)


def search_space(law: str, config: Any) -> list[str]:
    keys = [k for k in tuned.law_keys(law, config) if k != "ff_max"]  # a bound the designer knows, not tuned
    if (
        (law in tuned.SLEW_LAWS or law == "regulation")
        and "filter_time" in keys
        and config.measurement_noise_std == 0.0
    ):
        keys.remove("filter_time")  # no noise: nothing to filter
    return keys


def _range(law: str, key: str) -> tuple[float, float]:
    if key == "k_w" and law in tuned.SLEW_LAWS:
        return RANGES["dob_k_w" if law == "slew_dob" else "slew_k_w"]
    if key == "k_w" and law == "regulation":
        return RANGES["regulation_k_w"]
    return RANGES[key]


def _suggest(trial: Any, law: str, key: str) -> float:
    lo, hi = _range(law, key)
    return trial.suggest_float(key, lo, hi, log=True)


def evaluate_params(law: str, config: Any, params: dict[str, float], episodes: int, seed: int) -> dict[str, Any]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the paper's repeated-eigenvalue warning, and overflow in diverging runs
        try:
            pol = tuned.make_law(law, config, params, n_envs=episodes)
            res = ev.rollout(pol, tuned.config_for(law, config), episodes, seed)
        except (ValueError, FloatingPointError, OverflowError) as exc:  # a diverging trial (max_rate) is a loss
            return {"objective": math.inf, "error": str(exc)}
    horizon = config.horizon * config.dt
    return {
        "objective": objective_value(res, horizon),
        "success_1deg": float(res["success_1deg"].mean()),
        "success_0.1deg": float(res["success_0.1deg"].mean()),
        "median_time_to_1deg_s": float(np.median(res["time_to_1deg_s"])),
        "median_time_to_0.1deg_s": float(np.median(res["time_to_0.1deg_s"])),
        "saturation": float(res["saturation"].mean()),
    }


def tune(scenario: str, law: str, trials: int, episodes: int, seed: int, sampler_seed: int = 0) -> dict[str, Any]:
    """Search law ``law`` on ``scenario``; returns the record written to the tuned-gains file."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    config = make_scenario(scenario)
    keys = search_space(law, config)
    base = tuned.default_params(law, config)
    study = optuna.create_study(sampler=optuna.samplers.TPESampler(seed=sampler_seed, n_startup_trials=8))

    def in_range(k: str, v: float) -> float:  # a start outside the search range (filter_time 0) at its edge
        lo, hi = _range(law, k)
        return min(max(v, lo), hi)

    first = {k: in_range(k, base[k]) for k in keys}
    starts = [first] + [{**first, **{k: v for k, v in s.items() if k in keys}} for s in EXTRA_STARTS.get(law, [])]
    for s in starts:
        study.enqueue_trial(s, skip_if_exists=True)
    evals: dict[int, dict[str, Any]] = {}

    def objective(trial: Any) -> float:
        params = {k: _suggest(trial, law, k) for k in keys}
        params.update({k: v for k, v in base.items() if k not in keys})
        r = evaluate_params(law, config, params, episodes, seed)
        evals[trial.number] = {"params": params, **r}
        return r["objective"] if math.isfinite(r["objective"]) else 1e9

    t0 = time.time()
    study.optimize(objective, n_trials=trials)
    best = evals[study.best_trial.number]
    untuned = evals[0]
    return {
        "params": best["params"],
        "search": {k: v for k, v in best.items() if k != "params"},
        "untuned": {"params": untuned["params"], **{k: v for k, v in untuned.items() if k != "params"}},
        "budget": {"trials": trials, "episodes": episodes, "seed": seed, "sampler": f"TPE(seed={sampler_seed})"},
        "wall_s": round(time.time() - t0, 1),
    }


@contextlib.contextmanager
def _locked(path: Path):
    lock = path.with_name("." + path.name + ".lock")
    with open(lock, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def record(path: Path, scenario: str, law: str, entry: dict[str, Any], command: str) -> None:
    """Write one (scenario, law) entry into the tuned-gains file (read-modify-write under a lock)."""
    with _locked(path):
        data = json.loads(path.read_text()) if path.exists() else {}
        data.setdefault("about", "tuned gains of the analytic laws: python -m train.tune_gains --help")
        data.setdefault("scenarios", {})
        entry = {**entry, "command": command, "commit": _commit(), "machine": platform.machine()}
        entry["date"] = datetime.now(UTC).strftime("%Y-%m-%d")
        data["scenarios"].setdefault(scenario, {})[law] = entry
        atomic.write_atomic(path, lambda fh: fh.write(json.dumps(data, indent=1, sort_keys=True) + "\n"))


def main(argv: list[str] | None = None) -> Path:
    p = cli.parser(__name__, __doc__.splitlines()[0])
    p.add_argument("--scenarios", nargs="+", default=list(SCENARIO_SET), help="named scenarios")
    p.add_argument("--laws", nargs="+", default=list(tuned.LAWS), help=f"laws, of {list(tuned.LAWS)}")
    p.add_argument("--trials", type=int, default=40, help="search trials per scenario and law")
    p.add_argument("--episodes", type=int, default=12, help="training initial conditions per trial")
    p.add_argument(
        "--seed", type=int, default=TUNE_SEED, help="generator seed of the search episodes (copy b: seed + b)"
    )
    p.add_argument("--out", default=str(tuned.TUNED_FILE), help="the tuned-gains file to update")
    a = cli.parse(p, argv)
    bad = [s for s in a.scenarios if s not in SCENARIOS]
    if bad:
        p.error(f"unknown scenario(s) {bad}; expected some of {sorted(SCENARIOS)}")
    bad = [s for s in a.laws if s not in tuned.LAWS]
    if bad:
        p.error(f"unknown law(s) {bad}; expected some of {sorted(tuned.LAWS)}")
    if a.trials < 1 or a.episodes < 1:
        p.error(f"--trials and --episodes must be >= 1, got {a.trials} and {a.episodes}")
    try:
        ev.check_training_seed(a.seed)
        ev.check_training_seed(a.seed + a.episodes - 1)
    except ValueError as exc:
        p.error(str(exc))
    out = Path(a.out)
    for scenario in a.scenarios:
        for law in a.laws:
            if not tuned.applies(law, make_scenario(scenario)):
                need = "leaderless" if tuned.LAWS[law].leaderless_only else "leader-follower"
                print(f"[tune] {scenario} {law}: skipped (the law needs a {need} scenario)", flush=True)
                continue
            command = f"python -m train.tune_gains --scenarios {scenario} --laws {law} --trials {a.trials} "
            command += f"--episodes {a.episodes} --seed {a.seed}"
            entry = tune(scenario, law, a.trials, a.episodes, a.seed)
            record(out, scenario, law, entry, command)
            s = entry["search"]
            print(
                f"[tune] {scenario} {law}: {entry['params']} -> success {100 * s.get('success_1deg', 0):.0f}% / "
                f"{100 * s.get('success_0.1deg', 0):.0f}%, t(1 deg) {s.get('median_time_to_1deg_s', math.inf):.2f} s, "
                f"t(0.1 deg) {s.get('median_time_to_0.1deg_s', math.inf):.2f} s (untuned objective "
                f"{entry['untuned']['objective']:.2f}, tuned {s['objective']:.2f}; {entry['wall_s']:.0f} s)",
                flush=True,
            )
    return out


if __name__ == "__main__":
    cli.run(main)
