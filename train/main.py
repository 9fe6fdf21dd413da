"""The main job: train PPO with the synchronising recipe for a few minutes on the default scenario, then
compare it on held-out initial conditions with the paper's velocity-free law, the differentiated laws,
zero torque and the rate-feedback reference.

``python -m train.main [--minutes 5] [--episodes 100] [--seed 1]``: prints the ranked table and where the
run folder (``runs/``) and the results folder (``results/``) went. The recipe (see docs/training.md for
the ablations behind it): ``train.ppo --error-scaling --override w_precision=1 --log-std-init -2`` on 10 s
training episodes; the comparison runs the scenario's full 40 s episodes with the paper's quadratic reward.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import compare, ppo

RECIPE = ["--error-scaling", "--log-std-init", "-2"]
"""The training recipe's flags beside the precision reward override (``w_precision=1``)."""


def main(argv: list[str] | None = None) -> tuple[Path, Path]:
    p = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    p.add_argument("--minutes", type=float, default=5.0, help="training wall-time budget [min]")
    p.add_argument("--total-timesteps", type=float, default=10_000_000, help="agent-step cap of the training")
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
    print(f"[main] training PPO on the default scenario for up to {a.minutes:g} min ...", flush=True)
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
    out = compare.main(["--episodes", str(a.episodes), "--models", str(run), "--out-root", a.results_root])
    print(f"[main] training {t1 - t0:.0f} s, comparison {time.time() - t1:.0f} s")
    print(f"[main] run folder:     {run}/  (.venv/bin/tensorboard --logdir {run}/tb)")
    print(f"[main] results folder: {out}/  (results.md, trajectories.png, success.png, learning_curves.png)")
    return run, out


if __name__ == "__main__":
    main(sys.argv[1:])
