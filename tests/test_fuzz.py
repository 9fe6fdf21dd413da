"""Property-based fuzzing of the front door (hypothesis): every input either raises a clean
``ValueError`` / ``TypeError`` naming the parameter, or is accepted and then gives finite, in-Box
results. ``python scripts/fuzz_counts.py`` counts a fixed list of bad inputs the same way."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from quatsync_env import SyncConfig
from quatsync_env.core import RESET_OPTION_KEYS, Simulator
from quatsync_env.graph import random_tree_edges
from quatsync_env.gym_env import QuatSyncEnv
from quatsync_env.parallel_env import QuatSyncParallelEnv

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

scalars = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-5, max_value=200),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.integers(min_value=-3, max_value=40),
    st.booleans(),
    st.none(),
    st.text(max_size=4),
    st.sampled_from(["leaderless", "leader_follower", "near", "star", "path", "random_tree", "1", "0.5"]),
    st.complex_numbers(max_magnitude=10, allow_nan=False),
    st.builds(np.float64, st.floats(-10, 10)),
    st.builds(np.int64, st.integers(-10, 20)),
)
arrays = st.one_of(
    scalars,
    st.lists(scalars, max_size=4),
    st.lists(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=3, max_size=3), max_size=11),
    st.lists(st.lists(st.floats(-2, 2), min_size=4, max_size=4), min_size=10, max_size=10),
)
FIELDS = [f.name for f in dataclasses.fields(SyncConfig)]
OPTIONAL = {"max_steps", "edges", "edge_delays", "init_quat", "init_omega", "quat_d", "switching_edges"}
NOT_NUMERIC = {
    "mode",
    "graph",
    "init_attitude",
    "switch_mode",
    "include_angular_velocity",
    "shared_reward",
    "directed",
    "observe_link_age",
}


def _coercible_junk(value) -> bool:
    """True if ``value`` holds something that is not a real number (bool, complex, str, None, a Python
    int beyond float range): such input must be refused, never coerced."""
    if isinstance(value, (list, tuple)):
        return any(_coercible_junk(v) for v in value)
    if isinstance(value, np.ndarray):
        return value.dtype.kind not in "iuf"
    if isinstance(value, (bool, np.bool_, complex, str, type(None))):
        return True
    if isinstance(value, int) and abs(value) > 1e308:
        return True
    return False


def _assert_runs_finite(cfg: SyncConfig, n_steps: int = 5, seed: int = 0) -> None:
    env = QuatSyncParallelEnv(cfg)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(n_steps):
        space = env.observation_space(env.possible_agents[0])
        assert all(space.contains(o) for o in obs.values())
        if not env.agents:
            break
        obs, rew, term, trunc, infos = env.step({a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.agents})
        assert np.isfinite(list(rew.values())).all()
        assert all(np.isfinite(v) for i in infos.values() for v in i.values() if isinstance(v, float))


def _clean(e: BaseException, name: str) -> None:
    assert isinstance(e, (ValueError, TypeError)), f"{type(e).__name__}: {e}"
    assert name in str(e), f"the error does not name {name!r}: {e}"


@SETTINGS
@given(name=st.sampled_from(FIELDS), value=arrays, how=st.sampled_from(["config", "override", "replace", "gym"]))
def test_config_fields_and_overrides(name: str, value, how: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the property is about errors and results, not warnings
        try:
            if how == "config":
                cfg = SyncConfig(**{name: value})
            elif how == "override":
                cfg = QuatSyncParallelEnv(**{name: value}).config
            elif how == "replace":
                cfg = SyncConfig(n_agents=5, graph="star").replace(**{name: value})
            else:
                cfg = QuatSyncEnv(**{name: value}).config
        except Exception as e:  # noqa: BLE001 - the property under test
            _clean(e, name)
            return
        if name not in NOT_NUMERIC and not (value is None and name in OPTIONAL):
            assert not _coercible_junk(value), f"{name}={value!r} was coerced"
        _assert_runs_finite(cfg)


def _action_values():
    bad = st.one_of(
        scalars,
        st.lists(scalars, min_size=3, max_size=3),
        st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=5),
    )
    return st.one_of(bad, st.lists(st.floats(-1e300, 1e300), min_size=3, max_size=3))


@SETTINGS
@given(value=_action_values(), front=st.sampled_from(["parallel", "gym", "sim", "vector", "aec"]))
def test_actions(value, front: str) -> None:
    n = 3
    try:
        if front == "vector":
            from quatsync_env.vector_env import QuatSyncVectorEnv

            venv = QuatSyncVectorEnv(2, n_agents=n, graph="path")
            venv.reset(seed=0)
            row = value if isinstance(value, list) and len(value) == 3 else [value] * 3
            a = [[0.0] * 3 * n, [0.0] * 3 + list(row) + [0.0] * 3]  # a nested list: no object array
            obs, rew, *_ = venv.step(a)
            assert venv.observation_space.contains(obs) and np.isfinite(rew).all()
        elif front == "aec":
            import quatsync_env

            env = quatsync_env.env(n_agents=n, graph="path")
            env.reset(seed=0)
            env.step(np.zeros(3))
            env.step(value)
            assert env.agent_selection == "agent_2"
        elif front == "parallel":
            env = QuatSyncParallelEnv(n_agents=n, graph="path")
            env.reset(seed=0)
            out = env.step({a: (value if a == "agent_1" else np.zeros(3)) for a in env.agents})
            obs, rew = out[0], out[1]
            assert all(env.observation_space(a).contains(o) for a, o in obs.items())
            assert np.isfinite(list(rew.values())).all()
        elif front == "gym":
            env = QuatSyncEnv(n_agents=n, graph="path")
            env.reset(seed=0)
            a = np.array([0.0] * 3 * n, dtype=object)
            a[3:6] = value if isinstance(value, list) and len(value) == 3 else [value] * 3
            obs, rew, *_ = env.step(a)
            assert env.observation_space.contains(obs) and np.isfinite(rew)
        else:
            sim = Simulator(SyncConfig(n_agents=n, graph="path"))
            sim.reset(seed=0)
            a = np.zeros((1, n, 3), dtype=object)
            a[0, 1] = value if isinstance(value, list) and len(value) == 3 else [value] * 3
            obs, rew, _, info = sim.step(a)
            assert np.isfinite(obs).all() and np.isfinite(rew).all()
    except Exception as e:  # noqa: BLE001
        _clean(e, "action")
        return
    assert not _coercible_junk(value), f"action {value!r} was coerced"


@SETTINGS
@given(
    key=st.sampled_from(list(RESET_OPTION_KEYS)),
    value=arrays,
    mode=st.sampled_from(["leaderless", "leader_follower"]),
)
def test_reset_options(key: str, value, mode: str) -> None:
    env = QuatSyncParallelEnv(mode=mode)
    try:
        env.reset(seed=0, options={key: value})
    except Exception as e:  # noqa: BLE001
        _clean(e, key)
        return
    assert value is None or not _coercible_junk(value), f"options[{key!r}] = {value!r} was coerced"
    _assert_runs_finite(env.config, n_steps=3)


@SETTINGS
@given(seed=scalars, front=st.sampled_from(["parallel", "gym", "sim"]), indices=st.none() | arrays)
def test_seeds_and_env_indices(seed, front: str, indices) -> None:
    env = {
        "parallel": lambda: QuatSyncParallelEnv(n_agents=2, graph="path"),
        "gym": lambda: QuatSyncEnv(n_agents=2, graph="path"),
        "sim": lambda: Simulator(SyncConfig(n_agents=2, graph="path"), n_envs=3),
    }[front]()
    try:
        if front == "sim":
            env.reset(seed=seed, env_indices=indices)
        else:
            env.reset(seed=seed)
    except Exception as e:  # noqa: BLE001
        assert isinstance(e, (ValueError, TypeError)), f"{type(e).__name__}: {e}"
        assert "seed" in str(e) or "env_indices" in str(e), str(e)
        return
    assert seed is None or (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0)


@pytest.mark.parametrize("value", [1.5, "7", True, -1, np.float64(2.0)])
def test_bad_seeds_named(value) -> None:
    for env in (QuatSyncParallelEnv(n_agents=2, graph="path"), QuatSyncEnv(n_agents=2, graph="path")):
        with pytest.raises(ValueError, match="seed"):
            env.reset(seed=value)


def test_numpy_scalars_are_accepted_and_stored_as_python_values() -> None:
    cfg = SyncConfig(n_agents=np.int64(3), dt=np.float32(0.02), max_steps=np.int32(7), shared_reward=np.bool_(True))
    assert type(cfg.n_agents) is int and type(cfg.dt) is float and type(cfg.max_steps) is int
    assert type(cfg.shared_reward) is bool
    import json

    json.dumps(cfg.to_dict())
    sim = Simulator(cfg, n_envs=np.int64(2))
    sim.reset(seed=np.int64(4), env_indices=np.array([1], dtype=np.int32))
    _assert_runs_finite(cfg)


def test_explicit_edges_survive_replace() -> None:
    star = ((0, 1), (0, 2), (0, 3), (0, 4))
    c = SyncConfig(n_agents=5, edges=star)
    assert c.replace(n_agents=5).edges == star
    assert c.replace(graph_seed=3).edges == star
    assert c.replace(dt=0.02).edges == star
    # derived graphs are derived again
    assert SyncConfig(n_agents=6, graph="random_tree").replace(graph_seed=3).edges == random_tree_edges(6, 3)
    assert SyncConfig(n_agents=5).replace(graph="star").edges == star


@pytest.mark.parametrize(
    "overrides,match",
    [
        (dict(substeps=2**63), "substeps"),
        (dict(dt=1e-320), "dt"),
        (dict(dt=100.0), "dt"),
        (dict(n_agents=np.int64(0)), "n_agents"),
        (dict(inertia=np.diag([0.02, 0.02, 0.03]) + np.triu(np.full((3, 3), 1e-14), 1)), None),
        (dict(max_torque=1e6), "max_rate"),
        (dict(omega_obs_bound=1e40), "omega_obs_bound"),
        (dict(edges=((0, 1.0), (1, 2))), "edges"),
        (dict(n_agents=3, edges=((0, True), (1, 2))), "edges"),
        (dict(n_agents=2, edges=[(0, 10**20)]), r"edges: graph edge \(0, 100000000000000000000\): agent index"),
        (dict(n_agents=3, switching_edges=[[(0, 1), (1, 2)], [(0, 2**64)]]), r"switching_edges\[1\]"),
        (dict(mode="leader_follower", quat_d_rate=(1e300, 0, 0)), "quat_d_rate .* above max_rate"),
        (dict(mode="leader_follower", quat_d_rate=(0, 0, 101.0)), "quat_d_rate"),
        (dict(w_precision=1.0, precision_eps=1e-320), "precision_eps = 1e-320 with w_precision = 1.0"),
        (dict(w_precision=1.0, w_attitude=1e300), "precision_eps"),
        (dict(n_agents=3, switching_edges=[[(0, 1), (1, 2)], [(0, 2)]], switch_period=1e308), "switch_period"),
        (dict(inertia=np.diag([1e308, 1e308, 1e-3])), "inertia entries must be at most 1e.100"),
        (dict(n_agents=1000, graph="path", link_delay=100000), r"channel state needs 4.47 GiB per environment copy"),
        (dict(n_agents=1000, graph="path", link_delay=50000, link_jitter=50000), "link_jitter"),
    ],
)
def test_values_valid_in_type_but_not_in_practice(overrides, match) -> None:
    if match is None:  # tiny asymmetry at rounding level: accepted, symmetrised, runs finite
        cfg = SyncConfig(**overrides)
        np.testing.assert_array_equal(cfg.inertia[0], cfg.inertia[0].T)
        _assert_runs_finite(cfg)
        return
    with pytest.raises(ValueError, match=match):
        SyncConfig(**overrides)


def test_bounded_values_near_their_bounds_run_finite() -> None:
    """Just inside each new bound the scenario is accepted and runs finite."""
    edge = [(0, 1), (1, 2)]
    for kw in (
        dict(mode="leader_follower", quat_d_rate=(0.0, 0.0, 100.0), max_steps=5),
        dict(w_precision=1.0, precision_eps=1e-290, max_steps=5),
        dict(n_agents=3, switching_edges=[edge, [(0, 2)]], switch_period=1e10, max_steps=5),
        dict(n_agents=100, graph="path", link_delay=10_000, max_steps=5),
    ):
        _assert_runs_finite(SyncConfig(**kw))


def test_config_fuzz_sample_is_clean_or_finite() -> None:
    """A sample of ``scripts/fuzz_configs.py``'s cases (small networks only, for time): every case is a clean
    error naming a field or runs finite; none overflows, none gives NaN or inf."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "scripts" / "fuzz_configs.py"
    spec = importlib.util.spec_from_file_location("fuzz_configs", path)
    assert spec is not None and spec.loader is not None
    fz = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fz)
    todo = [kw for kw in fz.cases(400, seed=7) if not (isinstance(kw.get("n_agents"), int) and kw["n_agents"] > 1000)]
    assert len(todo) > 350
    outcomes = {}
    for kw in todo:
        outcome, msg = fz.run_case(kw)
        outcomes.setdefault(outcome, []).append((kw, msg))
    assert set(outcomes) <= {"clean", "finite"}, {k: v[:2] for k, v in outcomes.items() if k not in ("clean", "finite")}
    assert len(outcomes.get("clean", [])) > 100 and len(outcomes.get("finite", [])) > 100
