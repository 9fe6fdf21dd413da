"""The main job: train a velocity-free policy for a few minutes on the default scenario, then compare it
on held-out initial conditions with every analytic law (at the paper's gains and tuned), the plant limit and
zero torque.

``python -m train.main [--episodes 100] [--seed 1]``: prints the ranked table and where the run folder
(``runs/``) and the results folder (``results/``) went. The recipe: ``train.ppo --error-scaling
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
import sys
import time
from pathlib import Path

from . import compare, ppo

RECIPE = ["--error-scaling", "--log-std-init", "-2", "--residual", "slew_tuned"]
"""The training recipe's flags beside the precision reward override (``w_precision=1``)."""


def main(argv: list[str] | None = None) -> tuple[Path, Path]:
    p = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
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
    p.add_argument("--runs-root", default="runs")
    p.add_argument("--results-root", default="results")
    p.add_argument("--progress-bar", action=argparse.BooleanOptionalAction, default=True)
    a = p.parse_args(argv)
    if not a.minutes > 0:
        p.error(f"--minutes must be positive, got {a.minutes}")
    if a.episodes < 1:
        p.error(f"--episodes must be >= 1, got {a.episodes}")
    t0 = time.time()
    print(
        f"[main] training on the default scenario: {int(a.total_timesteps):,} agent-steps of PPO on a residual "
        "of the tuned slew law ...",
        flush=True,
    )
    run = ppo.main(
        [
            "--scenario",
            "default",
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
            "--progress-bar",
            str(a.progress_bar),
        ]
    )
    t1 = time.time()
    print(f"[main] comparing on {a.episodes} held-out episodes of the default scenario (40 s each) ...", flush=True)
    models = [f"{run}{compare.SPEC_SEP}best"]
    out = compare.main(["--episodes", str(a.episodes), "--models", *models, "--out-root", a.results_root])
    print(f"[main] training {t1 - t0:.0f} s, comparison {time.time() - t1:.0f} s")
    print(f"[main] run folder:     {run}/  (.venv/bin/tensorboard --logdir {run}/tb)")
    print(f"[main] results folder: {out}/  (results.md, trajectories.png, success.png, learning_curves.png)")
    return run, out


if __name__ == "__main__":
    main(sys.argv[1:])
