"""Fuzz whole configurations: ``python scripts/fuzz_configs.py [--cases 5000] [--seed 0] [-v]``.

Each case is a random set of one to four ``SyncConfig`` overrides (half of them in leader-follower mode)
drawn from values at the edges of each field's type: zero, subnormal and huge floats, NaN and infinity,
Python ints beyond 64 bits, huge agent indices in edges, tiny and huge inertias, near-collinear
reference vectors, long delays. A case builds the config, a ``Simulator`` of one copy, resets it and
steps it five times with random actions, and is sorted into:

- ``clean``: a ``ValueError`` / ``TypeError`` whose message names a config field;
- ``unnamed``: a ``ValueError`` / ``TypeError`` that names none;
- ``overflow``: an ``OverflowError``; ``other``: any other exception;
- ``nonfinite``: accepted, and NaN or inf came out (observation, reward or an info value);
- ``finite``: accepted, everything finite;
- ``memory`` / ``hang``: the worker ran out of its address-space cap (4 GiB) or its time (10 s), counted
  apart: a config can be valid and merely large.

The target is 0 ``nonfinite``, 0 ``overflow`` and 0 ``other`` (docs/reliability.md has the counts).
The cases are a deterministic function of ``--seed``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import multiprocessing as mp
import os
import sys
import warnings
from collections import Counter
from typing import Any

import numpy as np

sys.path.insert(0, os.getcwd())  # the checkout in the current folder, not an installed copy

SPECIAL_FLOATS = [
    0.0, -0.0, 5e-324, 1e-320, 1e-308, 1e-300, 1e-100, 1e-12, 1e-6, 1e-3, 0.5, 1.0, 2.0, 7.0, 100.0, 1e3,
    1e6, 1e12, 1e30, 3.4e38, 4e39, 1e100, 1e200, 1e300, 1e307, 1e308, 1.7976931348623157e308,
    math.nan, math.inf, -math.inf, -1.0, -1e300,
]  # fmt: skip
SPECIAL_INTS = [
    0, 1, 2, 3, 5, 10, 17, 100, 1000, 10**4, 10**5, 10**6, 10**7, 10**8, 10**12, 10**20, 2**31, 2**62,
    2**63 - 1, 2**63, 2**64, 10**400, -1, -(2**63),
]  # fmt: skip
MEMORY_CAP = 4 * 2**30
TIMEOUT_S = 10.0


def _float(rng: np.random.Generator) -> Any:
    r = rng.random()
    if r < 0.55:
        return SPECIAL_FLOATS[rng.integers(len(SPECIAL_FLOATS))]
    if r < 0.9:
        return float(10.0 ** rng.uniform(-323, 308.2))
    if r < 0.95:
        return -float(10.0 ** rng.uniform(-10, 300))
    return int(10 ** int(rng.integers(0, 400)))  # a Python int, possibly beyond float range


def _small_float(rng: np.random.Generator) -> float:
    return float(10.0 ** rng.uniform(-4, 1))


def _int(rng: np.random.Generator) -> int:
    if rng.random() < 0.6:
        return SPECIAL_INTS[rng.integers(len(SPECIAL_INTS))]
    return int(rng.integers(0, 200))


def _vec3(rng: np.random.Generator) -> list[Any]:
    v: list[Any] = [0.0, 0.0, 0.0]
    for c in rng.choice(3, size=int(rng.integers(1, 4)), replace=False):
        v[int(c)] = _float(rng) if rng.random() < 0.7 else _small_float(rng)
    return v


def _tree(rng: np.random.Generator, n: int) -> list[list[int]]:
    return [[int(rng.integers(0, i)), i] for i in range(1, n)]


def _unit(rng: np.random.Generator) -> list[float]:
    v = rng.standard_normal(3)
    return (v / np.linalg.norm(v)).tolist()


def _value(name: str, rng: np.random.Generator, n: int) -> Any:
    """A random value for field ``name`` of a config with ``n`` agents."""
    r = rng.random()
    if name == "n_agents":
        return _int(rng) if r < 0.5 else int(rng.integers(1, 30))
    if name in ("graph_seed", "link_delay", "link_jitter", "substeps", "max_steps"):
        return _int(rng) if r < 0.7 else int(rng.integers(0, 50))
    if name == "edges":
        edges = _tree(rng, n)
        if edges and r < 0.7:
            k = int(rng.integers(len(edges)))
            edges[k][int(rng.integers(2))] = _int(rng)
        return edges
    if name == "edge_delays":
        return [_int(rng) if rng.random() < 0.3 else int(rng.integers(0, 20)) for _ in range(max(n - 1, 0))]
    if name == "switching_edges":
        graphs = [_tree(rng, n) for _ in range(int(rng.integers(1, 4)))]
        for g in graphs:
            if g and rng.random() < 0.3:
                g.pop(int(rng.integers(len(g))))  # a link drop
            if g and rng.random() < 0.2:
                g[0][1] = _int(rng)
        return graphs
    if name in ("mode",):
        return ["leaderless", "leader_follower"][int(rng.integers(2))]
    if name == "graph":
        return ["default", "path", "star", "random_tree", "paper_tree"][int(rng.integers(5))]
    if name == "switch_mode":
        return ["cyclic", "random"][int(rng.integers(2))]
    if name == "init_attitude":
        return ["uniform", "near"][int(rng.integers(2))]
    if name in ("directed", "observe_link_age", "include_angular_velocity", "shared_reward"):
        return bool(rng.integers(2))
    if name == "inertia":
        if r < 0.4:
            return np.diag([abs(_float(rng)) if rng.random() < 0.5 else _small_float(rng) for _ in range(3)])
        a = rng.standard_normal((3, 3))
        return (a @ a.T + 0.1 * np.eye(3)) * float(10.0 ** rng.uniform(-300, 300))
    if name == "ref_vectors":
        m = int(rng.integers(2, 5))
        vs = [_unit(rng) for _ in range(m)]
        if r < 0.3:  # nearly collinear
            eps = float(10.0 ** rng.uniform(-16, -3))
            w = np.array(vs[0]) + eps * np.array(vs[1])
            vs[1] = (w / np.linalg.norm(w)).tolist()
        return vs
    if name == "reward_vector_weights":
        return [_float(rng) if rng.random() < 0.5 else _small_float(rng) for _ in range(2)]
    if name in ("disturbance_torque", "quat_d_rate"):
        return _vec3(rng)
    if name == "init_quat":
        q = rng.standard_normal((n, 4))
        return q / np.linalg.norm(q, axis=1, keepdims=True)
    if name == "init_omega":
        scale = _float(rng) if r >= 0.8 else float(10.0 ** rng.uniform(-3, 3))
        return rng.standard_normal((n, 3)) * (scale if isinstance(scale, float) else 1e308)
    if name == "quat_d":
        q = rng.standard_normal(4)
        return q / np.linalg.norm(q)
    if name in ("link_loss",):
        return _float(rng) if r < 0.5 else float(rng.random())
    # every other field is a float
    return _float(rng) if r < 0.75 else _small_float(rng)


def cases(n_cases: int, seed: int) -> list[dict[str, Any]]:
    from quatsync_env import SyncConfig

    fields = [f.name for f in dataclasses.fields(SyncConfig)]
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_cases):
        names = [str(x) for x in rng.choice(fields, size=int(rng.integers(1, 5)), replace=False)]
        kw: dict[str, Any] = {}
        if rng.random() < 0.5:
            kw["mode"] = "leader_follower"
        if "n_agents" in names:
            names.remove("n_agents")
            names.insert(0, "n_agents")
        for name in names:
            n = kw.get("n_agents", 10)
            n = n if isinstance(n, int) and 1 <= n <= 30 else 10
            if name == "switching_edges":
                kw.pop("edges", None)
            if name == "edges" and "switching_edges" in kw:
                continue
            kw[name] = _value(name, rng, n)
        out.append(kw)
    return out


def _finite(*xs: Any) -> bool:
    for x in xs:
        if isinstance(x, dict):
            if not _finite(*x.values()):
                return False
        elif isinstance(x, np.ndarray) and x.dtype.kind in "fc":
            if not np.isfinite(x).all():
                return False
    return True


def _init_worker() -> None:
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP, MEMORY_CAP))


def run_case(kw: dict[str, Any]) -> tuple[str, str]:
    """Build, reset and step one config; returns (outcome, message)."""
    warnings.simplefilter("ignore")
    from quatsync_env import SyncConfig
    from quatsync_env.core import Simulator

    fields = [f.name for f in dataclasses.fields(SyncConfig)]
    try:
        cfg = SyncConfig(**kw)
        sim = Simulator(cfg, n_envs=1)
        sim.reset(seed=0)
        rng = np.random.default_rng(0)
        for _ in range(5):
            obs, rew, _, info = sim.step(rng.uniform(-1, 1, (1, cfg.n_agents, 3)))
            if not _finite(obs, rew, info, sim.quat, sim.omega):
                return "nonfinite", ""
            if sim.terminated[0]:
                break
        return "finite", ""
    except MemoryError:
        return "memory", ""
    except (ValueError, TypeError) as e:
        msg = str(e)
        return ("clean" if any(f in msg for f in fields) else "unnamed"), f"{type(e).__name__}: {msg[:200]}"
    except OverflowError as e:
        return "overflow", f"OverflowError: {str(e)[:200]}"
    except Exception as e:  # noqa: BLE001 - counting every other failure is the point
        return "other", f"{type(e).__name__}: {str(e)[:200]}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("-v", action="store_true", help="print every case that is not clean or finite")
    args = ap.parse_args(argv)
    run_case({})  # compile (or load) the kernels once, before the worker forks
    todo = cases(args.cases, args.seed)
    counts: Counter[str] = Counter()
    ctx = mp.get_context("fork")
    pool = ctx.Pool(1, initializer=_init_worker)
    for k, kw in enumerate(todo):
        res = pool.apply_async(run_case, (kw,))
        try:
            outcome, msg = res.get(timeout=TIMEOUT_S)
        except mp.TimeoutError:
            outcome, msg = "hang", ""
            pool.terminate()
            pool = ctx.Pool(1, initializer=_init_worker)
        counts[outcome] += 1
        if args.v and outcome not in ("clean", "finite"):
            print(f"{k:5d} {outcome:9s} {kw!r:.300} {msg}", flush=True)
    pool.terminate()
    kinds = ("clean", "unnamed", "overflow", "other", "nonfinite", "finite", "memory", "hang")
    print(f"{len(todo)} fuzzed configs (seed {args.seed}):", ", ".join(f"{k} {counts[k]}" for k in kinds))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
