"""Throughput of every front end against a peer, in one run: ``python -m benchmarks.benchmark`` (repo root).

Measures, each as the best of ``--repeats`` timed windows of about ``--budget`` seconds, the
windows of all entries interleaved round by round, rates per CPU second of this process by default
(``--clock wall`` for wall time). The machine is shared: CPU time leaves out the time the process
waits while others run, and the best window leaves out the rest of the interference; ratios
against the peer come from the same run. Entries:

- the PettingZoo ``parallel_env`` with N = 10 (dict API): env-steps/s;
- the Gymnasium env ``QuatSync-v0``: steps/s;
- the batched core ``Simulator`` at B = 1, 64, 1024 copies x N = 10: agent-steps/s, and at
  N = 100 and N = 1000 (``graph="random_tree"``): cost per agent-step [ns];
- the SB3 VecEnv adapter (``train.vec_env.make_vec_env``) at 64 copies and its overhead over the bare core;
- the native Gymnasium vector env (``gymnasium.make_vec("QuatSync-v0", num_envs=64)``, with its infos) and
  its throughput over the bare core's at 64 copies;
- the batched velocity-free controller (``baselines.VelocityFreeController.act_batch``): cost per agent-step,
  and at B = 1024, N = 10 its ratio to the simulator step of the same scenario (``paper_leaderless``);
- the peer, PettingZoo's MPE2 ``simple_spread_v4`` with N = 10 and continuous actions: env-steps/s
  and agent-steps/s (``max_cycles`` is set high so its resets, slow in MPE2, hardly count);
- the ratios of ours to the peer and the peak memory at B = 4096, N = 10 (tracemalloc, which
  tracks numpy's array allocations, over construction, reset and steps);
- the compiled stages' compile time (fresh cache) and load time (warm cache) over the first reset
  and step, in subprocesses;
- scale: ``SyncConfig(n_agents=N, graph="random_tree")`` for N = 10, 10^4, 10^5 (10^6 with ``--huge``),
  each in a subprocess (capped address space and a time limit, so that a size the simulator cannot
  hold is reported as skipped instead of exhausting the machine): set-up time of ``Simulator(config, 1)``
  plus ``reset``, peak traced memory over construction, reset and steps, ns per agent-step and its
  ratio to N = 10;
- recording a 40 s episode at real time (``rgb_array`` frames at 25 fps, one every 4 steps): CPU seconds
  of the whole loop, once (``--no-render`` skips it).

Random actions are drawn before timing (a pool cycled through, antithetic so that it has zero mean
and never spins the bodies up); copies are reset when they truncate, as a training loop would.
A component whose module is missing (adapter, controller, peer) is reported as ``n/a``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from typing import Any

import numpy as np

from quatsync_env import Simulator, SyncConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def window_rate(
    step: Callable[[int], None], budget: float, start: int = 0, min_iters: int = 3
) -> tuple[float, float, int]:
    """Calls per second of ``step(k)``, k = start, start + 1, ..., over a window of ~``budget`` s of
    wall time; returns (calls per CPU second of this process, calls per wall second, next k)."""
    n = 0
    k = start
    c0 = time.process_time()
    t0 = time.perf_counter()
    t = t0
    while n < min_iters or t - t0 < budget:
        step(k)
        k += 1
        n += 1
        if n % 8 == 0 or n <= min_iters:
            t = time.perf_counter()
    wall = time.perf_counter() - t0
    cpu = max(time.process_time() - c0, 1e-9)
    return n / cpu, n / wall, k


def best_rates(
    steps: dict[str, Callable[[int], None]], budget: float, repeats: int, clock: str = "cpu"
) -> dict[str, float]:
    """Best calls/s of each ``steps[name]`` over ``repeats`` rounds; each round times every entry
    once in turn, so that a burst of load from other processes hits all of them alike.

    ``clock="cpu"`` counts the process's CPU time (``time.process_time``: time spent descheduled
    while other processes run does not count, which makes the numbers far steadier on a shared
    machine; every front end measured here runs on one thread); ``"wall"`` counts wall time.
    """
    if clock not in ("cpu", "wall"):
        raise ValueError(f"clock must be 'cpu' or 'wall', got {clock!r}")
    for step in steps.values():
        step(0)  # warm-up: numba cache load, first allocations
    best = dict.fromkeys(steps, 0.0)
    nxt = dict.fromkeys(steps, 1)
    for _ in range(repeats):
        for name, step in steps.items():
            cpu_rate, wall_rate, nxt[name] = window_rate(step, budget, nxt[name])
            best[name] = max(best[name], cpu_rate if clock == "cpu" else wall_rate)
    return best


def antithetic_pool(rng: np.random.Generator, shape: tuple[int, ...], pool: int) -> np.ndarray:
    """``pool`` uniform random actions in [-1, 1] of ``shape``, the second half the negated first (zero mean)."""
    half = rng.uniform(-1.0, 1.0, (pool // 2,) + shape)
    return np.concatenate((half, -half))


# ------------------------------------------------------------------------------------------------
# Each make_* builds one front end and returns ``step(k)`` (one call = one env step of every copy),
# or None when the component is not importable.
Step = Callable[[int], None]


def make_parallel_env() -> Step:
    """``quatsync_env.parallel_env()`` (N = 10, dict API)."""
    from quatsync_env import parallel_env

    env = parallel_env()
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    pool = antithetic_pool(rng, (env.config.n_agents, 3), 64).astype(np.float32)
    acts = [dict(zip(env.possible_agents, p, strict=True)) for p in pool]

    def step(k: int) -> None:
        env.step(acts[k % len(acts)])
        if not env.agents:
            env.reset()

    return step


def make_gym_env() -> Step:
    """``gymnasium.make("QuatSync-v0")`` (N = 10, centralised), unwrapped of the checker wrappers
    ``make`` adds (they validate every step and are not part of the env)."""
    import gymnasium

    env = gymnasium.make("QuatSync-v0").unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    pool = antithetic_pool(rng, env.action_space.shape, 64).astype(np.float32)

    def step(k: int) -> None:
        _, _, term, trunc, _ = env.step(pool[k % len(pool)])
        if term or trunc:
            env.reset()

    return step


def make_core(n_envs: int, config: SyncConfig) -> Step:
    """``Simulator(config, n_envs).step``, resetting copies that truncate."""
    sim = Simulator(config, n_envs=n_envs)
    sim.reset(seed=0)
    return make_core_from(sim)


def make_core_from(sim: Simulator) -> Step:
    """``sim.step`` with a pool of random actions, resetting copies that truncate."""
    n_envs, n_agents = sim.n_envs, sim.n_agents
    rng = np.random.default_rng(2)
    pool = antithetic_pool(rng, (n_envs, n_agents, 3), 8 if n_envs * n_agents > 5000 else 64)

    def step(k: int) -> None:
        _, _, trunc, _ = sim.step(pool[k % len(pool)])
        if trunc.any():
            sim.reset(env_indices=np.flatnonzero(trunc))

    return step


def make_adapter(n_copies: int, config: SyncConfig) -> Step | None:
    """The SB3 VecEnv adapter (``step_async`` + ``step_wait``, auto-reset inside)."""
    try:
        from train.vec_env import make_vec_env
    except ImportError:
        return None
    venv = make_vec_env(config, n_copies, seed=0)
    venv.reset()
    rng = np.random.default_rng(3)
    pool = antithetic_pool(rng, (venv.num_envs, 3), 64).astype(np.float32)

    def step(k: int) -> None:
        venv.step_async(pool[k % len(pool)])
        venv.step_wait()

    return step


def make_vector_env(num_envs: int) -> Step:
    """``gymnasium.make_vec("QuatSync-v0", num_envs)``: the native vector env over the batched core
    (NEXT_STEP autoreset inside, infos built every step)."""
    import gymnasium

    venv = gymnasium.make_vec("QuatSync-v0", num_envs=num_envs, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    rng = np.random.default_rng(4)
    pool = antithetic_pool(rng, venv.action_space.shape, 64).astype(np.float32)

    def step(k: int) -> None:
        venv.step(pool[k % len(pool)])

    return step


def record_episode_cpu_s(seconds: float = 40.0) -> dict[str, float]:
    """CPU seconds of the loop that records ``seconds`` of the paper tree (leader-follower) at real time:
    ``QuatSync-v0`` stepped with random actions, an ``rgb_array`` frame every ``frame_interval(dt)``
    steps (25 fps). Also the CPU ms per frame of the render calls alone."""
    from quatsync_env.gym_env import QuatSyncEnv
    from quatsync_env.render import VIDEO_FPS, frame_interval

    env = QuatSyncEnv(render_mode="rgb_array", mode="leader_follower", max_steps=round(seconds / 0.01))
    env.reset(seed=0)
    env.render()  # the first frame builds the figure (imports matplotlib): not part of recording
    k = frame_interval(env.config.dt, VIDEO_FPS)
    rng = np.random.default_rng(5)
    pool = antithetic_pool(rng, env.action_space.shape, 64).astype(np.float32)
    render_cpu = 0.0
    frames = 0
    c0 = time.process_time()
    for t in range(env.config.horizon):
        env.step(pool[t % len(pool)])
        if (t + 1) % k == 0:
            r0 = time.process_time()
            env.render()
            render_cpu += time.process_time() - r0
            frames += 1
    total = time.process_time() - c0
    env.close()
    return {
        "seconds": seconds,
        "fps": VIDEO_FPS,
        "frames": frames,
        "cpu_s": total,
        "ms_per_frame": 1e3 * render_cpu / frames,
    }


def make_controller(n_envs: int) -> Step | None:
    """``VelocityFreeController(...).act_batch`` on the paper's leaderless scenario."""
    try:
        from baselines import VelocityFreeController
    except ImportError:
        return None
    import warnings

    from quatsync_env.scenarios import paper_leaderless

    cfg = paper_leaderless()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the paper's gains give repeated eigenvalues (docs/baselines.md)
        ctrl = VelocityFreeController(cfg, n_envs=n_envs)
    sim = Simulator(cfg.replace(init_quat=None, init_omega=None), n_envs=n_envs)
    obs = sim.reset(seed=0)  # realistic observations; the controller's cost does not depend on them

    def step(k: int) -> None:
        ctrl.act_batch(obs)

    return step


def make_peer(n_agents: int = 10) -> Step | None:
    """MPE2 ``simple_spread_v4`` (continuous actions, parallel API)."""
    try:
        from mpe2 import simple_spread_v4
    except ImportError:
        return None
    env = simple_spread_v4.parallel_env(N=n_agents, continuous_actions=True, max_cycles=100_000)
    env.reset(seed=0)
    for a in env.possible_agents:
        env.action_space(a).seed(0)
    acts = [{a: env.action_space(a).sample() for a in env.possible_agents} for _ in range(64)]

    def step(k: int) -> None:
        env.step(acts[k % len(acts)])
        if not env.agents:
            env.reset()

    return step


def peak_memory_mb(n_envs: int = 4096, n_steps: int = 5, config: SyncConfig | None = None) -> float:
    """Peak traced allocation [MB] (tracemalloc sees numpy's data buffers) of building a
    ``Simulator(config, n_envs)`` (default ``SyncConfig()``), resetting it and stepping it ``n_steps`` times."""
    cfg = SyncConfig() if config is None else config
    action = np.zeros((n_envs, cfg.n_agents, 3))
    tracemalloc.start()
    try:
        sim = Simulator(cfg, n_envs=n_envs)
        sim.reset(seed=0)
        for _ in range(n_steps):
            sim.step(action)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak / 2**20


_COMPILE_SNIPPET = """
import time, numpy as np
t0 = time.perf_counter()
from quatsync_env import Simulator, SyncConfig
t1 = time.perf_counter()
sim = Simulator(SyncConfig(), n_envs=2)
sim.reset(seed=0)
sim.step(np.zeros((2, 10, 3)))
print(time.perf_counter() - t1)
"""


def compile_times() -> tuple[float | None, float | None]:
    """(first step with an empty numba cache, first step with a warm cache) [s], in subprocesses."""
    if importlib.util.find_spec("numba") is None:
        return None, None
    out = []
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, NUMBA_CACHE_DIR=d)
        env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
        for _ in range(2):
            r = subprocess.run(
                [sys.executable, "-c", _COMPILE_SNIPPET], env=env, capture_output=True, text=True, check=True
            )
            out.append(float(r.stdout.strip().splitlines()[-1]))
    return out[0], out[1]


# ------------------------------------------------------------------------------------------------
# scale: one subprocess per network size

SCALE_SIZES = (10, 10_000, 100_000)
HUGE_SIZE = 1_000_000


def scale_case(n_agents: int, budget: float, repeats: int, n_steps: int = 3) -> dict[str, Any]:
    """Set-up time, peak memory and step cost of ``Simulator(SyncConfig(n_agents=N, graph="random_tree"), 1)``.

    ``setup_s``: wall time of the construction (graph included) plus ``reset``; ``memory_mb``: peak traced
    allocation over construction, reset and ``n_steps`` steps (a second construction, under tracemalloc);
    ``ns_per_agent_step``: the best of ``repeats`` windows of about ``budget`` s, per CPU second. A small
    simulator is built and stepped first, so that loading the compiled kernels is not counted.
    """
    warm = Simulator(SyncConfig(), 1)
    warm.reset(seed=0)
    warm.step(np.zeros((1, warm.n_agents, 3)))
    cfg = SyncConfig(n_agents=n_agents, graph="random_tree", graph_seed=0)
    t0 = time.perf_counter()
    sim = Simulator(cfg, 1)
    sim.reset(seed=0)
    setup = time.perf_counter() - t0
    step = make_core_from(sim)
    rate = best_rates({"x": step}, budget, repeats)["x"]
    del sim, step
    memory = peak_memory_mb(1, n_steps, cfg)
    return {"N": n_agents, "setup_s": setup, "memory_mb": memory, "ns_per_agent_step": 1e9 / (rate * n_agents)}


def _available_bytes() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def run_scale_case(n_agents: int, budget: float, repeats: int, timeout: float) -> dict[str, Any]:
    """:func:`scale_case` in a subprocess whose address space is capped at 3/4 of the available memory
    and whose run is limited to ``timeout`` s; a size that fails either way (or any other way) comes back
    as ``{"N": n_agents, "skipped": reason}``."""
    cap = _available_bytes()
    cap = None if cap is None else int(0.75 * cap)

    def limit() -> None:  # runs in the child before exec
        if cap is not None:
            import resource

            resource.setrlimit(resource.RLIMIT_AS, (cap, cap))

    code = (
        "import json, benchmarks.benchmark as b; "
        f"print(json.dumps(b.scale_case({int(n_agents)}, {float(budget)!r}, {int(repeats)})))"
    )
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    try:
        r = subprocess.run(
            [sys.executable, "-c", code],
            env=env,
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=timeout,
            preexec_fn=limit,
        )
    except subprocess.TimeoutExpired:
        return {"N": n_agents, "skipped": f"over the {timeout:g} s time limit"}
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or [f"exit status {r.returncode}"])[-1]
        if cap is not None and (r.returncode < 0 or "MemoryError" in r.stderr):
            last += f" (address space capped at {cap / 2**30:.1f} GiB)"
        return {"N": n_agents, "skipped": last[:300]}
    return json.loads(r.stdout.strip().splitlines()[-1])


def scale_sizes(scale_max: int, huge: bool) -> tuple[int, ...]:
    """The network sizes measured: :data:`SCALE_SIZES` (and :data:`HUGE_SIZE` with ``huge``) up to ``scale_max``."""
    sizes = SCALE_SIZES + ((HUGE_SIZE,) if huge else ())
    return tuple(n for n in sizes if n <= scale_max)


# ------------------------------------------------------------------------------------------------
def machine() -> dict[str, Any]:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        import numba

        numba_version = numba.__version__
    except ImportError:
        numba_version = None
    return {
        "cpu": cpu,
        "nproc": os.cpu_count(),
        "loadavg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba_version,
    }


CORE_CASES = ((1, 10), (64, 10), (1024, 10), (1, 100), (100, 100), (1, 1000), (10, 1000))
CONTROLLER_BATCHES = (1, 64, 1024)


def run(
    budget: float = 0.25,
    repeats: int = 5,
    with_compile: bool = True,
    clock: str = "cpu",
    record_seconds: float | None = 40.0,
    scale: tuple[int, ...] = SCALE_SIZES,
    scale_timeout: float = 300.0,
) -> dict[str, Any]:
    """Run every measurement; returns a JSON-serialisable dict (see :func:`to_markdown`).

    ``scale``: the network sizes of the scale table (empty: none), each limited to ``scale_timeout`` s.
    """
    t_start = time.perf_counter()
    res: dict[str, Any] = {"machine": machine(), "budget_s": budget, "repeats": repeats, "clock": clock}
    base = SyncConfig()
    steps: dict[str, Step | None] = {}
    per_call: dict[str, int] = {}  # agent-steps per call

    def add(name: str, step: Step | None, agents: int) -> None:
        steps[name] = step
        per_call[name] = agents

    add("peer", make_peer(10), 10)
    add("parallel_env", make_parallel_env(), 10)
    add("gym_env", make_gym_env(), 10)
    configs = {}
    for n_envs, n_agents in CORE_CASES:
        cfg = base if n_agents == 10 else SyncConfig(n_agents=n_agents, graph="random_tree", graph_seed=0)
        configs[(n_envs, n_agents)] = cfg
        add(f"core_B{n_envs}_N{n_agents}", make_core(n_envs, cfg), n_envs * n_agents)
    add("adapter_B64", make_adapter(64, base), 64 * 10)
    add("vector_env_B64", make_vector_env(64), 64 * 10)
    for b in CONTROLLER_BATCHES:
        add(f"controller_B{b}", make_controller(b), b * 10)
    from quatsync_env.scenarios import paper_leaderless

    # the simulator step of the controller's own scenario, the yardstick of the controller's cost
    add("core_paper_B1024", make_core(1024, paper_leaderless().replace(init_quat=None, init_omega=None)), 1024 * 10)
    rates = best_rates({k: v for k, v in steps.items() if v is not None}, budget, repeats, clock)
    agent_rate = {k: (rates[k] * per_call[k] if k in rates else None) for k in steps}

    res["peer_env_steps_per_s"] = rates.get("peer")
    res["parallel_env_steps_per_s"] = rates["parallel_env"]
    res["gym_env_steps_per_s"] = rates["gym_env"]
    core: dict[str, dict[str, Any]] = {}
    for (n_envs, n_agents), cfg in configs.items():
        key = f"B{n_envs}_N{n_agents}"
        core[key] = {
            "B": n_envs,
            "N": n_agents,
            "max_degree": cfg.graph_obj.max_degree,
            "obs_dim": Simulator(cfg, 1).obs_dim,
            "agent_steps_per_s": agent_rate[f"core_{key}"],
        }
    res["core"] = core
    res["adapter_b64_agent_steps_per_s"] = agent_rate["adapter_B64"]
    res["vector_env_b64_agent_steps_per_s"] = agent_rate["vector_env_B64"]
    res["controller_agent_steps_per_s"] = {f"B{b}": agent_rate[f"controller_B{b}"] for b in CONTROLLER_BATCHES}
    res["core_paper_leaderless_b1024_agent_steps_per_s"] = agent_rate["core_paper_B1024"]
    steps.clear()  # free the front ends before measuring memory
    res["memory_b4096_mb_tracemalloc"] = peak_memory_mb(4096)
    if with_compile:
        res["numba_compile_s"], res["numba_cache_load_s"] = compile_times()
    res["record_episode"] = None if record_seconds is None else record_episode_cpu_s(record_seconds)
    res["scale"] = [run_scale_case(n, budget, repeats, scale_timeout) for n in scale]
    res["ratios"] = ratios(res)
    res["wall_s"] = time.perf_counter() - t_start
    return res


def ratios(res: dict[str, Any]) -> dict[str, Any]:
    peer = res.get("peer_env_steps_per_s")
    core = res["core"]
    out: dict[str, Any] = {}
    out["parallel_env_vs_peer"] = res["parallel_env_steps_per_s"] / peer if peer else None
    out["gym_env_vs_peer"] = res["gym_env_steps_per_s"] / peer if peer else None
    out["core_b1024_vs_peer"] = core["B1024_N10"]["agent_steps_per_s"] / (10 * peer) if peer else None
    ad = res.get("adapter_b64_agent_steps_per_s")
    out["adapter_overhead"] = 1.0 - ad / core["B64_N10"]["agent_steps_per_s"] if ad else None
    out["vector_env_vs_core_b64"] = res["vector_env_b64_agent_steps_per_s"] / core["B64_N10"]["agent_steps_per_s"]
    rec = res.get("record_episode")
    out["record_40s_episode_cpu_s"] = rec["cpu_s"] if rec else None
    ns = {k: 1e9 / v["agent_steps_per_s"] for k, v in core.items()}
    out["flatness_n1000_vs_n10"] = ns["B10_N1000"] / ns["B1024_N10"]
    out["flatness_n100_vs_n10"] = ns["B100_N100"] / ns["B1024_N10"]
    # the observation grows with the graph's max degree D (random trees: D = 4 at N = 100, 6 at
    # N = 1000, against 3 for the paper tree), and at these batch sizes writing it dominates
    dim = {k: v["obs_dim"] for k, v in core.items()}
    out["flatness_per_obs_entry_n1000_vs_n10"] = (ns["B10_N1000"] / dim["B10_N1000"]) / (
        ns["B1024_N10"] / dim["B1024_N10"]
    )
    out["memory_b4096_mb"] = res["memory_b4096_mb_tracemalloc"]
    ctrl = res["controller_agent_steps_per_s"].get("B1024")
    sim = res.get("core_paper_leaderless_b1024_agent_steps_per_s")
    out["controller_vs_sim_step_b1024"] = sim / ctrl if ctrl and sim else None  # cost ratio = rate ratio inverted
    measured = {c["N"]: c for c in res.get("scale", []) if "skipped" not in c}
    ref = measured.get(10)
    out["scale_ns_vs_n10"] = {
        str(n): (c["ns_per_agent_step"] / ref["ns_per_agent_step"] if ref else None) for n, c in measured.items()
    }
    # at B = 1 and N = 10 the per-call overhead dominates: the batched default scenario is the other yardstick
    out["scale_ns_vs_core_b1024_n10"] = {str(n): c["ns_per_agent_step"] / ns["B1024_N10"] for n, c in measured.items()}
    return out


def _fmt(x: float | None, spec: str = ",.0f") -> str:
    return "n/a" if x is None else format(x, spec)


def to_markdown(res: dict[str, Any]) -> str:
    """The result as Markdown tables: throughput, ratios against the targets, scale, machine."""
    peer = res.get("peer_env_steps_per_s")
    m = res["machine"]
    lines = [
        f"Machine: {m['cpu']}, nproc = {m['nproc']}, load average {_fmt(m['loadavg_1min'], '.2f')} at start; "
        f"Python {m['python']}, numpy {m['numpy']}, numba {m['numba'] or 'n/a'}. "
        f"Best of {res['repeats']} windows of {res['budget_s']} s each, interleaved; rates per "
        + ("CPU second of the process (time.process_time)." if res.get("clock") == "cpu" else "wall second."),
        "",
        "| what | B x N | steps/s | agent-steps/s | ns per agent-step |",
        "|---|---|---|---|---|",
    ]

    def row(name: str, bn: str, steps: float | None, n_agents: int) -> None:
        agent = None if steps is None else steps * n_agents
        ns = None if agent is None else 1e9 / agent
        lines.append(f"| {name} | {bn} | {_fmt(steps)} | {_fmt(agent)} | {_fmt(ns, ',.1f')} |")

    row("MPE2 simple_spread_v4 (peer)", "1 x 10", peer, 10)
    row("quatsync parallel_env (dict API)", "1 x 10", res["parallel_env_steps_per_s"], 10)
    row("quatsync Gymnasium env", "1 x 10", res["gym_env_steps_per_s"], 10)
    for r in res["core"].values():
        row(
            f"core Simulator (max degree {r['max_degree']}, obs_dim {r['obs_dim']})",
            f"{r['B']} x {r['N']}",
            r["agent_steps_per_s"] / r["N"],
            r["N"],
        )
    ad = res.get("adapter_b64_agent_steps_per_s")
    row("SB3 VecEnv adapter", "64 x 10", None if ad is None else ad / 10, 10)
    row("Gymnasium vector env (make_vec, native)", "64 x 10", res["vector_env_b64_agent_steps_per_s"] / 10, 10)
    for k, v in res["controller_agent_steps_per_s"].items():
        b = int(k[1:])
        row("VelocityFreeController.act_batch", f"{b} x 10", None if v is None else v / 10, 10)
    row(
        "core Simulator, paper_leaderless (the controller's scenario)",
        "1024 x 10",
        res["core_paper_leaderless_b1024_agent_steps_per_s"] / 10,
        10,
    )
    r = res["ratios"]
    ctrl = r.get("controller_vs_sim_step_b1024")
    lines += [
        "",
        "| ratio (same run) | value | target |",
        "|---|---|---|",
        f"| parallel_env env-steps/s / MPE2 env-steps/s | {_fmt(r['parallel_env_vs_peer'], '.1f')} | >= 20 |",
        f"| Gymnasium env steps/s / MPE2 env-steps/s | {_fmt(r['gym_env_vs_peer'], '.1f')} | |",
        f"| core B=1024 agent-steps/s / MPE2 agent-steps/s | {_fmt(r['core_b1024_vs_peer'], ',.0f')} | >= 1000 |",
        f"| adapter overhead over the bare core, 64 x 10 | "
        f"{'n/a' if r['adapter_overhead'] is None else format(100 * r['adapter_overhead'], '.1f') + ' %'} | <= 20 % |",
        f"| native Gymnasium vector env / bare core agent-steps/s, 64 x 10 | "
        f"{r['vector_env_vs_core_b64']:.2f} | >= 0.80 |",
        f"| ns per agent-step, N=100 (B=100) / N=10 (B=1024) | {r['flatness_n100_vs_n10']:.2f} | ~1 |",
        f"| ns per agent-step, N=1000 (B=10) / N=10 (B=1024) | {r['flatness_n1000_vs_n10']:.2f} | ~1 |",
        f"| the same per observation entry (obs_dim {res['core']['B10_N1000']['obs_dim']} vs "
        f"{res['core']['B1024_N10']['obs_dim']}) | {r['flatness_per_obs_entry_n1000_vs_n10']:.2f} | |",
        f"| VelocityFreeController.act_batch / simulator step, ns per agent-step, 1024 x 10 | "
        f"{_fmt(ctrl, '.2f')} | <= 1 |",
        f"| peak memory B=4096 x N=10 (tracemalloc, MB) | {r['memory_b4096_mb']:.1f} | < 200 |",
    ]
    if res.get("numba_compile_s") is not None:
        lines.append(
            f"| compiled stages (reset + step kernels): compile (empty cache) / load (warm cache), s | "
            f"{res['numba_compile_s']:.2f} / {res['numba_cache_load_s']:.2f} | |"
        )
    rec = res.get("record_episode")
    if rec:
        lines.append(
            f"| record a {rec['seconds']:g} s episode at {rec['fps']} fps ({rec['frames']} rgb_array frames): "
            f"CPU s, whole loop ({rec['ms_per_frame']:.1f} ms per frame) | {rec['cpu_s']:.1f} | <= 30 |"
        )
    if res.get("scale"):
        lines += [
            "",
            'Scale: `Simulator(SyncConfig(n_agents=N, graph="random_tree"), 1)`, each N in its own subprocess. '
            "Targets at N = 10^5: set-up < 10 s, memory < 1 GB, ns per agent-step within 1.5x of N = 10 "
            "(at B = 1, N = 10 is mostly per-call overhead; the last column compares with the batched default).",
            "",
            "| N | set-up + reset [s] | peak memory [MB] (tracemalloc) | ns per agent-step | / N = 10 | "
            "/ core 1024 x 10 |",
            "|---|---|---|---|---|---|",
        ]
        for c in res["scale"]:
            if "skipped" in c:
                lines.append(f"| {c['N']:,} | skipped: {c['skipped']} | | | | |")
            else:
                ratio = r["scale_ns_vs_n10"].get(str(c["N"]))
                batched = r["scale_ns_vs_core_b1024_n10"][str(c["N"])]
                lines.append(
                    f"| {c['N']:,} | {c['setup_s']:.3f} | {c['memory_mb']:,.1f} | {c['ns_per_agent_step']:,.1f} | "
                    f"{_fmt(ratio, '.2f')} | {batched:.2f} |"
                )
    lines.append(f"\nWall time of the benchmark: {res['wall_s']:.0f} s.")
    return "\n".join(lines)


def _positive_int(s: str) -> int:
    v = float(s)
    if not (v >= 1 and v.is_integer()):
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s!r}")
    return int(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=float, default=0.25, help="seconds per timed window (default 0.25)")
    ap.add_argument("--repeats", type=int, default=5, help="timed windows per measurement, best kept (default 5)")
    ap.add_argument(
        "--clock", choices=("cpu", "wall"), default="cpu", help="time base of the rates (default: process CPU time)"
    )
    ap.add_argument("--no-compile", action="store_true", help="skip the numba compile-time subprocesses")
    ap.add_argument("--no-render", action="store_true", help="skip recording a 40 s episode (about 10 s)")
    ap.add_argument("--no-scale", action="store_true", help="skip the scale table (N = 10 to 10^5 agents)")
    ap.add_argument("--huge", action="store_true", help="add N = 10^6 agents to the scale table")
    ap.add_argument(
        "--scale-max",
        type=_positive_int,
        default=None,
        help="largest N of the scale table (default 10^5, or 10^6 with --huge); accepts 1e5",
    )
    ap.add_argument(
        "--scale-timeout", type=float, default=300.0, help="seconds allowed per scale size before it is skipped"
    )
    ap.add_argument("--out", help="write the result as JSON (path.json) and Markdown (same stem, .md)")
    args = ap.parse_args(argv)
    if args.budget <= 0 or args.repeats < 1 or args.scale_timeout <= 0:
        ap.error(
            f"--budget and --scale-timeout must be > 0 and --repeats >= 1, got {args.budget}, "
            f"{args.scale_timeout}, {args.repeats}"
        )
    scale_max = args.scale_max if args.scale_max is not None else (HUGE_SIZE if args.huge else SCALE_SIZES[-1])
    res = run(
        args.budget,
        args.repeats,
        with_compile=not args.no_compile,
        clock=args.clock,
        record_seconds=None if args.no_render else 40.0,
        scale=() if args.no_scale else scale_sizes(scale_max, args.huge),
        scale_timeout=args.scale_timeout,
    )
    md = to_markdown(res)
    print(md)
    if args.out:
        stem = args.out[:-5] if args.out.endswith(".json") else args.out
        with open(stem + ".json", "w") as f:
            json.dump(res, f, indent=2)
        with open(stem + ".md", "w") as f:
            f.write(md + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
