"""The step (``quatsync_env.pipeline``, one implementation) against an independent numpy oracle
(``tests/oracle_step.py``), run compiled and as plain Python, and the glue around it.

Every output of ``Simulator.step`` (state, observations, rewards, reward terms, metrics, clip counts)
must agree with the oracle to 1e-12 over many steps, in both modes, with and without the rate in
the observation, on several graphs and at high rates (adaptive substeps). No timing is asserted
here: speed is measured by ``python -m benchmarks.benchmark``.
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import oracle_step
import pytest

from quatsync_env.config import SyncConfig
from quatsync_env.core import Simulator
from quatsync_env.parallel_env import QuatSyncParallelEnv, per_agent_info, per_agent_infos

TOL = 1e-12

CONFIGS = {
    "paper_tree": {},
    "leader_follower_omega": {"mode": "leader_follower", "include_angular_velocity": True},
    "leader_follower_fixed_qd": {"mode": "leader_follower", "quat_d": (0.0, 0.0, np.sin(0.5), np.cos(0.5))},
    "random_tree_shared_substeps": {
        "n_agents": 25,
        "graph": "random_tree",
        "graph_seed": 3,
        "shared_reward": True,
        "substeps": 3,
    },
    "star_omega": {"n_agents": 7, "graph": "star", "include_angular_velocity": True, "omega_obs_bound": 0.5},
    "path_three_vectors": {
        "n_agents": 5,
        "graph": "path",
        "ref_vectors": ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
        "reward_vector_weights": (1.0, 0.5, 2.0),
        "w_effort": 0.3,
        "max_torque": 0.2,
    },
    "single_agent": {"n_agents": 1},
    "noise": {"measurement_noise_std": 0.02, "mode": "leader_follower"},
    "precision_shared": {"w_precision": 1.0, "shared_reward": True, "mode": "leader_follower"},
    "ring": {"graph": "ring", "n_agents": 6},  # (a NotATreeWarning, filtered in the test)
    "directed_tree_leader_follower": {
        "n_agents": 6,
        "edges": ((0, 1), (0, 2), (1, 3), (1, 4), (2, 5), (5, 2)),
        "directed": True,
        "mode": "leader_follower",
    },
    "per_agent_inertia_near": {
        "n_agents": 4,
        "graph": "path",
        "inertia": np.stack([np.diag([0.02, 0.03, 0.04]) * (1.0 + 0.1 * k) for k in range(4)])
        + np.array([[0.0, 0.001, 0.0], [0.001, 0.0, 0.0], [0.0, 0.0, 0.0]]),
        "init_attitude": "near",
        "dt": 0.02,
    },
}


def _noise_draws(sim: Simulator) -> np.ndarray | None:
    """The standard normal draws the next step takes from each copy's generator (without consuming them)."""
    if sim.config.measurement_noise_std <= 0:
        return None
    shape = (sim.n_agents, sim.config.n_vectors, 3)
    return np.stack([copy.deepcopy(r).standard_normal(shape) for r in sim.rngs])


def _check_against_oracle(sim: Simulator, action: np.ndarray) -> dict:
    q, w, obs, rew, info = oracle_step.step(sim, action, _noise_draws(sim))
    obs_s, rew_s, _, info_s = sim.step(action)
    np.testing.assert_allclose(sim.quat, q, rtol=0, atol=TOL)
    np.testing.assert_allclose(sim.omega, w, rtol=0, atol=TOL)
    np.testing.assert_allclose(obs_s, obs, rtol=0, atol=TOL)
    np.testing.assert_allclose(rew_s, rew, rtol=0, atol=TOL)
    assert sorted(info_s) == sorted(info)
    for k in info:
        assert info_s[k].shape == info[k].shape and info_s[k].dtype.kind == info[k].dtype.kind, k
        np.testing.assert_allclose(info_s[k], info[k], rtol=0, atol=TOL, err_msg=k)
    return info_s


@pytest.mark.filterwarnings("ignore::quatsync_env.graph.NotATreeWarning")
@pytest.mark.parametrize("name", list(CONFIGS))
def test_step_matches_the_numpy_oracle_over_many_steps(name: str) -> None:
    cfg = SyncConfig(max_steps=60, **CONFIGS[name])
    sim = Simulator(cfg, 3)
    obs0 = sim.reset(seed=11)
    if cfg.measurement_noise_std == 0:
        np.testing.assert_allclose(obs0, oracle_step.observe(sim, sim.quat, sim.omega, sim.quat_d,
                                                             oracle_step.body_vectors(sim.quat, cfg.ref_vectors)),
                                   rtol=0, atol=TOL)  # fmt: skip
    rng = np.random.default_rng(5)
    n_clipped = 0
    for t in range(150):
        action = rng.uniform(-1.3, 1.3, (3, cfg.n_agents, 3))  # some entries clipped
        info = _check_against_oracle(sim, action)
        n_clipped += info["clipped"].sum()
        done = np.flatnonzero(sim.steps >= sim.horizon)
        if t == 80:
            done = np.array([1])  # a partial reset in mid-episode, continuing each copy's generator
        if done.size:
            sim.reset(env_indices=done)
    assert n_clipped > 0


@pytest.mark.parametrize(
    "overrides",
    [{"n_agents": 6, "graph": "path"}, {"n_agents": 6, "graph": "path", "substeps": 4, "max_torque": 0.5}],
)
def test_adaptive_substeps_match_the_oracle_from_fast_spinning_states(overrides: dict) -> None:
    """From random states up to 20 rad/s, where most bodies take more RK4 substeps than configured."""
    cfg = SyncConfig(**overrides)
    sim = Simulator(cfg, n_envs=5)
    sim.reset(seed=1)
    rng = np.random.default_rng(0)
    n_adapted = 0
    for _ in range(20):
        quat = rng.standard_normal((5, 6, 4))
        sim.set_state(quat=quat / np.linalg.norm(quat, axis=-1, keepdims=True), omega=rng.uniform(-20, 20, (5, 6, 3)))
        action = rng.uniform(-1.0, 1.0, (5, 6, 3))
        counts = oracle_step.substep_counts(sim.omega, cfg.max_torque * action, *cfg.substep_rule, cfg.substeps)
        n_adapted += int((counts > cfg.substeps).sum())
        _check_against_oracle(sim, action)
    assert n_adapted > 30


_SCRIPT = textwrap.dedent(
    """
    import sys, numpy as np
    from quatsync_env.config import SyncConfig
    from quatsync_env.core import Simulator
    out = {}
    for name, kw in {"lf": dict(mode="leader_follower", include_angular_velocity=True, measurement_noise_std=0.01),
                     "chan": dict(n_agents=4, graph="ring", link_delay=2, link_jitter=1, link_loss=0.3,
                                  observe_link_age=True, disturbance_std=0.01, measurement_bias_std=0.02)}.items():
        sim = Simulator(SyncConfig(**kw), 2)
        o = [sim.reset(seed=3).copy()]
        rng = np.random.default_rng(0)
        for _ in range(8):
            o.append(sim.step(rng.uniform(-1.2, 1.2, (2, sim.n_agents, 3)))[0].copy())
        out[name] = np.stack(o)
        out[name + "_quat"] = sim.quat
    np.savez(sys.argv[1], backend=sim.backend, **out)
    """
)


@pytest.mark.slow
def test_stages_run_as_plain_python_with_the_same_results(tmp_path) -> None:
    """``NUMBA_DISABLE_JIT=1`` runs the very same stage functions as Python: bit-identical results."""
    results = {}
    for mode, flag in (("python", "1"), ("compiled", "0")):
        path = tmp_path / f"{mode}.npz"
        env = dict(os.environ, NUMBA_DISABLE_JIT=flag)
        subprocess.run([sys.executable, "-c", _SCRIPT, str(path)], check=True, env=env, timeout=600)
        results[mode] = np.load(path)
    assert str(results["python"]["backend"]) == "python" and str(results["compiled"]["backend"]) == "numba"
    for k in ("lf", "lf_quat", "chan", "chan_quat"):
        np.testing.assert_array_equal(results["python"][k], results["compiled"][k], err_msg=k)


def test_outputs_are_fresh_arrays_and_inputs_untouched() -> None:
    """A step returns new arrays: results kept from an earlier step and the caller's action array are
    never overwritten."""
    sim = Simulator(SyncConfig(), n_envs=2)
    sim.reset(seed=0)
    action = np.full((2, 10, 3), 0.5)
    action[0, 0, 0] = 3.0  # clipped inside, must stay 3.0 here
    q_before = sim.quat
    obs1, rew1, _, info1 = sim.step(action)
    kept = (obs1.copy(), rew1.copy(), {k: v.copy() for k, v in info1.items()}, q_before.copy())
    sim.step(action)
    assert action[0, 0, 0] == 3.0
    np.testing.assert_array_equal(obs1, kept[0])
    np.testing.assert_array_equal(rew1, kept[1])
    for k, v in info1.items():
        np.testing.assert_array_equal(v, kept[2][k])
    np.testing.assert_array_equal(q_before, kept[3])


def test_non_contiguous_readonly_and_float32_inputs_give_the_same_step() -> None:
    cfg = SyncConfig(mode="leader_follower")
    a, b = Simulator(cfg, 2), Simulator(cfg, 2)
    a.reset(seed=4)
    b.reset(seed=4)
    base = np.random.default_rng(1).uniform(-1, 1, (3, 10, 2)).astype(np.float32)
    action = base.transpose(2, 1, 0)  # (2, 10, 3), not C-contiguous, float32
    ro = np.broadcast_to(np.float64(0.25), (2, 10, 3))  # read-only view
    for x in (action, ro):
        out_a, out_b = a.step(x), b.step(np.ascontiguousarray(x, dtype=np.float64))
        np.testing.assert_array_equal(out_a[0], out_b[0])
        np.testing.assert_array_equal(out_a[1], out_b[1])


def test_nan_state_shows_in_the_metrics() -> None:
    """A diverged copy shows NaN in its metrics (as ``np.max`` would); the others are unaffected. The
    state is written directly: ``set_state`` refuses NaN, and no finite input leads there."""
    cfg = SyncConfig(mode="leader_follower", include_angular_velocity=True)
    sims = [Simulator(cfg, 2) for _ in range(2)]
    for s in sims:
        s.reset(seed=2)
    sims[0].omega[1, 3, 0] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        out = sims[0].step(np.zeros((2, 10, 3)))
    ref = sims[1].step(np.zeros((2, 10, 3)))
    for k in ("max_edge_angle_deg", "max_omega", "max_angle_to_ref_deg"):
        assert np.isnan(out[3][k][1]), k
        assert out[3][k][0] == ref[3][k][0], k
    np.testing.assert_array_equal(out[0][0], ref[0][0])


def test_backend_reports_compiled_execution() -> None:
    assert Simulator(SyncConfig()).backend == "numba"
    with pytest.raises(TypeError, match="backend"):
        Simulator(SyncConfig(), backend="numba")  # type: ignore[call-arg]


def test_per_agent_infos_equals_per_agent_info() -> None:
    sim = Simulator(SyncConfig(mode="leader_follower"), n_envs=2)
    sim.reset(seed=0)
    _, _, _, info = sim.step(np.full((2, 10, 3), 2.0))
    info["flag"] = np.ones((2, 10), dtype=bool)  # a bool array converts through float() as before
    for b in range(2):
        batched = per_agent_infos(info, b)
        for i in range(10):
            single = per_agent_info(info, b, i)
            assert batched[i] == single
            assert [type(v) for v in batched[i].values()] == [type(v) for v in single.values()]


def test_parallel_env_action_fast_path_keeps_validation() -> None:
    env = QuatSyncParallelEnv()
    env.reset(seed=0)
    good = {a: np.zeros(3) for a in env.possible_agents}
    for bad_value, match in ((np.array([0.0, np.nan, 0.0]), "agent_4.*not finite"), (np.zeros(4), "agent_4.*shape")):
        acts = dict(good, agent_4=bad_value)
        with pytest.raises(ValueError, match=match):
            env.step(acts)
    with pytest.raises(ValueError, match="agent_2.*numeric"):
        env.step(dict(good, agent_2="abc"))
    env.step({a: [0.1, -0.2, 0.3] for a in env.possible_agents})
