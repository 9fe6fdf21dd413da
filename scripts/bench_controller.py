"""Cost of the analytic controllers per agent-step against the simulator step, in one run.

``python scripts/bench_controller.py [--copies 1024] [--agents 10] [--budget 0.5] [--repeats 5]``

Prints ns per agent-step (process CPU time, the best of ``--repeats`` windows of about ``--budget`` s,
the windows of all entries interleaved round by round) of ``Simulator(SyncConfig(...), B).step`` and of
``act_batch`` of :class:`baselines.VelocityFreeController` (leaderless and leader-follower) and of
:class:`baselines.DifferentiatedRateController`, and each controller's ratio to the simulator step of
the same mode. The machine may be shared: trust the ratios, which come from the same run.
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Callable

import numpy as np

from baselines import DifferentiatedRateController, RepeatedEigenvalueWarning, VelocityFreeController
from quatsync_env.config import SyncConfig
from quatsync_env.core import Simulator


def _window(fn: Callable[[], object], budget: float) -> float:
    """Seconds of process CPU time per call over one window of about ``budget`` seconds."""
    k, t0 = 0, time.process_time()
    while True:
        fn()
        k += 1
        t = time.process_time() - t0
        if t >= budget:
            return t / k


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--copies", type=int, default=1024, help="environment copies B")
    p.add_argument("--agents", type=int, default=10, help="agents N (the paper tree at 10, else a path)")
    p.add_argument("--budget", type=float, default=0.5, help="seconds per timed window")
    p.add_argument("--repeats", type=int, default=5, help="windows per entry (the best counts)")
    a = p.parse_args(argv)
    b, n = a.copies, a.agents
    entries: dict[str, Callable[[], object]] = {}
    for mode in ("leaderless", "leader_follower"):
        cfg = SyncConfig(n_agents=n, mode=mode, max_steps=10**9)  # no truncation while timing
        sim = Simulator(cfg, b)
        obs = sim.reset(seed=0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RepeatedEigenvalueWarning)
            vf = VelocityFreeController(cfg, n_envs=b)
            dr = DifferentiatedRateController(cfg, filter_time=0.05, n_envs=b)
        act = vf.act_batch(obs)
        for _ in range(50):  # leave the initial transient: observations of a moving network
            obs, _, _, _ = sim.step(act)
            act = vf.act_batch(obs)
        frozen = obs.copy()
        zeros = np.zeros((b, n, 3))  # zero torque: the bodies keep their rates, the step's cost stays put
        entries[f"simulator step ({mode})"] = lambda sim=sim, z=zeros: sim.step(z)
        entries[f"VelocityFreeController.act_batch ({mode})"] = lambda c=vf, o=frozen: c.act_batch(o)
        entries[f"DifferentiatedRateController.act_batch ({mode})"] = lambda c=dr, o=frozen: c.act_batch(o)
    for fn in entries.values():  # warm up (compilation, caches)
        fn()
    best = dict.fromkeys(entries, np.inf)
    for _ in range(a.repeats):
        for name, fn in entries.items():
            best[name] = min(best[name], _window(fn, a.budget))
    ns = {k: v * 1e9 / (b * n) for k, v in best.items()}
    print(f"B = {b}, N = {n}: ns per agent-step (process CPU time, best of {a.repeats} windows of {a.budget:g} s)")
    for name, v in ns.items():
        mode = name[name.index("(") + 1 : -1]
        ratio = "" if name.startswith("simulator") else f"   {v / ns[f'simulator step ({mode})']:.2f} x step"
        print(f"  {name:<58} {v:8.1f}{ratio}")


if __name__ == "__main__":
    main()
