"""The PettingZoo front end: API conformance, determinism, observations, resets and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ENV_CASES, make_parallel, no_warnings, rotmat
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, parallel_seed_test, seed_test, state_test
from scipy import stats

import quatsync_env as qs
from quatsync_env import so3

# parallel_api_test calls reset(options={"options": 1}); the env warns about the unknown key
# (on purpose: a misspelled option should be visible), and that is the only warning allowed.
OPTIONS_WARNING = ("ignoring unknown reset option(s) ['options']",)


# --------------------------------------------------------------------------------------------
# PettingZoo's own tests


def test_parallel_api_test(env_case):
    _, kw = env_case
    env = make_parallel(max_steps=40, **kw)
    with no_warnings(allow=OPTIONS_WARNING):
        parallel_api_test(env, num_cycles=100)  # reaches truncation at step 40 in both episodes
    assert env.agents == []


def test_parallel_api_test_default_horizon():
    """With the default 4000-step horizon the test's 1000 cycles never truncate; it still passes."""
    env = qs.parallel_env()
    with no_warnings(allow=OPTIONS_WARNING):
        parallel_api_test(env, num_cycles=300)
    # parallel_api_test sets env.max_cycles; the env ignores it (episode length is max_steps)
    assert env.max_cycles == 300 and env.sim.horizon == 4000


@pytest.mark.parametrize("name", ["paper_tree_leader_follower", "single_agent", "star5_omega"])
def test_aec_api_test(name):
    env = qs.env(max_steps=25, **ENV_CASES[name])
    with no_warnings(allow=OPTIONS_WARNING):
        api_test(env, num_cycles=60)


@pytest.mark.parametrize("name", ["paper_tree_leaderless", "path4_noise", "random_tree7_lf_three_vectors"])
def test_parallel_seed_test(name):
    with no_warnings():
        parallel_seed_test(lambda: make_parallel(max_steps=50, **ENV_CASES[name]))


@pytest.mark.parametrize("name", ["paper_tree_leader_follower", "path4_noise"])
def test_aec_seed_test(name):
    with no_warnings():
        seed_test(lambda: qs.env(max_steps=30, **ENV_CASES[name]), num_cycles=30)


def test_max_cycles_test():
    """PettingZoo's max_cycles keyword is the episode length (max_steps), in both the parallel and AEC forms."""
    with no_warnings():
        max_cycles_test(qs)
    assert qs.parallel_env(max_cycles=7).sim.horizon == 7
    assert qs.env(max_cycles=7).unwrapped.sim.horizon == 7
    assert qs.parallel_env(max_cycles=7, max_steps=7).sim.horizon == 7
    with pytest.raises(ValueError, match="max_cycles=7 and max_steps=9 disagree"):
        qs.parallel_env(max_cycles=7, max_steps=9)
    with pytest.raises(ValueError, match="max_cycles=7 and max_steps=9 disagree"):
        qs.parallel_env(qs.SyncConfig(max_steps=9), max_cycles=7)
    with pytest.raises(ValueError, match="max_cycles must be a positive integer, got 0"):
        qs.parallel_env(max_cycles=0)


@pytest.mark.parametrize("name", ["paper_tree_leader_follower", "star5_omega"])
def test_state_test(name):
    kw = ENV_CASES[name]
    with no_warnings():
        state_test(qs.env(max_steps=20, **kw), qs.parallel_env(max_steps=20, **kw), num_cycles=25)


def test_performance_benchmark_runs_without_warnings(monkeypatch, capsys):
    """PettingZoo's benchmark runs for 5 s of wall time; a clock advancing 1 s per call keeps it to a few cycles."""
    import sys
    import types

    pb = sys.modules["pettingzoo.test.performance_benchmark"]  # the package attribute is the function
    clock = iter(float(t) for t in range(1000))
    monkeypatch.setattr(pb, "time", types.SimpleNamespace(time=lambda: next(clock)))
    with no_warnings():
        pb.performance_benchmark(qs.env(max_steps=3))
    out = capsys.readouterr().out
    assert "turns per second" in out and "Finished performance benchmark" in out


def test_spaces_do_not_keep_the_env_alive():
    import gc
    import weakref

    env = qs.parallel_env(n_agents=3)
    a = env.possible_agents[0]
    assert env.observation_space(a) is env.observation_space(a) is env.observation_spaces[a]
    assert env.action_space(a) is env.action_space(a) is env.action_spaces[a]
    ref = weakref.ref(env)
    del env
    gc.collect()
    assert ref() is None


# --------------------------------------------------------------------------------------------
# determinism


@pytest.mark.parametrize("name", ["paper_tree_leader_follower", "path4_noise"])
def test_500_step_determinism(name):
    """Same seed and actions: bit-identical observations, rewards, infos and state() for 500 steps."""
    kw = ENV_CASES[name]
    e1, e2 = make_parallel(max_steps=500, **kw), make_parallel(max_steps=500, **kw)
    o1, _ = e1.reset(seed=123)
    o2, _ = e2.reset(seed=123)
    rng = np.random.default_rng(99)
    n_steps = 0
    while e1.agents:
        for a in e1.possible_agents:
            np.testing.assert_array_equal(o1[a], o2[a])
        np.testing.assert_array_equal(e1.state(), e2.state())
        actions = {a: rng.uniform(-1.1, 1.1, 3).astype(np.float32) for a in e1.agents}
        o1, r1, t1, tr1, i1 = e1.step(actions)
        o2, r2, t2, tr2, i2 = e2.step(dict(actions))
        assert r1 == r2 and t1 == t2 and tr1 == tr2 and i1 == i2
        n_steps += 1
    assert n_steps == 500 and e2.agents == []
    np.testing.assert_array_equal(e1.state(), e2.state())
    # a different seed gives a different episode
    e3 = make_parallel(max_steps=500, **kw)
    o3, _ = e3.reset(seed=124)
    e1.reset(seed=123)
    assert not np.array_equal(e1.state(), e3.state())


def test_reset_without_seed_continues_the_stream():
    e1, e2 = make_parallel(), make_parallel()
    e1.reset(seed=5)
    e2.reset(seed=5)
    e1.reset()
    e2.reset()
    np.testing.assert_array_equal(e1.state(), e2.state())
    s = e1.state().copy()
    e1.reset()
    assert not np.array_equal(e1.state(), s)


# --------------------------------------------------------------------------------------------
# episode structure and state


def test_truncation_at_max_steps_and_after():
    env = make_parallel(max_steps=3)
    obs, infos = env.reset(seed=0)
    assert env.agents == env.possible_agents == [f"agent_{i}" for i in range(10)]
    assert set(obs) == set(infos) == set(env.agents) and all(v == {} for v in infos.values())
    for t in range(3):
        obs, rew, term, trunc, infos = env.step({a: np.zeros(3) for a in env.agents})
        assert set(obs) == set(rew) == set(term) == set(trunc) == set(infos) == set(env.possible_agents)
        assert not any(term.values())
        assert all(trunc.values()) == (t == 2) and any(trunc.values()) == (t == 2)
        assert all(type(v) is bool for v in trunc.values()) and all(type(v) is float for v in rew.values())
    assert env.agents == [] and env.num_agents == 0 and env.max_num_agents == 10
    with pytest.raises(RuntimeError, match="after the episode ended; call reset"):
        env.step({})
    env.reset()
    assert env.agents == env.possible_agents


def test_default_episode_is_40_seconds():
    assert qs.parallel_env().sim.horizon == 4000
    assert qs.parallel_env(dt=0.02).sim.horizon == 2000


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_state_is_the_true_global_state(rng, dtype):
    env = make_parallel(n_agents=4, graph="star", state_dtype=dtype)
    env.reset(seed=3)
    env.step({a: rng.uniform(-1, 1, 3) for a in env.agents})
    s = env.state()
    assert s.shape == (28,) and s.dtype == np.dtype(dtype) and env.state_space.dtype == np.dtype(dtype)
    np.testing.assert_array_equal(s[:16].reshape(4, 4), env.sim.quat[0].astype(dtype))
    np.testing.assert_array_equal(s[16:].reshape(4, 3), env.sim.omega[0].astype(dtype))
    assert env.state_space.contains(s)
    s[0] = 5.0  # a copy, not a view on the simulator
    assert env.sim.quat[0, 0, 0] != 5.0


def test_state_space_is_bounded_and_rates_are_clipped_into_it():
    env = make_parallel(n_agents=3, graph="path", omega_obs_bound=2.0)
    space = env.state_space
    assert np.isfinite(space.low).all() and np.isfinite(space.high).all()
    np.testing.assert_array_equal(space.high, [1.0] * 12 + [2.0] * 9)
    np.testing.assert_array_equal(space.low, -space.high)
    omega = np.array([[5.0, -7.0, 0.5], [0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    env.reset(seed=0, options={"omega": omega})
    s = env.state()
    assert space.contains(s)
    np.testing.assert_array_equal(s[12:], np.clip(omega, -2.0, 2.0).ravel())
    np.testing.assert_array_equal(env.sim.state()[0, 12:], omega.ravel())  # the simulator keeps the true rates


def test_bad_state_dtype_raises():
    with pytest.raises(ValueError, match="state_dtype must be one of .* got 'float16'"):
        make_parallel(state_dtype="float16")


def test_spaces_are_cached_and_observations_contained(env_case):
    _, kw = env_case
    env = make_parallel(max_steps=60, **kw)
    obs, _ = env.reset(seed=1)
    a0 = env.possible_agents[0]
    assert env.observation_space(a0) is env.observation_space(a0) and env.action_space(a0) is env.action_space(a0)
    assert env.action_space(a0) == qs.parallel_env().action_space("agent_0")
    rng = np.random.default_rng(0)
    while env.agents:
        for a in env.possible_agents:
            assert obs[a].dtype == np.float32 and env.observation_space(a).contains(obs[a]), a
        obs, *_ = env.step({a: rng.uniform(-1, 1, 3) for a in env.agents})


# --------------------------------------------------------------------------------------------
# observation layout


def _reassemble(parts, layout):
    """Inverse of ObsLayout.decode: flat observations from named parts."""
    lead = parts["own"].shape[:-2]
    pieces = [
        parts["own"].reshape(lead + (-1,)),
        parts["neighbors"].reshape(lead + (-1,)),
        parts["mask"],
        parts["leader_flag"][..., None],
        parts["reference"].reshape(lead + (-1,)),
    ]
    if layout.include_angular_velocity:
        pieces.append(parts["omega"])
    return np.concatenate(pieces, axis=-1)


def test_observation_decoder_round_trips_and_matches_measurements(env_case):
    name, kw = env_case
    kw = {k: v for k, v in kw.items() if k != "measurement_noise_std"}  # compare against exact b
    env = make_parallel(**kw)
    env.reset(seed=7)
    obs, *_ = env.step({a: np.full(3, 0.3) for a in env.agents})
    sim, lay = env.sim, env.layout
    cfg = env.config
    m, d = cfg.n_vectors, sim.graph.max_degree
    assert lay.dim == 3 * m * (2 + d) + d + 1 + (3 if cfg.include_angular_velocity else 0)
    flat = np.stack([obs[a] for a in env.possible_agents])
    parts = lay.decode(flat)
    np.testing.assert_array_equal(_reassemble(parts, lay), flat)  # round trip
    b = np.einsum("nji,lj->nli", rotmat(sim.quat[0]), cfg.ref_vectors)  # R_i^T a_l by SciPy
    np.testing.assert_allclose(parts["own"], b, atol=1e-6)
    for i in range(cfg.n_agents):
        nbrs = sim.graph.neighbors(i)
        for s in range(d):
            if s < len(nbrs):
                assert parts["mask"][i, s] == 1.0
                np.testing.assert_allclose(parts["neighbors"][i, s], b[nbrs[s]], atol=1e-6)
            else:
                assert parts["mask"][i, s] == 0.0
                np.testing.assert_array_equal(parts["neighbors"][i, s], 0.0)
    if cfg.include_angular_velocity:
        np.testing.assert_allclose(parts["omega"], sim.omega[0], atol=1e-6)
    else:
        assert "omega" not in parts
    with pytest.raises(ValueError, match=f"last dimension {lay.dim + 1}, expected {lay.dim}"):
        lay.decode(np.zeros(lay.dim + 1))


@pytest.mark.parametrize("mode", ["leaderless", "leader_follower"])
def test_leader_block_only_on_agent_0(mode):
    env = make_parallel(mode=mode)
    qd = so3.axis_angle(np.array([0.2, -1.0, 0.4]), 1.1)
    obs, _ = env.reset(seed=0, options={"quat_d": qd} if mode == "leader_follower" else None)
    parts = env.layout.decode(np.stack([obs[a] for a in env.possible_agents]))
    if mode == "leader_follower":
        assert parts["leader_flag"].tolist() == [1.0] + [0.0] * 9
        b_d = np.einsum("ji,lj->li", rotmat(qd), env.config.ref_vectors)  # l2
        np.testing.assert_allclose(parts["reference"][0], b_d, atol=1e-6)
    else:
        np.testing.assert_array_equal(parts["leader_flag"], 0.0)
        np.testing.assert_array_equal(parts["reference"][0], 0.0)
    np.testing.assert_array_equal(parts["reference"][1:], 0.0)


def test_include_angular_velocity_adds_omega_clipped_to_the_bound():
    base, with_w = make_parallel(), make_parallel(include_angular_velocity=True, omega_obs_bound=2.0)
    assert with_w.layout.dim == base.layout.dim + 3
    w = np.zeros((10, 3))
    w[3] = [0.5, -3.0, 1.0]
    obs, _ = with_w.reset(seed=0, options={"omega": w})
    np.testing.assert_array_equal(with_w.layout.decode(obs["agent_3"])["omega"], np.float32([0.5, -2.0, 1.0]))
    sp = with_w.observation_space("agent_0")
    assert sp.low[with_w.layout.omega].tolist() == [-2.0] * 3 and sp.contains(obs["agent_3"])
    np.testing.assert_array_equal(
        obs["agent_3"][: base.layout.dim], base.reset(seed=0, options={"omega": w})[0]["agent_3"]
    )


# --------------------------------------------------------------------------------------------
# resets


@pytest.mark.parametrize("mode", ["leaderless", "leader_follower"])
def test_reset_options_set_initial_conditions_exactly(mode, rng):
    env = make_parallel(mode=mode, n_agents=5, graph="star")
    quat, omega = so3.random_quat(rng, 5), rng.uniform(-0.3, 0.3, (5, 3))
    quat[2] *= -1.0  # either sign is accepted as given
    opts = {"quat": quat, "omega": omega}
    if mode == "leader_follower":
        opts["quat_d"] = so3.random_quat(rng)
    env.reset(seed=0, options=opts)
    np.testing.assert_array_equal(env.sim.state()[0], np.concatenate((quat.ravel(), omega.ravel())))
    if mode == "leader_follower":
        np.testing.assert_array_equal(env.sim.quat_d[0], opts["quat_d"])
    # only the given keys are overridden; the rest is drawn
    env.reset(seed=0, options={"omega": omega})
    np.testing.assert_array_equal(env.sim.state()[0, 20:], omega.ravel())
    assert not np.array_equal(env.sim.state()[0, :20], quat.ravel())


@pytest.mark.parametrize(
    "options, match",
    [
        ({"quat": np.ones((10, 4))}, r"options\['quat'\] must hold unit quaternions"),
        ({"quat": np.tile(so3.IDENTITY, (9, 1))}, r"options\['quat'\] must have shape \(10, 4\), got \(9, 4\)"),
        ({"quat": np.tile([0, 0, 0, np.nan], (10, 1))}, r"options\['quat'\] must be finite"),
        ({"omega": np.zeros(3)}, r"options\['omega'\] must have shape \(10, 3\), got \(3,\)"),
        ({"quat_d": so3.IDENTITY}, r"options\['quat_d'\] is only meaningful in mode='leader_follower'"),
        ([("quat", None)], "reset options must be a dict, got list"),
    ],
)
def test_bad_reset_options_raise(options, match):
    env = make_parallel()
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options=options)


def test_bad_quat_d_option_in_leader_follower():
    env = make_parallel(mode="leader_follower")
    with pytest.raises(ValueError, match=r"options\['quat_d'\] must hold unit quaternions"):
        env.reset(options={"quat_d": [0, 0, 0, 3.0]})
    with pytest.raises(ValueError, match=r"options\['quat_d'\] must have shape \(4,\)"):
        env.reset(options={"quat_d": [0, 0, 1.0]})


def test_unknown_reset_option_warns():
    with pytest.warns(UserWarning, match=r"ignoring unknown reset option\(s\) \['omgea'\]"):
        make_parallel().reset(seed=0, options={"omgea": np.zeros((10, 3))})


def test_config_initial_conditions_and_quat_d(rng):
    quat = so3.random_quat(rng, 3)
    env = make_parallel(n_agents=3, graph="path", mode="leader_follower", init_quat=quat, quat_d=quat[0])
    env.reset(seed=1)
    np.testing.assert_allclose(env.sim.state()[0, :12], quat.ravel(), atol=1e-15)
    np.testing.assert_allclose(env.sim.quat_d[0], quat[0], atol=1e-15)
    # Q_d is drawn per episode when not given, and only in leader-follower mode
    lf = make_parallel(mode="leader_follower")
    lf.reset(seed=1)
    q1 = lf.sim.quat_d[0].copy()
    lf.reset()
    assert not np.array_equal(q1, lf.sim.quat_d[0])
    ll = make_parallel()
    ll.reset(seed=1)
    np.testing.assert_array_equal(ll.sim.quat_d[0], so3.IDENTITY)


def test_uniform_initial_attitudes_and_rates():
    """Default reset: attitudes Haar-uniform (E[R] = 0, angle CDF (x - sin x)/pi), rates uniform in the ball."""
    sim = qs.Simulator(qs.SyncConfig(init_max_rate=0.4), n_envs=400)
    sim.reset(seed=0)
    q = sim.quat.reshape(-1, 4)  # 4000 attitudes
    r = so3.rotation_matrix(q)
    assert np.abs(r.mean(axis=0)).max() < 5.0 * np.sqrt(1.0 / (3 * len(q)))
    assert stats.kstest(so3.angle(q), lambda x: (x - np.sin(x)) / np.pi).pvalue > 1e-3
    speed = np.linalg.norm(sim.omega.reshape(-1, 3), axis=-1)
    assert speed.max() <= 0.4
    assert stats.kstest((speed / 0.4) ** 3, "uniform").pvalue > 1e-3  # uniform in the ball
    assert np.abs(sim.omega.reshape(-1, 3).mean(axis=0)).max() < 0.02


@pytest.mark.parametrize("max_deg", [5.0, 30.0, 90.0])
def test_near_initial_attitudes_stay_within_the_angle(max_deg):
    sim = qs.Simulator(qs.SyncConfig(init_attitude="near", init_max_angle_deg=max_deg), n_envs=200)
    sim.reset(seed=2)
    q = sim.quat  # (200, 10, 4)
    pair = np.rad2deg(so3.relative_angle(q[:, :, None], q[:, None, :]))
    # every attitude lies within max_deg of a common one, so any two lie within 2 max_deg ...
    assert pair.max() <= 2 * max_deg + 1e-9
    # ... and the spread really uses the allowed angle
    assert pair.max() > 1.2 * max_deg
    # the common attitude is itself uniform: the episodes' first attitudes spread over SO(3)
    assert np.abs(so3.rotation_matrix(q[:, 0]).mean(axis=0)).max() < 0.25


# --------------------------------------------------------------------------------------------
# bad actions


def test_bad_actions_raise_naming_the_agent():
    env = make_parallel(n_agents=3, graph="path")
    with pytest.raises(ValueError, match=r"step\(\) called before reset\(\)"):
        env.step({a: np.zeros(3) for a in env.possible_agents})
    env.reset(seed=0)
    ok = {a: np.zeros(3) for a in env.agents}
    with pytest.raises(ValueError, match=r"action for agent_1 must have shape \(3,\), got \(2,\)"):
        env.step({**ok, "agent_1": np.zeros(2)})
    with pytest.raises(ValueError, match=r"action for agent_2 must have shape \(3,\), got \(1, 3\)"):
        env.step({**ok, "agent_2": np.zeros((1, 3))})
    with pytest.raises(ValueError, match=r"action for agent_2 is not finite: \[0.0, nan, 0.0\]"):
        env.step({**ok, "agent_2": np.array([0.0, np.nan, 0.0])})
    with pytest.raises(ValueError, match=r"action for agent_0 is not finite: \[inf, 0.0, 0.0\]"):
        env.step({**ok, "agent_0": np.array([np.inf, 0.0, 0.0])})
    with pytest.raises(ValueError, match="action for agent_1 must be numeric"):
        env.step({**ok, "agent_1": "left"})
    with pytest.raises(ValueError, match=r"actions missing for agent\(s\) \['agent_1'\]"):
        env.step({"agent_0": np.zeros(3), "agent_2": np.zeros(3)})
    with pytest.raises(ValueError, match=r"actions for unknown agent\(s\) \['agent_7'\]"):
        env.step({**ok, "agent_7": np.zeros(3)})
    with pytest.raises(ValueError, match="actions must be a dict"):
        env.step([np.zeros(3)] * 3)
    # nothing above advanced the episode
    assert env.sim.steps[0] == 0
    env.step({a: [0.1, 0.2, 0.3] for a in env.agents})  # lists are fine
    assert env.sim.steps[0] == 1


def test_aec_env_names_the_agent_with_a_bad_action():
    env = qs.env(n_agents=3, graph="path")
    env.reset(seed=0)
    env.step(np.zeros(3, dtype=np.float32))
    env.step(np.zeros(3, dtype=np.float32))
    with pytest.raises(ValueError, match="action for agent_2 is not finite"):
        env.step(np.array([np.nan, 0, 0], dtype=np.float32))
    np.testing.assert_array_equal(env.state().shape, (21,))


@pytest.mark.parametrize("agent", [0, 1, 2])
def test_aec_env_goes_on_after_a_refused_action(agent):
    """A refused action (of any agent of the cycle, the first included) is not stored: the same agent
    acts again, and the corrected cycle steps the simulator once."""
    env = qs.env(n_agents=3, graph="path")
    env.reset(seed=0)
    for _ in range(agent):
        env.step(np.full(3, 0.5, dtype=np.float32))
    for bad, match in ((np.array([1 + 1j, 0, 0]), "must be numeric"), (np.zeros((3, 1)), "must have shape")):
        with pytest.raises(ValueError, match=f"action for agent_{agent} {match}"):
            env.step(bad)
        assert env.agent_selection == f"agent_{agent}"
    for _ in range(3 - agent):
        env.step(np.full(3, 0.5, dtype=np.float32))
    sim = env.unwrapped.sim
    assert sim.steps[0] == 1 and env.agent_selection == "agent_0"
    ref = qs.parallel_env(n_agents=3, graph="path")
    ref.reset(seed=0)
    ref.step({a: np.full(3, 0.5) for a in ref.agents})
    np.testing.assert_array_equal(sim.quat, ref.sim.quat)
