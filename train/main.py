"""The main job: train a velocity-free policy for a few minutes on the default scenario, then compare it
on held-out initial conditions with every analytic law (at the paper's gains and tuned), the plant limit and
zero torque.

``python -m train.main [--scenario NAME] [--episodes 100] [--seed 1]``: prints the ranked table and where the run
folder (``runs/``) and the results folder (``results/``) went. ``--scenario`` trains and compares on another named
scenario (``--list-scenarios``; it needs the slew law's tuned gains for that scenario, which every scenario but the
paper's two has, ``baselines/tuned_gains.json``). The recipe: ``train.ppo --error-scaling
--log-std-init -2 --residual slew_tuned --override w_precision=1`` on 10 s training episodes: PPO learns a
correction of the slew law (:mod:`baselines.saturated`) with the default scenario's tuned gains (residual
RL), scaled by the error scale so that it fades as the formation settles; 1 M agent-steps. The table shows
the run's best model (by its evaluation return) beside the slew law it corrects, its start (the final
model: ``python -m train.compare --models RUN::final``).
The step cap, not the wall-time cap ``--minutes``, ends the training, so a slow machine trains as long as a
fast one; the result repeats bit for bit on one machine, but PPO's path can differ with another CPU's rounding
(README). The comparison runs the scenario's full 40 s episodes with the paper's quadratic reward.

The earlier recipe (behaviour cloning + DAgger from the untuned differentiated law, then PPO:
``--pretrain diff``) reached 0.1 deg but took 11.7 s to 1 deg, and its PPO stage was seed-fragile
(docs/training.md).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from . import cli, compare, ppo

RECIPE = ["--error-scaling", "--log-std-init", "-2", "--residual", "slew_tuned"]
"""The training recipe's flags beside the precision reward override (``w_precision=1``)."""


def scenarios_with_base() -> list[str]:
    """The named scenarios the recipe can train on: those with tuned gains of the slew law (its residual base)."""
    from baselines.tuned import tuned_entry
    from quatsync_env.scenarios import SCENARIOS

    return [s for s in SCENARIOS if tuned_entry("slew", s) is not None]


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser(__name__, " ".join(__doc__.split("\n\n")[0].split()))
    p.add_argument(
        "--scenario",
        default="default",
        help="named scenario to train and compare on (one with the slew law's tuned gains; --list-scenarios)",
    )
    p.add_argument(
        "--list-scenarios", action="store_true", help="print the scenarios the recipe can train on, and exit"
    )
    p.add_argument(
        "--minutes",
        type=float,
        default=10.0,
        help="wall-time cap of the training [min] (a safety net: the budget is the step cap)",
    )
    p.add_argument("--total-timesteps", type=float, default=1_000_000, help="agent-step cap of the PPO phase")
    p.add_argument("--episodes", type=int, default=100, help="held-out comparison episodes")
    p.add_argument("--seed", type=int, default=1, help="training seed")
    p.add_argument("--train-max-steps", type=int, default=1000, help="training episode length [control periods]")
    p.add_argument("--runs-root", default="runs", help="parent of the run folder")
    p.add_argument("--results-root", default="results", help="parent of the results folder")
    p.add_argument(
        "--progress-bar",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="a progress bar when the output is a terminal (else progress lines)",
    )
    return p


def main(argv: list[str] | None = None) -> tuple[Path, Path] | None:
    p = build_parser()
    a = cli.parse(p, argv)
    if a.list_scenarios:
        lines = cli.scenario_lines().splitlines()
        ok = set(scenarios_with_base())
        print("\n".join(line for line in lines if line.split(":", 1)[0].strip() in ok))
        return None
    if not a.minutes > 0:
        p.error(f"--minutes must be positive, got {a.minutes}")
    if a.episodes < 1:
        p.error(f"--episodes must be >= 1, got {a.episodes}")
    if not (a.total_timesteps >= 1 and float(a.total_timesteps).is_integer()):
        p.error(f"--total-timesteps must be a positive integer, got {a.total_timesteps}")
    ok = scenarios_with_base()
    if a.scenario not in ok:
        p.error(
            f"--scenario {a.scenario!r}: the recipe trains a residual of the slew law with the gains tuned for the "
            f"scenario, and there are none for it; scenarios with tuned gains: {', '.join(ok)}"
        )
    t0 = time.time()
    print(
        f"[main] training on the {a.scenario} scenario: {int(a.total_timesteps):,} agent-steps of PPO on a residual "
        "of the tuned slew law ...",
        flush=True,
    )
    run = ppo.main(
        [
            "--scenario",
            a.scenario,
            "--override",
            f"max_steps={a.train_max_steps}",
            "w_precision=1",
            *RECIPE,
            "--total-timesteps",
            str(int(a.total_timesteps)),
            "--max-minutes",
            str(a.minutes),
            "--seed",
            str(a.seed),
            "--runs-root",
            a.runs_root,
            "--progress-bar" if a.progress_bar else "--no-progress-bar",
        ]
    )
    t1 = time.time()
    print(f"[main] comparing on {a.episodes} held-out episodes of the {a.scenario} scenario ...", flush=True)
    # RUN alone: its best model by the periodic evaluation, or its final one when the budget is below --eval-freq
    out = compare.main(["--episodes", str(a.episodes), "--models", str(run), "--out-root", a.results_root])
    print(f"[main] training {t1 - t0:.0f} s, comparison {time.time() - t1:.0f} s")
    print(f"[main] run folder:     {run}/  (.venv/bin/tensorboard --logdir {run}/tb)")
    print(f"[main] results folder: {out}/  (results.md, trajectories.png, success.png, learning_curves.png)")
    return run, out


if __name__ == "__main__":
    cli.run(main)
