"""Throughput of :mod:`train.rllib` against the number of env runners, measured in one run.

``python -m train.rllib_bench [--samplers vector multi_agent] [--runners 1 2] [--iterations 6] [--out bench.json]``:
for each sampler (``train.rllib --sampler``) and runner count, builds the PPO of ``train.rllib`` (its defaults
unless overridden) on the default scenario with 10 s episodes, runs one warm-up iteration, then times
``--iterations`` training iterations. Prints agent-steps/s of whole iterations (sampling + learning) and of
sampling alone (RLlib's ``env_runner_sampling_timer``), their ratio to the sampler's first runner count, and
the load average before and after (the cores may be shared).
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any

from . import cli, common, rllib


def measure(
    runners: int, iterations: int, envs_per_runner: int, train_batch_size: int, sampler: str = "vector"
) -> dict[str, Any]:
    from ray.rllib.utils.metrics import ENV_RUNNER_SAMPLING_TIMER, TIMERS

    args = rllib.Args(
        override=["max_steps=1000"],
        sampler=sampler,
        num_env_runners=runners,
        num_envs_per_env_runner=envs_per_runner,
        train_batch_size=train_batch_size,
    )
    config = common.make_config(args.scenario, args.override)
    algo = rllib.build_algo_config(args, config).build_algo()
    try:
        algo.train()  # warm-up: actor start, numba compilation, first episodes
        steps, sample_s, wall = 0, 0.0, 0.0
        for _ in range(iterations):
            t = time.perf_counter()
            result = algo.train()
            wall += time.perf_counter() - t
            steps += rllib._iteration_agent_steps(result)
            sample_s += float(result[TIMERS][ENV_RUNNER_SAMPLING_TIMER])
    finally:
        algo.stop()
    return {
        "sampler": sampler,
        "num_env_runners": runners,
        "agent_steps": steps,
        "wall_s": wall,
        "agent_steps_per_s": steps / wall,
        "sampling_agent_steps_per_s": steps / sample_s,
    }


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    p = cli.parser(__name__, __doc__.splitlines()[0])
    p.add_argument(
        "--samplers", nargs="+", default=["vector"], choices=rllib.SAMPLERS, help="train.rllib --sampler values"
    )
    p.add_argument("--runners", type=int, nargs="+", default=[1, 2], help="env-runner counts to measure")
    p.add_argument("--iterations", type=int, default=6, help="timed iterations per runner count")
    p.add_argument("--num-envs-per-env-runner", type=int, default=rllib.Args.num_envs_per_env_runner)
    p.add_argument("--train-batch-size", type=int, default=rllib.Args.train_batch_size, help="agent-steps")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start Ray locally)")
    p.add_argument("--out", default=None, help="write the rows as JSON here (must not exist)")
    a = cli.parse(p, argv)
    if a.out is not None and Path(a.out).exists():
        raise FileExistsError(f"{a.out!r} already exists; refusing to overwrite it")
    common.set_torch_threads(1)
    rllib._ray_init(a.address)
    load0 = os.getloadavg()
    rows = [
        measure(k, a.iterations, a.num_envs_per_env_runner, a.train_batch_size, sampler)
        for sampler in a.samplers
        for k in a.runners
    ]
    load1 = os.getloadavg()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; load average (1/5/15 min)")
    print(f"before {load0[0]:.2f}/{load0[1]:.2f}/{load0[2]:.2f}, after {load1[0]:.2f}/{load1[1]:.2f}/{load1[2]:.2f}")
    print(f"{a.num_envs_per_env_runner} envs per runner, train batch {a.train_batch_size} agent-steps, 10 agents")
    print("| sampler | env runners | agent-steps/s (iteration) | ratio | agent-steps/s (sampling only) | ratio |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        r0 = next(x for x in rows if x["sampler"] == r["sampler"])
        print(
            f"| {r['sampler']} | {r['num_env_runners']} | {r['agent_steps_per_s']:.0f} | "
            f"{r['agent_steps_per_s'] / r0['agent_steps_per_s']:.2f} | {r['sampling_agent_steps_per_s']:.0f} | "
            f"{r['sampling_agent_steps_per_s'] / r0['sampling_agent_steps_per_s']:.2f} |"
        )
    if a.out is not None:
        with open(a.out, "x") as fh:
            json.dump({"load_before": load0, "load_after": load1, "rows": rows}, fh, indent=2)
    return rows


if __name__ == "__main__":
    cli.run(main)
