"""Throughput of the JAX twin against the numba core, in one run: ``python -m benchmarks.jax_twin`` (repo root).

Prints agent-steps/s (environment copies x agents x steps per second of wall time, and per CPU second
of this process) of the twin's step (``jax.vmap`` over B copies, ``lax.scan`` over steps, all inside one
``jax.jit``; compile time reported apart) for B = 1, 16, 256, 1024, 4096 (16384 and 65536 with
``--huge``) on the device JAX sees (``jax.devices()``), and of the numba :class:`~quatsync_env.core.Simulator`
at B = 1024 measured in the same run, its windows interleaved with the twin's at B = 1024 (so that
load from other processes hits both alike), on the default scenario (N = 10). Each rate is the best of
``--repeats`` windows of about ``--budget`` s. The actions are a smooth open-loop pattern (a few
percent of the torque bound), so the bodies stay in the fixed-substep regime in both.

``--ppo`` adds the training throughput: the compiled parameter-sharing PPO of :mod:`train.jax_ppo`
against SB3 PPO on the parameter-sharing VecEnv (:func:`train.vec_env.make_vec_env`), the same network
(two tanh layers of 128, separate policy and value nets), 64 copies x 10 agents, rollouts of 64 steps,
5 epochs of minibatches of 1024: agent-steps/s of whole updates (rollout and learning), compile excluded;
SB3 with one torch thread and subnormals flushed, as ``train.ppo`` runs it.

Float32 by default (``--x64`` for float64). On a GPU: ``pip install -U "jax[cuda12]"`` and run the same
command; JAX then places the twin on the GPU.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np


def _rates(calls: dict, budget: float, repeats: int) -> dict[str, tuple[float, float]]:
    """Best calls per wall second and per CPU second of each ``calls[name]()`` over ``repeats`` rounds of
    windows of ~``budget`` s, the entries' windows interleaved within each round (a burst of load from other
    processes then hits all of them alike)."""
    best = {k: (0.0, 0.0) for k in calls}
    for _ in range(repeats):
        for name, run in calls.items():
            n = 0
            c0, t0 = time.process_time(), time.perf_counter()
            while n < 2 or time.perf_counter() - t0 < budget:
                run()
                n += 1
            wall = time.perf_counter() - t0
            cpu = max(time.process_time() - c0, 1e-9)
            best[name] = (max(best[name][0], n / wall), max(best[name][1], n / cpu))
    return best


def _twin_call(params, phase, B: int):
    """A call of K jitted twin steps at B copies: ``(call, agent-steps per call, compile seconds)``."""
    import jax
    import jax.numpy as jnp

    from quatsync_env.jax import twin

    N = params.n_agents
    K = int(max(8, min(1000, 200_000 // (B * N))))  # steps per call: ~2e5 agent-steps

    def run(state, key, t0):
        def body(carry, t):
            state, key = carry
            key, k = jax.random.split(key)
            action = jnp.broadcast_to(0.05 * jnp.sin(0.02 * t + phase), (B, N, 3)).astype(params.dtype)
            state, _, reward, _, _ = twin.step_batch(k, state, action, params)
            return (state, key), reward[0, 0]

        (state, key), r = jax.lax.scan(body, (state, key), t0 + jnp.arange(K))
        return state, key, r

    state, _ = jax.jit(twin.reset_batch, static_argnums=2)(jax.random.PRNGKey(0), params, B)
    c0 = time.perf_counter()
    f = jax.jit(run).lower(state, jax.random.PRNGKey(1), 0).compile()
    compile_s = time.perf_counter() - c0
    box = {"state": state, "key": jax.random.PRNGKey(1), "t": 0}

    def call():
        box["state"], box["key"], r = f(box["state"], box["key"], box["t"])
        box["t"] += K
        r.block_until_ready()

    call()
    return call, K * B * N, compile_s


def _numba_call(config, B: int):
    """A call of 20 numba steps at B copies (reset at truncation): ``(call, agent-steps per call)``."""
    from quatsync_env import Simulator

    sim = Simulator(config, B)
    sim.reset(seed=0)
    N = config.n_agents
    phase = np.random.default_rng(0).uniform(0, 2 * np.pi, (N, 3))
    K = 20
    box = {"t": 0}

    def call():
        for _ in range(K):
            t = box["t"]
            _, _, trunc, _ = sim.step(np.broadcast_to(0.05 * np.sin(0.02 * t + phase), (B, N, 3)))
            box["t"] = t + 1
            if trunc[0]:
                sim.reset()

    call()
    return call, K * B * N


def _row(B: int, rate: tuple[float, float], per_call: int, what: str, compile_s: float | None = None) -> dict:
    row = {"B": B, "agent_steps_per_s": rate[0] * per_call, "per_cpu_s": rate[1] * per_call}
    tail = ""
    if compile_s is not None:
        row["compile_s"] = compile_s
        tail = f", compile {compile_s:.1f} s"
    print(f"  {what} B = {B:6d}: {row['agent_steps_per_s']:14,.0f} agent-steps/s (wall), "
          f"{row['per_cpu_s']:14,.0f} per CPU s{tail}", flush=True)  # fmt: skip
    return row


def twin_rates(config, sizes, budget: float, repeats: int) -> list[dict]:
    import jax.numpy as jnp

    from quatsync_env.jax import twin

    params = twin.TwinParams.from_config(config)
    phase = jnp.asarray(np.random.default_rng(0).uniform(0, 2 * np.pi, (config.n_agents, 3)))
    rows = []
    for B in sizes:
        call, per_call, compile_s = _twin_call(params, phase, B)
        rows.append(_row(B, _rates({"t": call}, budget, repeats)["t"], per_call, "twin ", compile_s))
    return rows


def twin_vs_numba(config, B: int, budget: float, repeats: int) -> dict:
    """The twin and the numba core at B copies, their windows interleaved: the ratio of the run."""
    import jax.numpy as jnp

    from quatsync_env.jax import twin

    params = twin.TwinParams.from_config(config)
    phase = jnp.asarray(np.random.default_rng(0).uniform(0, 2 * np.pi, (config.n_agents, 3)))
    t_call, t_per, _ = _twin_call(params, phase, B)
    n_call, n_per = _numba_call(config, B)
    best = _rates({"twin": t_call, "numba": n_call}, budget, repeats)
    out = {"twin": _row(B, best["twin"], t_per, "twin "), "numba": _row(B, best["numba"], n_per, "numba")}
    out["ratio_wall"] = out["twin"]["agent_steps_per_s"] / out["numba"]["agent_steps_per_s"]
    out["ratio_cpu"] = out["twin"]["per_cpu_s"] / out["numba"]["per_cpu_s"]
    print(f"  twin / numba at B = {B} (interleaved): {out['ratio_wall']:.2f}x wall, {out['ratio_cpu']:.2f}x CPU")
    return out


def ppo_rates(config, updates: int) -> dict:
    import jax

    from quatsync_env.jax.marl import QuatSyncMARLEnv
    from train import jax_ppo

    E, T = 64, 64
    env = QuatSyncMARLEnv(config)
    per_update = E * config.n_agents * T
    cfg = jax_ppo.PPOConfig(
        num_envs=E, num_steps=T, num_updates=updates, update_epochs=5, num_minibatches=per_update // 1024,
        lr=1e-4, hidden=(128, 128), log_std_init=-1.5,
    )  # fmt: skip
    c0 = time.perf_counter()
    train = jax.jit(jax_ppo.make_train(env, cfg)).lower(jax.random.PRNGKey(0)).compile()
    compile_s = time.perf_counter() - c0
    c1, t0 = time.process_time(), time.perf_counter()
    jax.block_until_ready(train(jax.random.PRNGKey(0)))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c1
    jax_row = {"agent_steps_per_s": updates * per_update / wall, "per_cpu_s": updates * per_update / cpu}
    jax_row["compile_s"] = compile_s
    print(f"  JAX PPO: {jax_row['agent_steps_per_s']:12,.0f} agent-steps/s (wall), "
          f"{jax_row['per_cpu_s']:12,.0f} per CPU s ({updates} updates of {per_update}; compile {compile_s:.1f} s)",
          flush=True)  # fmt: skip

    from stable_baselines3 import PPO

    from train.common import set_torch_threads
    from train.vec_env import make_vec_env

    set_torch_threads(1)  # the recipe's setting (train.ppo --torch-threads 1), subnormals flushed
    venv = make_vec_env(config, E, seed=0)
    model = PPO(
        "MlpPolicy", venv, n_steps=T, batch_size=1024, n_epochs=5, learning_rate=1e-4, gamma=0.99, gae_lambda=0.95,
        policy_kwargs={"net_arch": [128, 128], "log_std_init": -1.5}, device="cpu", seed=0, verbose=0,
    )  # fmt: skip
    model.learn(per_update)  # warm-up: one update
    sb3_updates = max(2, min(updates, 4))
    c1, t0 = time.process_time(), time.perf_counter()
    model.learn(sb3_updates * per_update, reset_num_timesteps=False)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c1
    sb3_row = {"agent_steps_per_s": sb3_updates * per_update / wall, "per_cpu_s": sb3_updates * per_update / cpu}
    print(f"  SB3 PPO: {sb3_row['agent_steps_per_s']:12,.0f} agent-steps/s (wall), "
          f"{sb3_row['per_cpu_s']:12,.0f} per CPU s ({sb3_updates} updates)", flush=True)  # fmt: skip
    ratio = jax_row["agent_steps_per_s"] / sb3_row["agent_steps_per_s"]
    print(f"  JAX PPO / SB3 PPO: {ratio:.1f}x (wall)")
    return {"jax_ppo": jax_row, "sb3_ppo": sb3_row, "ratio_wall": ratio}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--huge", action="store_true", help="also B = 16384 and 65536")
    ap.add_argument("--x64", action="store_true", help="float64 (default float32)")
    ap.add_argument("--budget", type=float, default=1.0, help="seconds per timed window")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sizes", type=int, nargs="*", default=None, help="batch sizes (overrides the default list)")
    ap.add_argument("--ppo", action="store_true", help="also JAX PPO against SB3 PPO")
    ap.add_argument("--ppo-updates", type=int, default=3)
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args(argv)
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    from quatsync_env import SyncConfig

    config = SyncConfig()
    sizes = args.sizes or ([1, 16, 256, 1024, 4096] + ([16384, 65536] if args.huge else []))
    dev = jax.devices()[0]
    print(f"JAX {jax.__version__} on {dev.platform} ({dev.device_kind}); {os.cpu_count()} CPUs; "
          f"{'float64' if args.x64 else 'float32'}; {platform.processor() or platform.machine()}")  # fmt: skip
    res = {"device": f"{dev.platform} {dev.device_kind}", "dtype": "float64" if args.x64 else "float32"}
    res["twin"] = twin_rates(config, sizes, args.budget, args.repeats)
    res["twin_vs_numba_1024"] = twin_vs_numba(config, 1024, args.budget, args.repeats)
    if args.ppo:
        res["ppo"] = ppo_rates(config, args.ppo_updates)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=1)
    return res


if __name__ == "__main__":
    main()
