"""Cost of the adaptive RK4 substeps by spin rate: ``python scripts/adaptive_cost.py``.

Default scenario, 64 copies x 10 agents, torque-free bodies all spinning at one rate (``max_rate``
raised to 2000 rad/s so that none terminates), numba path: agent-steps per CPU second, the mean
substeps per body and control period, and the ratio to the rate of an ordinary episode (0.15 rad/s),
all measured in one run (best of 5 windows each). Then the rates the standard benchmark's workload
(``benchmarks/benchmark.py``: a zero-mean pool of 64 random full-scale actions, cycled) reaches over
one default episode of 64 copies, and the share of its agent-steps that need more than one substep.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.getcwd())

from quatsync_env import SyncConfig, dynamics  # noqa: E402
from quatsync_env.core import Simulator  # noqa: E402

RATES = (0.15, 5.0, 10.0, 20.0, 50.0, 100.0, 1000.0)


def rate_of(sim: Simulator, rate: float, steps: int = 20, windows: int = 5) -> float:
    rng = np.random.default_rng(0)
    d = rng.standard_normal((sim.n_envs, sim.n_agents, 3))
    omega = rate * d / np.linalg.norm(d, axis=-1, keepdims=True)
    act = np.zeros((sim.n_envs, sim.n_agents, 3))
    best = 0.0
    for _ in range(windows):
        sim.set_state(omega=omega)
        t0 = time.process_time()
        for _ in range(steps):
            sim.step(act)
        best = max(best, steps * sim.n_envs * sim.n_agents / (time.process_time() - t0))
    return best


def main() -> None:
    cfg = SyncConfig(max_rate=2000.0)
    sim = Simulator(cfg, n_envs=64)
    sim.reset(seed=0)
    sim.step(np.zeros((64, 10, 3)))  # compile
    res = {}
    for r in RATES:
        steps = 200 if r < 50 else (40 if r < 500 else 5)
        res[r] = rate_of(sim, r, steps)
    base = res[RATES[0]]
    print("| rate [rad/s] | substeps per body | agent-steps/s | cost per agent-step vs 0.15 rad/s |")
    print("|---|---|---|---|")
    for r in RATES:
        n = dynamics.substep_counts(np.array([[r, 0.0, 0.0]]), np.zeros((1, 3)), *cfg.substep_rule, cfg.substeps)[0]
        print(f"| {r:g} | {n} | {res[r]:,.0f} | {base / res[r]:.2f} |")


def benchmark_workload() -> None:
    from benchmarks.benchmark import antithetic_pool

    cfg = SyncConfig()
    sim = Simulator(cfg, n_envs=64)
    sim.reset(seed=0)
    pool = antithetic_pool(np.random.default_rng(2), (64, cfg.n_agents, 3), 64)
    more, peaks = [], []
    for k in range(cfg.horizon):
        torque = cfg.max_torque * pool[k % len(pool)]
        more.append((dynamics.substep_counts(sim.omega, torque, *cfg.substep_rule, cfg.substeps) > 1).mean())
        peaks.append(np.linalg.norm(sim.omega, axis=-1).max())
        sim.step(pool[k % len(pool)])
    print(
        f"benchmark workload, one episode of 64 copies: peak rate {max(peaks):.1f} rad/s (median over steps "
        f"{np.median(peaks):.1f}), agent-steps with more than one substep {100 * np.mean(more):.1f} %"
    )


if __name__ == "__main__":
    main()
    benchmark_workload()
