"""Synchronisation without the graph, measured: the independent regulator against the tuned slew law.

``python scripts/independent_regulation.py [--episodes 100] [--tune-episodes 40] [--scenarios default ring ...]``

Every body turns to ``R = I`` from its own measurements (:mod:`baselines.regulation`): no neighbour is read,
so the formation synchronises whatever the graph. For each scenario its two gains are chosen by a grid
(``K_Q`` x ``K_W``, ranked as the comparisons rank) on the scenario's training episodes
(``train.tune_gains.TUNE_SEED + b``, the streams the laws' gains are tuned on); the regulator with those gains
and the slew law with its tuned gains for the scenario are then run on the scenario's held-out episodes
(``train.evaluate.EVAL_SEED + b``, the comparisons' streams), 95% intervals by rliable.
Prints one table (success at 1 / 0.1 deg, the desired set with rates; median time to 1 deg) and writes it
as JSON with ``--out``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE)]  # this checkout's packages, and scripts/ for results_tables

from results_tables import regulation_markdown  # noqa: E402

from baselines import tuned  # noqa: E402
from baselines.regulation import IndependentRegulationController  # noqa: E402
from train import common  # noqa: E402
from train import evaluate as ev  # noqa: E402
from train.atomic import write_atomic  # noqa: E402
from train.compare_report import provenance  # noqa: E402
from train.tune_gains import TUNE_SEED  # noqa: E402

K_Q = (2.0, 4.0, 6.0, 10.0, 16.0, 25.0)
K_W = (10.0, 20.0, 30.0, 40.0, 60.0, 90.0)
LEADERLESS = ("default", "ring", "lossy_links", "delayed_links", "coarse_sampling", "disturbed_weak_actuators",
              "noisy_biased_sensors")  # fmt: skip


def summary(res: dict) -> dict:
    agg = ev.aggregate(ev.pool([res]))
    keys = ("success_1deg", "success_0.1deg", "median_time_to_1deg_s", "median_time_to_0.1deg_s", "mean_return")
    return {k: agg[k] for k in keys} | {k + "_ci": list(agg[k + "_ci"]) for k in keys[:4]}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=100, help="held-out episodes per scenario")
    p.add_argument("--tune-episodes", type=int, default=40, help="training episodes per grid point")
    p.add_argument("--scenarios", nargs="*", default=list(LEADERLESS), help="leaderless scenarios to compare on")
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here (must not exist)")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.tune_episodes < 1:
        p.error(f"--episodes and --tune-episodes must be >= 1, got {a.episodes}, {a.tune_episodes}")
    if a.out is not None and a.out.exists():
        p.error(f"--out {a.out} exists; give a new path")
    configs = {name: common.make_config(name, []) for name in a.scenarios}
    for name, config in configs.items():
        if config.leader_follower:
            p.error(f"scenario {name!r} is leader-follower: the regulator is for leaderless ones")
    t0 = time.perf_counter()
    rows = []
    for name, config in configs.items():
        grid = []
        for k_q, k_w in itertools.product(K_Q, K_W):
            law = IndependentRegulationController(config, k_q=k_q, k_w=k_w, n_envs=a.tune_episodes)
            grid.append(
                ({"k_q": k_q, "k_w": k_w}, ev.point_estimates(ev.rollout(law, config, a.tune_episodes, TUNE_SEED)))
            )
        gains, best = min(grid, key=lambda g: ev.rank_key(g[1]))
        print(
            f"{name}: grid {len(K_Q)} x {len(K_W)} on {a.tune_episodes} training episodes: k_q {gains['k_q']:g} N m, "
            f"k_w {gains['k_w']:g} 1/s ({best['success_0.1deg']:.0%} at 0.1 deg, "
            f"{best['median_time_to_1deg_s']:.2f} s to 1 deg)",
            flush=True,
        )
        law = IndependentRegulationController(config, n_envs=a.episodes, **gains)
        reg = summary(ev.rollout(law, config, a.episodes))
        slew_params = tuned.tuned_params("slew", name)
        sl = summary(ev.rollout(tuned.make_law("slew", config, slew_params, n_envs=a.episodes), config, a.episodes))
        rows.append(
            {
                "scenario": name,
                "gains": gains,
                "grid": [{**g, **s} for g, s in grid],
                "regulation": reg,
                "slew_tuned": sl,
                "slew_params": slew_params,
            }
        )
    wall = time.perf_counter() - t0
    print("\n" + regulation_markdown(rows))
    print(
        f"({a.episodes} held-out episodes per scenario; success at 1 deg / 0.1 deg / median time to 1 deg "
        f"[95% interval]; {wall:.0f} s)",
        flush=True,
    )
    if a.out is not None:
        out = {
            "provenance": provenance(),
            "grid_k_q": list(K_Q),
            "grid_k_w": list(K_W),
            "rows": rows,
            "episodes": a.episodes,
            "tune_episodes": a.tune_episodes,
            "tune_seed": TUNE_SEED,
            "eval_seed": ev.EVAL_SEED,
            "wall_s": wall,
        }
        write_atomic(a.out, lambda fh: json.dump(out, fh, indent=1, default=float), overwrite=False)


if __name__ == "__main__":
    main()
