"""Agent-steps/s of the MARL library paths, in one run: ``python -m benchmarks.libraries`` (repo root).

Needs the ``torchrl`` and ``benchmarl`` extras (SB3 from ``train``); RLlib, which lives in its own venv, is
measured by ``train.rllib_bench`` in a subprocess of that venv's interpreter (``--rllib-python``). Every
entry runs in turn (never two at once), with torch on one thread, on the default scenario (N = 10) with
``--max-steps`` episodes; rates are agent-steps (env-steps x N) per wall second, after a warm-up batch:

- ``torchrl collect``: TorchRL's ``Collector`` with the MAPPO policy of :mod:`train.torchrl_mappo` (no
  learning), on the former env (``PettingZooWrapper`` over one parallel env, one copy) and on the batched
  :class:`train.torchrl_env.QuatSyncTorchEnv` (``--copies`` copies, one simulator step for all);
- ``torchrl mappo``: whole iterations of :func:`train.torchrl_mappo.train` (collection + PPO epochs), the
  same trainer on each env;
- ``benchmarl mappo``: whole iterations of a BenchMARL MAPPO experiment of :mod:`train.benchmarl_task`
  (BenchMARL's ``SerialEnv`` of former envs, or the batched env as it is), and its collection alone
  (BenchMARL's collection timer);
- ``sb3 ppo``: SB3's PPO on :class:`train.vec_env.QuatSyncVecEnv` with ``train.rllib``'s batch (10,240
  agent-steps, minibatch 1,024, 5 epochs, 128-128 tanh), whole iterations;
- ``rllib ppo``: ``train.rllib_bench`` (1 and 2 env runners, 16 copies each), whole iterations and sampling
  alone, with both samplers of ``train.rllib``: ``vector`` (each runner's copies in one batched simulator, as
  copies x agents single-agent slots) and ``multi_agent`` (RLlib's ``MultiAgentEnv``, one copy at a time).

The machine may be shared: the load average before and after is printed, and ratios are meaningful only
between rows of the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
N_AGENTS = 10


def _config(max_steps: int):
    from train.common import make_config

    return make_config("default", [f"max_steps={max_steps}"])


def torchrl_collect(batched: bool, copies: int, frames: int, batches: int, max_steps: int) -> dict[str, Any]:
    import torch
    from torchrl.collectors import Collector

    from train import torchrl_mappo
    from train.torchrl_env import make_pettingzoo_torchrl_env, make_torchrl_env

    config = _config(max_steps)
    torch.manual_seed(0)
    env = make_torchrl_env(config, seed=0, num_envs=copies) if batched else make_pettingzoo_torchrl_env(config, seed=0)
    policy, _ = torchrl_mappo.build_modules(env, "state")
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames * (batches + 1), device="cpu")
    it = iter(collector)
    next(it)  # warm-up
    t = time.perf_counter()
    n = sum(next(it).numel() for _ in range(batches))
    wall = time.perf_counter() - t
    collector.shutdown()
    return {"agent_steps": n * N_AGENTS, "wall_s": wall}


def torchrl_mappo_train(batched: bool, copies: int, frames: int, batches: int, max_steps: int) -> dict[str, Any]:
    from train import torchrl_env, torchrl_mappo

    original = torchrl_mappo.make_torchrl_env
    if not batched:  # the same trainer on the former env (one copy)
        torchrl_mappo.make_torchrl_env = lambda config, seed, num_envs: torchrl_env.make_pettingzoo_torchrl_env(
            config, seed=seed
        )
    try:
        times: list[float] = []
        out = torchrl_mappo.train(
            overrides=[f"max_steps={max_steps}"],
            iterations=batches + 1,
            frames_per_batch=frames,
            n_envs=copies if batched else 1,
            minibatch_size=min(frames, 1024),
            verbose=False,
            on_iteration=lambda: times.append(time.perf_counter()),
        )
    finally:
        torchrl_mappo.make_torchrl_env = original
    del out
    return {"agent_steps": frames * batches * N_AGENTS, "wall_s": times[-1] - times[0]}


def _benchmarl_clock() -> type:
    """A BenchMARL callback recording when each batch is collected and trained on (module-level: BenchMARL
    pickles its callbacks)."""
    if "_BenchmarlClock" not in globals():
        from benchmarl.experiment.callback import Callback

        class _BenchmarlClock(Callback):
            def __init__(self):
                super().__init__()
                self.collected: list[float] = []
                self.trained: list[float] = []

            def on_batch_collected(self, batch):
                self.collected.append(time.perf_counter())

            def on_train_end(self, training_td, group):
                self.trained.append(time.perf_counter())

        _BenchmarlClock.__module__ = __name__
        _BenchmarlClock.__qualname__ = "_BenchmarlClock"
        globals()["_BenchmarlClock"] = _BenchmarlClock
    return globals()["_BenchmarlClock"]


def benchmarl_mappo(batched: bool, copies: int, frames: int, batches: int, max_steps: int) -> dict[str, Any]:
    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from train.benchmarl_task import PettingZooWrapperClass, QuatSyncTask

    cfg = ExperimentConfig.get_from_yaml()
    cfg.max_n_frames = frames * (batches + 1)
    cfg.on_policy_collected_frames_per_batch = frames
    cfg.on_policy_n_envs_per_worker = copies
    cfg.on_policy_n_minibatch_iters = 4
    cfg.on_policy_minibatch_size = min(frames, 1024)
    cfg.evaluation = False
    cfg.loggers = []
    cfg.create_json = False
    cfg.checkpoint_interval = 0
    cfg.checkpoint_at_end = False
    cfg.render = False
    clock = _benchmarl_clock()()
    with tempfile.TemporaryDirectory() as tmp:
        cfg.save_folder = tmp
        base = QuatSyncTask.DEFAULT.get_task({"max_steps": max_steps})
        task = base if batched else PettingZooWrapperClass(name=base.name, config=base.config)
        exp = Experiment(
            task=task,
            algorithm_config=MappoConfig.get_from_yaml(),
            model_config=MlpConfig.get_from_yaml(),
            critic_model_config=MlpConfig.get_from_yaml(),
            seed=0,
            config=cfg,
            callbacks=[clock],
        )
        exp.run()
    # iteration k: collected at collected[k], trained at trained[k]; iteration 0 is the warm-up
    wall = clock.trained[-1] - clock.trained[0]
    collect = sum(clock.collected[k] - clock.trained[k - 1] for k in range(1, len(clock.collected)))
    steps = frames * batches * N_AGENTS
    return {"agent_steps": steps, "wall_s": wall, "collection_agent_steps_per_s": steps / collect}


def sb3_ppo(copies: int, batches: int, max_steps: int) -> dict[str, Any]:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    from train.vec_env import make_vec_env

    env = make_vec_env(_config(max_steps), copies, seed=0)
    n_steps = 10_240 // env.num_envs
    times: list[float] = []

    class Clock(BaseCallback):
        def _on_rollout_start(self) -> None:
            times.append(time.perf_counter())

        def _on_step(self) -> bool:
            return True

    model = PPO(
        "MlpPolicy",
        env,
        n_steps=n_steps,
        batch_size=1024,
        n_epochs=5,
        policy_kwargs={"net_arch": [128, 128], "activation_fn": torch.nn.Tanh},
        seed=0,
        device="cpu",
    )
    model.learn(n_steps * env.num_envs * (batches + 1), callback=Clock())
    times.append(time.perf_counter())  # the end of the last iteration
    return {"agent_steps": n_steps * env.num_envs * batches, "wall_s": times[-1] - times[1]}


def rllib(python: str, iterations: int, samplers: list[str]) -> list[dict[str, Any]]:
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "rllib.json")
        cmd = [python, "-m", "train.rllib_bench", "--samplers", *samplers, "--runners", "1", "2"]
        cmd += ["--iterations", str(iterations), "--out", out]
        subprocess.run(cmd, cwd=ROOT, check=True)
        with open(out) as fh:
            return json.load(fh)["rows"]


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--copies", type=int, default=64, help="environment copies of the batched paths")
    p.add_argument("--max-steps", type=int, default=200, help="episode length (control periods)")
    p.add_argument("--batches", type=int, default=2, help="timed batches (iterations) per entry, after a warm-up")
    p.add_argument("--former-frames", type=int, default=200, help="env-steps per batch on the former env")
    p.add_argument("--frames", type=int, default=6400, help="env-steps per batch on the batched env")
    p.add_argument("--skip", nargs="*", default=[], help="entries to skip: torchrl benchmarl sb3 rllib")
    p.add_argument("--rllib-python", default=None, help="the RLlib venv's python (e.g. .venv-rllib/bin/python)")
    p.add_argument("--rllib-iterations", type=int, default=4)
    p.add_argument(
        "--rllib-samplers", nargs="+", default=["vector", "multi_agent"], help="train.rllib --sampler values"
    )
    p.add_argument("--out", default=None, help="write the rows as JSON here (must not exist)")
    a = p.parse_args(argv)
    if a.out is not None and Path(a.out).exists():
        raise FileExistsError(f"{a.out!r} already exists; refusing to overwrite it")
    from train.common import set_torch_threads

    set_torch_threads(1)
    load0 = os.getloadavg()
    rows: list[dict[str, Any]] = []

    def add(path: str, env: str, res: dict[str, Any]) -> None:
        row = {"path": path, "env": env, **res, "agent_steps_per_s": res["agent_steps"] / res["wall_s"]}
        rows.append(row)
        print(f"{path:18s} {env:40s} {row['agent_steps_per_s']:>10,.0f} agent-steps/s", flush=True)

    former = f"former (1 copy, PettingZooWrapper), {a.former_frames} env-steps/batch"
    former_serial = f"former ({a.copies} copies in SerialEnv)"
    new = f"batched ({a.copies} copies), {a.frames} env-steps/batch"
    args = (a.batches, a.max_steps)
    if "torchrl" not in a.skip:
        add("torchrl collect", former, torchrl_collect(False, 1, a.former_frames, *args))
        add("torchrl collect", new, torchrl_collect(True, a.copies, a.frames, *args))
        add("torchrl mappo", former, torchrl_mappo_train(False, 1, a.former_frames, *args))
        add("torchrl mappo", new, torchrl_mappo_train(True, a.copies, a.frames, *args))
    if "benchmarl" not in a.skip:
        for batched, env, frames in ((False, former_serial, a.former_frames), (True, new, a.frames)):
            res = benchmarl_mappo(batched, a.copies, frames, *args)
            add("benchmarl mappo", env, res)
            add("benchmarl collect", env, {**res, "wall_s": res["agent_steps"] / res["collection_agent_steps_per_s"]})
    if "sb3" not in a.skip:
        add("sb3 ppo", "QuatSyncVecEnv (16 copies)", sb3_ppo(16, a.batches, a.max_steps))
    if "rllib" not in a.skip and a.rllib_python:
        for r in rllib(a.rllib_python, a.rllib_iterations, a.rllib_samplers):
            add("rllib ppo", f"{r['sampler']} sampler, {r['num_env_runners']} env runner(s)", r)
            rows[-1]["sampling_agent_steps_per_s"] = r["sampling_agent_steps_per_s"]
    load1 = os.getloadavg()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; load average (1/5/15 min)")
    print(f"before {load0[0]:.2f}/{load0[1]:.2f}/{load0[2]:.2f}, after {load1[0]:.2f}/{load1[1]:.2f}/{load1[2]:.2f}")
    if a.out is not None:
        with open(a.out, "x") as fh:
            json.dump({"load_before": load0, "load_after": load1, "args": vars(a), "rows": rows}, fh, indent=2)
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
