"""The centralised Gymnasium env QuatSync-v0: checkers with zero warnings, equivalence with the ParallelEnv."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from conftest import ENV_CASES, no_warnings
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import quatsync_env as qs

GYM_CASES = ["paper_tree_leaderless", "paper_tree_leader_follower", "single_agent", "star5_omega", "path4_noise"]


@pytest.mark.parametrize("name", GYM_CASES)
def test_gymnasium_check_env_zero_warnings(name):
    env = gymnasium.make("QuatSync-v0", max_steps=50, **ENV_CASES[name])
    with no_warnings():
        check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("name", ["paper_tree_leaderless", "paper_tree_leader_follower", "star5_omega"])
def test_sb3_check_env_zero_warnings(name):
    with no_warnings():
        sb3_check_env(qs.QuatSyncEnv(max_steps=50, **ENV_CASES[name]), warn=True)


def test_gymnasium_make_with_overrides():
    env = gymnasium.make("QuatSync-v0", n_agents=6)
    u = env.unwrapped
    assert isinstance(u, qs.QuatSyncEnv) and u.config.n_agents == 6
    assert u.config.edges == qs.graph.path_edges(6)
    per = u.layout.dim
    assert env.observation_space.shape == (6 * per,) and env.action_space.shape == (18,)
    assert env.observation_space.dtype == np.float32 and env.action_space.dtype == np.float32
    assert env.action_space.low.min() == -1.0 and env.action_space.high.max() == 1.0
    obs, info = env.reset(seed=0)
    assert obs.shape == (6 * per,) and info == {}
    obs, rew, term, trunc, info = env.step(env.action_space.sample())
    assert type(rew) is float and term is False and trunc is False
    cfg = qs.scenarios.paper_leader_follower()
    env2 = gymnasium.make("QuatSync-v0", config=cfg, render_mode="rgb_array")
    assert env2.unwrapped.config is cfg and env2.unwrapped.render_mode == "rgb_array"


def test_gym_env_equals_the_parallel_env(rng):
    """Same seed and actions: obs = concatenation, reward = sum of the agents' rewards, same state."""
    kw = dict(n_agents=5, graph="star", mode="leader_follower", max_steps=20)
    genv, penv = qs.QuatSyncEnv(**kw), qs.parallel_env(**kw)
    gobs, _ = genv.reset(seed=3)
    pobs, _ = penv.reset(seed=3)
    np.testing.assert_array_equal(gobs, np.concatenate([pobs[a] for a in penv.possible_agents]))
    for t in range(20):
        act = rng.uniform(-1.2, 1.2, 15).astype(np.float32)
        gobs, grew, term, trunc, ginfo = genv.step(act)
        pobs, prew, _, ptrunc, pinfo = penv.step({f"agent_{i}": act[3 * i : 3 * i + 3] for i in range(5)})
        np.testing.assert_array_equal(gobs, np.concatenate([pobs[a] for a in penv.possible_agents]))
        np.testing.assert_allclose(grew, sum(prew.values()), rtol=1e-12)
        np.testing.assert_array_equal(genv.state(), penv.state())
        assert term is False and trunc == all(ptrunc.values()) == (t == 19)
        for k in ("reward_attitude", "reward_leader", "reward_kinetic", "reward_effort"):
            np.testing.assert_allclose(ginfo[k], sum(pinfo[a][k] for a in pinfo), rtol=1e-12)
        assert ginfo["clipped"] == sum(pinfo[a]["clipped"] for a in pinfo)
        assert ginfo["max_edge_angle_deg"] == pinfo["agent_0"]["max_edge_angle_deg"]
        assert ginfo["leader_angle_deg"] == pinfo["agent_0"]["leader_angle_deg"]


def test_gym_env_determinism_and_fresh_arrays():
    e1, e2 = qs.QuatSyncEnv(max_steps=100), qs.QuatSyncEnv(max_steps=100)
    o1, _ = e1.reset(seed=0)
    o2, _ = e2.reset(seed=0)
    first = o1.copy()
    rng = np.random.default_rng(0)
    for _ in range(100):
        a = rng.uniform(-1, 1, 30)
        s1, s2 = e1.step(a), e2.step(a)
        np.testing.assert_array_equal(s1[0], s2[0])
        assert s1[1:] == s2[1:]
    np.testing.assert_array_equal(o1, first)  # the reset observation was not overwritten by a step
    assert s1[3] is True  # truncated at max_steps


def test_gym_env_bad_input():
    env = qs.QuatSyncEnv(n_agents=3, graph="path")
    with pytest.raises(ValueError, match=r"step\(\) called before reset\(\)"):
        env.step(np.zeros(9))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(9,\), got \(3, 3\)"):
        env.step(np.zeros((3, 3)))
    a = np.zeros(9)
    a[7] = np.nan
    with pytest.raises(ValueError, match="action for agent_2 is not finite"):
        env.step(a)
    with pytest.raises(ValueError, match="action must be numeric"):
        env.step("zeros")
    with pytest.raises(ValueError, match=r"options\['quat'\] must hold unit quaternions"):
        env.reset(options={"quat": np.ones((3, 4))})
    with pytest.raises(ValueError, match="render_mode must be None or one of"):
        qs.QuatSyncEnv(render_mode="ansi")


def test_gym_env_reset_options_exact(rng):
    env = qs.QuatSyncEnv(n_agents=3, graph="path", state_dtype="float64")
    quat = qs.so3.random_quat(rng, 3)
    omega = rng.uniform(-0.1, 0.1, (3, 3))
    env.reset(seed=0, options={"quat": quat, "omega": omega})
    np.testing.assert_array_equal(env.state(), np.concatenate((quat.ravel(), omega.ravel())))
