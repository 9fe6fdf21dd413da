"""The main job: train a default PPO for a few minutes on the default scenario, then compare it with
the paper's velocity-free controller, zero torque and the rate-feedback reference.

``python -m train.main [--minutes 4] [--episodes 20] [--seed 1]``: prints the comparison table and
where the run folder (``runs/``) and the results folder (``results/``) went. Training uses the
:mod:`train.ppo` defaults (see the README for why) on 10 s episodes of the default scenario; the
comparison runs the scenario's full 40 s episodes.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import compare, ppo


def main(argv: list[str] | None = None) -> tuple[Path, Path]:
    p = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    p.add_argument("--minutes", type=float, default=4.0, help="training wall-time budget [min]")
    p.add_argument("--total-timesteps", type=int, default=5_000_000, help="agent-step cap of the training")
    p.add_argument("--episodes", type=int, default=20, help="comparison episodes")
    p.add_argument("--seed", type=int, default=1, help="training seed")
    p.add_argument("--train-max-steps", type=int, default=1000, help="training episode length [control periods]")
    p.add_argument("--runs-root", default="runs")
    p.add_argument("--results-root", default="results")
    p.add_argument("--progress-bar", action=argparse.BooleanOptionalAction, default=True)
    a = p.parse_args(argv)
    t0 = time.time()
    print(f"[main] training PPO on the default scenario for up to {a.minutes:g} min ...", flush=True)
    run = ppo.main(
        [
            "--scenario",
            "default",
            "--override",
            f"max_steps={a.train_max_steps}",
            "--total-timesteps",
            str(a.total_timesteps),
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
    print(f"[main] comparing on {a.episodes} episodes of the default scenario (40 s each) ...", flush=True)
    out = compare.main(
        ["--scenario", "default", "--episodes", str(a.episodes), "--models", str(run), "--out-root", a.results_root]
    )
    print(f"[main] training {t1 - t0:.0f} s, comparison {time.time() - t1:.0f} s")
    print(f"[main] run folder:     {run}/  (tensorboard --logdir {run}/tb)")
    print(f"[main] results folder: {out}/  (results.md, learning_curves.png, trajectories.png)")
    return run, out


if __name__ == "__main__":
    main(sys.argv[1:])
