"""The numba fast path (quatsync_env._fast) against the plain-numpy reference path.

Every output of ``Simulator.step`` (state, observations, rewards, reward terms, metrics, clip
counts, truncation) must agree to 1e-12 between ``backend="numba"`` and ``backend="numpy"`` over
many steps, in both modes, with and without the rate in the observation, on several graphs; the
front ends' optimised glue (ParallelEnv dicts, Gymnasium env) must return what the plain path
gives. No timing is asserted here: speed is measured by ``python -m benchmarks.benchmark``.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from quatsync_env import _fast, dynamics
from quatsync_env.config import SyncConfig
from quatsync_env.core import Simulator
from quatsync_env.gym_env import QuatSyncEnv
from quatsync_env.parallel_env import QuatSyncParallelEnv, per_agent_info, per_agent_infos

pytestmark = pytest.mark.skipif(not _fast.AVAILABLE, reason="numba is a declared dependency; install it")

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
    "per_agent_inertia_near": {
        "n_agents": 4,
        "graph": "path",
        "inertia": np.stack([np.diag([0.02, 0.03, 0.04]) * (1.0 + 0.1 * k) for k in range(4)])
        + np.array([[0.0, 0.001, 0.0], [0.001, 0.0, 0.0], [0.0, 0.0, 0.0]]),
        "init_attitude": "near",
        "dt": 0.02,
    },
}


def _pair(cfg: SyncConfig, n_envs: int) -> tuple[Simulator, Simulator]:
    return Simulator(cfg, n_envs, backend="numpy"), Simulator(cfg, n_envs, backend="numba")


def _assert_step_equal(out_ref, out_fast) -> None:
    obs_r, rew_r, tr_r, info_r = out_ref
    obs_f, rew_f, tr_f, info_f = out_fast
    assert obs_f.shape == obs_r.shape and obs_f.dtype == obs_r.dtype
    np.testing.assert_allclose(obs_f, obs_r, rtol=0, atol=TOL)
    assert rew_f.shape == rew_r.shape and rew_f.dtype == rew_r.dtype
    np.testing.assert_allclose(rew_f, rew_r, rtol=0, atol=TOL)
    np.testing.assert_array_equal(tr_f, tr_r)
    assert list(info_f) == list(info_r), "info keys (and their order) must match"
    for k in info_r:
        assert info_f[k].shape == info_r[k].shape, k
        assert info_f[k].dtype == info_r[k].dtype, k
        np.testing.assert_allclose(info_f[k], info_r[k], rtol=0, atol=TOL, err_msg=k)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_step_matches_plain_path_over_many_steps(name: str) -> None:
    cfg = SyncConfig(max_steps=60, **CONFIGS[name])
    ref, fast = _pair(cfg, n_envs=3)
    ref.reset(seed=11)
    fast.reset(seed=11)
    rng = np.random.default_rng(5)
    n_clipped = 0
    for t in range(150):
        # some actions outside [-1, 1]: clipping and its count are part of the step
        action = rng.uniform(-1.3, 1.3, (3, cfg.n_agents, 3))
        out_r, out_f = ref.step(action), fast.step(action)
        _assert_step_equal(out_r, out_f)
        n_clipped += out_r[3]["clipped"].sum()
        np.testing.assert_allclose(fast.quat, ref.quat, rtol=0, atol=TOL)
        np.testing.assert_allclose(fast.omega, ref.omega, rtol=0, atol=TOL)
        np.testing.assert_array_equal(fast.steps, ref.steps)
        done = np.flatnonzero(out_r[2])
        if t == 80:  # a partial reset in mid-episode, continuing each copy's generator
            done = np.array([1])
        if done.size:
            np.testing.assert_allclose(fast.reset(env_indices=done), ref.reset(env_indices=done), rtol=0, atol=TOL)
    assert n_clipped > 0  # the clipping branch was exercised


def test_integration_matches_rk4_reference_from_fast_spinning_states() -> None:
    """The kernel's state update against ``dynamics.integrate_adaptive`` (the plain RK4 of eqs. 1-2
    with the per-body substep counts of ``dynamics.substep_counts``), one control period from random
    states up to 20 rad/s, 1 and 4 substeps; the adaptive counts are exercised."""
    rng = np.random.default_rng(0)
    n_adapted = 0
    for substeps in (1, 4):
        cfg = SyncConfig(n_agents=6, graph="path", substeps=substeps, max_torque=0.5)
        sim = Simulator(cfg, n_envs=5, backend="numba")
        sim.reset(seed=1)
        for _ in range(20):
            quat = rng.standard_normal((5, 6, 4))
            quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
            omega = rng.uniform(-20.0, 20.0, (5, 6, 3))
            sim.set_state(quat=quat, omega=omega)
            action = rng.uniform(-1.0, 1.0, (5, 6, 3))
            counts = dynamics.substep_counts(omega, cfg.max_torque * action, *cfg.substep_rule, substeps)
            n_adapted += int((counts > substeps).sum())
            q_ref, w_ref = dynamics.integrate_adaptive(
                quat, omega, cfg.max_torque * action, sim.inertia, sim.inertia_inv, cfg.dt, counts, substeps
            )
            sim.step(action)
            np.testing.assert_allclose(sim.quat, q_ref, rtol=0, atol=TOL)
            np.testing.assert_allclose(sim.omega, w_ref, rtol=0, atol=TOL)
    assert n_adapted > 100


def test_outputs_are_fresh_arrays_and_inputs_untouched() -> None:
    """Like the plain path, a step returns new arrays: results kept from an earlier step and the
    caller's action array are never overwritten."""
    sim = Simulator(SyncConfig(), n_envs=2, backend="numba")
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


def test_non_contiguous_readonly_and_float32_inputs() -> None:
    cfg = SyncConfig(mode="leader_follower")
    ref, fast = _pair(cfg, n_envs=2)
    ref.reset(seed=4)
    fast.reset(seed=4)
    base = np.random.default_rng(1).uniform(-1, 1, (3, 10, 2)).astype(np.float32)
    action = base.transpose(2, 1, 0)  # (2, 10, 3), not C-contiguous, float32
    ro = np.broadcast_to(np.float64(0.25), (2, 10, 3))  # read-only view
    for a in (action, ro):
        _assert_step_equal(ref.step(a), fast.step(a))


def test_nan_state_propagates_like_numpy() -> None:
    """A diverged copy shows NaN in its metrics on both paths (np.max keeps NaN). The state is written
    directly: ``set_state`` refuses NaN, and no finite input leads there (``tests/test_reliability.py``)."""
    cfg = SyncConfig(mode="leader_follower", include_angular_velocity=True)
    ref, fast = _pair(cfg, n_envs=2)
    for s in (ref, fast):
        s.reset(seed=2)
        s.omega[1, 3, 0] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        out_r = ref.step(np.zeros((2, 10, 3)))
    out_f = fast.step(np.zeros((2, 10, 3)))
    for k in ("max_edge_angle_deg", "max_omega", "max_angle_to_ref_deg"):
        assert np.isnan(out_r[3][k][1]) and np.isnan(out_f[3][k][1]), k
        np.testing.assert_allclose(out_f[3][k][0], out_r[3][k][0], rtol=0, atol=TOL)
    np.testing.assert_allclose(out_f[0], out_r[0], rtol=0, atol=TOL, equal_nan=True)
    np.testing.assert_allclose(out_f[1], out_r[1], rtol=0, atol=TOL, equal_nan=True)


def test_backend_argument() -> None:
    cfg = SyncConfig()
    assert Simulator(cfg).backend == "numba"
    assert Simulator(cfg, backend="numpy").backend == "numpy"
    with pytest.raises(ValueError, match="backend"):
        Simulator(cfg, backend="cuda")


@pytest.mark.parametrize("overrides", [{}, {"mode": "leader_follower", "include_angular_velocity": True}])
def test_parallel_env_dicts_match_plain_path(overrides: dict) -> None:
    """The ParallelEnv's batched glue (one action conversion, ``per_agent_infos``) on the fast core
    gives exactly the dicts of the plain core, value types included."""
    envs = [QuatSyncParallelEnv(max_steps=40, **overrides) for _ in range(2)]
    envs[0].sim.backend = "numpy"
    for e in envs:
        e.reset(seed=3)
    rng = np.random.default_rng(9)
    for t in range(100):
        acts = {a: rng.uniform(-1.2, 1.2, 3).astype(np.float32) for a in envs[0].possible_agents}
        outs = [e.step(acts) for e in envs]
        (o0, r0, te0, tr0, i0), (o1, r1, te1, tr1, i1) = outs
        assert list(o1) == list(o0) and list(i1) == list(i0) and list(r1) == list(r0)
        for a in o0:
            assert o1[a].dtype == np.float32 and o1[a].shape == o0[a].shape
            np.testing.assert_allclose(o1[a], o0[a], rtol=0, atol=1e-6)  # float32 rounding of equal doubles
            assert type(r1[a]) is float and abs(r1[a] - r0[a]) <= TOL
            assert list(i1[a]) == list(i0[a])
            for k, v in i0[a].items():
                assert type(i1[a][k]) is type(v), k
                assert abs(i1[a][k] - v) <= TOL, k
        assert te1 == te0 and tr1 == tr0
        if not envs[0].agents:
            assert (t + 1) % 40 == 0
            for e in envs:
                e.reset()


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
    # lists and Python floats are accepted as before
    env.step({a: [0.1, -0.2, 0.3] for a in env.possible_agents})


def test_gym_env_matches_plain_path() -> None:
    envs = [QuatSyncEnv(mode="leader_follower") for _ in range(2)]
    envs[0].sim.backend = "numpy"
    outs = [e.reset(seed=7) for e in envs]
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    rng = np.random.default_rng(2)
    for _ in range(60):
        a = rng.uniform(-1, 1, envs[0].action_space.shape).astype(np.float32)
        (o0, r0, te0, tr0, i0), (o1, r1, te1, tr1, i1) = (e.step(a) for e in envs)
        np.testing.assert_allclose(o1, o0, rtol=0, atol=1e-6)
        assert abs(r1 - r0) <= TOL and te1 == te0 and tr1 == tr0
        assert list(i1) == list(i0)
        for k, v in i0.items():
            assert type(i1[k]) is type(v) and abs(i1[k] - v) <= TOL, k
