"""Count how the front door handles bad inputs: ``python scripts/fuzz_counts.py``.

Feeds a fixed list of bad values (wrong type, bool, complex, string, NaN, inf, out of range, huge
Python ints, numpy scalars out of range) to every ``SyncConfig`` field (directly and as front-end
overrides), to actions of the three front ends, reset options, seeds and ``Simulator.reset``'s
``env_indices``, and sorts each outcome into:

- ``clean``: a ``ValueError`` / ``TypeError`` whose message names the parameter;
- ``unnamed``: a ``ValueError`` / ``TypeError`` that does not name it;
- ``other``: any other exception (``OverflowError``, ``gymnasium.error.Error``, ...);
- ``nonfinite``: accepted, and NaN or inf came out within 5 steps;
- ``accepted``: accepted silently (coerced);
- ``hang``: no answer within 5 s.

Only APIs that predate the reliability work are used, so the script runs against older checkouts too
(``cd <old checkout> && python <this file>``) for before/after counts (docs/reliability.md).
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import sys
import warnings
from collections import Counter
from typing import Any

import numpy as np

sys.path.insert(0, os.getcwd())  # the checkout in the current folder, not an installed copy

BAD_REAL = [
    float("nan"),
    float("inf"),
    -float("inf"),
    -1.0,
    "1",
    1 + 0j,
    True,
    None,
    [0.5],
    10**400,
    np.float64(-2.0),
    1e308,
]
BAD_INT = [0, -1, 2.0, 1.5, "3", True, None, 2**63, 10**400, np.int64(-3), np.float64(3.0), [3]]
BAD_STR = [3, None, "", "nonsense", ["leaderless"], True]
BAD_BOOL = [1, 0, "yes", None, 2.5, "False"]
BAD_ARRAY = ["heavy", 1 + 2j, [[1, 2], [3]], np.full((3, 3), np.nan), [[True, False, True]] * 3, 7, [[10**400] * 3] * 3]

# per field: the bad values (value-dependent bounds are added below)
FIELD_BAD: dict[str, list[Any]] = {
    "n_agents": BAD_INT + [10**9],
    "mode": BAD_STR,
    "graph": BAD_STR,
    "edges": [[(0, 1.5)], [("0", "1")], [(True, 1)], "star", [(0, 1 + 0j)], [(0,)], 5, [(0, 10**400)]],
    "graph_seed": BAD_INT[1:],
    "inertia": BAD_ARRAY + [np.diag([1e-300, 1e-300, 1e-300]), np.diag([1e300, 1e300, 1e300])],
    "ref_vectors": BAD_ARRAY,
    "measurement_noise_std": BAD_REAL + [1e200],
    "dt": BAD_REAL + [0.0, 1e-320, 100.0],
    "substeps": BAD_INT + [2**62, 10**7],
    "max_steps": [x for x in BAD_INT if x is not None] + [2**70],
    "max_torque": BAD_REAL + [0.0, 1e200],
    "include_angular_velocity": BAD_BOOL,
    "omega_obs_bound": BAD_REAL + [0.0, 1e60],
    "reward_vector_weights": BAD_ARRAY + [[1e308, 1e308]],
    "w_attitude": BAD_REAL,
    "w_leader": BAD_REAL,
    "w_kinetic": BAD_REAL,
    "w_effort": BAD_REAL,
    "shared_reward": BAD_BOOL,
    "init_attitude": BAD_STR,
    "init_max_angle_deg": BAD_REAL + [720.0],
    "init_max_rate": BAD_REAL + [1e6],
    "init_quat": BAD_ARRAY,
    "init_omega": BAD_ARRAY + [np.full((10, 3), 1e200)],
    "quat_d": BAD_ARRAY,
    "aux_quat0": BAD_ARRAY,  # a field of older checkouts only (moved to baselines.VelocityFreeController)
    "controller_gains": [3, "k", [1, 2]],  # likewise: skipped below where it is not a field
    "max_rate": BAD_REAL + [0.0, 1e12],
}
BAD_ACTION = [
    "1",
    1 + 0j,
    True,
    None,
    10**400,
    float("nan"),
    float("inf"),
    [1.0, 2.0],
    [[1 + 1j, 0.0, 0.0]],
    [["a", "b", "c"]],
    [[True, False, True]],
]
BAD_SEED = [1.5, "7", -1, True, 1e30, [1], np.float64(2.0), 2.5, np.int64(-4)]
BAD_INDICES = [[0.5], ["0"], [True], [5], [-1], [[0]], 0.5, "0"]
BAD_OPTIONS = {
    "omega": [[["a"] * 3] * 10, [[1 + 1j] * 3] * 10, [[np.nan] * 3] * 10, [[1e200] * 3] * 10, [[True] * 3] * 10, 7],
    "quat": [[[0, 0, 0, 2.0]] * 10, [["x"] * 4] * 10, [[1j, 0, 0, 1]] * 10, 3],
    "quat_d": [[0, 0, 0, 2.0], "q", [1j, 0, 0, 1]],
}


def _finite(*xs: Any) -> bool:
    for x in xs:
        if isinstance(x, dict):
            if not _finite(*x.values()):
                return False
        elif isinstance(x, (list, tuple)):
            if not _finite(*x):
                return False
        elif isinstance(x, (np.ndarray, float, int, np.generic)) and not isinstance(x, bool):
            if not np.all(np.isfinite(np.asarray(x, dtype=np.float64))):
                return False
    return True


def _run_config(cfg) -> str:
    from quatsync_env.core import Simulator

    sim = Simulator(cfg, n_envs=1)
    sim.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(5):
        out = sim.step(rng.uniform(-1, 1, (1, cfg.n_agents, 3)))
        if not _finite(out[0], out[1], *out[3].values()):
            return "nonfinite"
    return "accepted"


def _case(kind: str, name: str, value: Any) -> tuple[str, str]:
    """Run one case; returns (outcome, message)."""
    warnings.simplefilter("ignore")
    from quatsync_env import SyncConfig
    from quatsync_env.core import Simulator
    from quatsync_env.gym_env import QuatSyncEnv
    from quatsync_env.parallel_env import QuatSyncParallelEnv

    try:
        if kind == "config":
            outcome = _run_config(SyncConfig(**{name: value}))
        elif kind == "override_parallel":
            outcome = _run_config(QuatSyncParallelEnv(**{name: value}).config)
        elif kind == "replace":
            outcome = _run_config(SyncConfig().replace(**{name: value}))
        elif kind in ("action_parallel", "action_gym", "action_sim"):
            if kind == "action_parallel":
                env = QuatSyncParallelEnv(n_agents=3, graph="path")
                env.reset(seed=0)
                out = env.step({a: value if a == "agent_1" else np.zeros(3) for a in env.agents})
            elif kind == "action_gym":
                env = QuatSyncEnv(n_agents=3, graph="path")
                env.reset(seed=0)
                a = np.zeros(9, dtype=object)
                a[4] = value
                out = env.step(value if isinstance(value, str) else a)
            else:
                sim = Simulator(SyncConfig(n_agents=3, graph="path"))
                sim.reset(seed=0)
                a = np.zeros((1, 3, 3), dtype=object)
                a[0, 1, 0] = value
                out = sim.step(a)
            outcome = "accepted" if _finite(*out) else "nonfinite"
        elif kind in ("seed_parallel", "seed_gym", "seed_sim"):
            env = {
                "seed_parallel": lambda: QuatSyncParallelEnv(n_agents=3, graph="path"),
                "seed_gym": lambda: QuatSyncEnv(n_agents=3, graph="path"),
                "seed_sim": lambda: Simulator(SyncConfig(n_agents=3, graph="path")),
            }[kind]()
            env.reset(seed=value)
            outcome = "accepted"
        elif kind == "env_indices":
            sim = Simulator(SyncConfig(n_agents=3, graph="path"), n_envs=2)
            sim.reset(seed=0)
            sim.reset(env_indices=value)
            outcome = "accepted"
        elif kind == "options":
            env = QuatSyncParallelEnv(mode="leader_follower")
            env.reset(seed=0, options={name: value})
            out = env.step({a: np.zeros(3) for a in env.agents})
            outcome = "accepted" if _finite(*out) else "nonfinite"
        else:
            raise AssertionError(kind)
        return outcome, ""
    except (ValueError, TypeError) as e:
        msg = str(e)
        return ("clean" if name in msg else "unnamed"), f"{type(e).__name__}: {msg[:160]}"
    except Exception as e:  # noqa: BLE001 - counting every other failure is the point
        return "other", f"{type(e).__name__}: {str(e)[:160]}"


def cases() -> list[tuple[str, str, Any]]:
    from quatsync_env import SyncConfig

    fields = {f.name for f in dataclasses.fields(SyncConfig)}
    out = []
    for name, values in FIELD_BAD.items():
        if name not in fields:
            continue  # a field this checkout does not have
        for v in values:
            out.append(("config", name, v))
            out.append(("override_parallel", name, v))
            out.append(("replace", name, v))
    for v in BAD_ACTION:
        for kind in ("action_parallel", "action_gym", "action_sim"):
            out.append((kind, "action", v))
    for v in BAD_SEED:
        for kind in ("seed_parallel", "seed_gym", "seed_sim"):
            out.append((kind, "seed", v))
    for v in BAD_INDICES:
        out.append(("env_indices", "env_indices", v))
    for name, values in BAD_OPTIONS.items():
        for v in values:
            out.append(("options", name, v))
    return out


def main(argv: list[str] | None = None) -> int:
    verbose = "-v" in (argv or sys.argv[1:])
    todo = cases()
    counts: Counter[str] = Counter()
    ctx = mp.get_context("fork")
    pool = ctx.Pool(1)
    for kind, name, value in todo:
        res = pool.apply_async(_case, (kind, name, value))
        try:
            outcome, msg = res.get(timeout=5)
        except mp.TimeoutError:
            outcome, msg = "hang", ""
            pool.terminate()
            pool = ctx.Pool(1)
        counts[outcome] += 1
        if verbose and outcome != "clean":
            print(f"{outcome:9s} {kind:18s} {name}={value!r:.60} {msg}")
    pool.terminate()
    total = sum(counts.values())
    kinds = ("clean", "unnamed", "other", "nonfinite", "accepted", "hang")
    print(f"{total} bad inputs:", ", ".join(f"{k} {counts[k]}" for k in kinds))
    print(f"clean error naming the parameter: {100.0 * counts['clean'] / total:.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
