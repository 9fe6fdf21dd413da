"""Policy inference per agent-step: a learned PPO policy (LoadedPolicy) against the simulator step and the
paper's controller, in one run (ratios are what to trust on a shared machine).

``python scripts/bench_inference.py [--run RUN_FOLDER] [--copies 100]``: without ``--run`` it trains a tiny PPO
(error scaling, 128x128 MLP, one update) in a temporary folder. Prints ns per agent-step (process CPU time),
with torch on one thread (LoadedPolicy's default) and on torch's default thread count.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings

import numpy as np


def per_agent_step(fn, n_agent_steps: int, seconds: float = 1.0) -> float:
    fn()  # warm up
    best = float("inf")
    for _ in range(3):
        k, t0 = 0, time.process_time()
        while time.process_time() - t0 < seconds / 3:
            fn()
            k += 1
        best = min(best, (time.process_time() - t0) / (k * n_agent_steps))
    return best * 1e9


def main() -> None:
    import torch

    default_threads = torch.get_num_threads()  # before anything sets it
    from baselines import VelocityFreeController
    from quatsync_env.core import Simulator
    from train import common, ppo
    from train.policy import LoadedPolicy

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", help="a train.ppo run folder (default: train a tiny one)")
    p.add_argument("--copies", type=int, default=100)
    a = p.parse_args()
    run = a.run
    if run is None:
        tmp = tempfile.mkdtemp()
        run = str(
            ppo.main(
                ["--error-scaling", "--total-timesteps", "1", "--eval-freq", "0", "--progress-bar", "false"]
                + ["--runs-root", tmp]
            )
        )
    cfg = common.SyncConfig.from_dict(common.read_config_json(run)["sync_config"])
    B, N = a.copies, cfg.n_agents
    sim = Simulator(cfg, B)
    obs = sim.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ctrl = VelocityFreeController(cfg, n_envs=B)
    zeros = np.zeros((B, N, 3))
    rows = {"simulator step": per_agent_step(lambda: sim.step(zeros), B * N)}
    rows["paper's controller act_batch"] = per_agent_step(lambda: ctrl.act_batch(obs), B * N)
    pol = LoadedPolicy(run, which="final", n_envs=B, torch_threads=1)
    rows["LoadedPolicy.act_batch, 1 torch thread"] = per_agent_step(lambda: pol.act_batch(obs), B * N)
    torch.set_num_threads(default_threads)
    rows[f"LoadedPolicy.act_batch, {default_threads} torch threads"] = per_agent_step(lambda: pol.act_batch(obs), B * N)
    base = rows["simulator step"]
    print(f"B = {B} copies x N = {N} agents; process CPU time; run {run}")
    print(f"{'what':<42} {'ns per agent-step':>18} {'/ simulator step':>17}")
    for k, v in rows.items():
        print(f"{k:<42} {v:>18,.0f} {v / base:>17.1f}")


if __name__ == "__main__":
    main()
