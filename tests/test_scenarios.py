"""Section VII of the paper as configs: every number checked against the paper's text."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import PAPER_J
from scipy.spatial.transform import Rotation

import quatsync_env as qs
from quatsync_env import scenarios, so3
from quatsync_env.hard_scenarios import HARD_SCENARIOS

# Section VII, typed in from the paper (1-based agents 1..10 = our agent_0..agent_9)
THETA_DEG = [35, 25, 45, 30, 20, 50, 28, 42, 22, 38]
AXES = [
    [1, 0, 1],
    [0, 1, 1],
    [1, -1, 0],
    [1, 1, 1],
    [0, 1, -1],
    [1, 0, -1],
    [1, 2, 1],
    [2, 0, 1],
    [0, 2, 1],
    [2, -1, 1],
]
OMEGA0 = [
    [0.1, -0.06, 0.08],
    [-0.08, 0.05, 0.06],
    [0.06, 0.12, -0.07],
    [-0.05, -0.08, 0.1],
    [0.12, -0.04, 0.05],
    [-0.1, 0.09, -0.04],
    [0.04, -0.11, 0.08],
    [0.09, 0.05, -0.06],
    [-0.07, 0.08, 0.07],
    [0.05, -0.07, -0.09],
]
A_VECTORS = [[0.0, 1.0, 0.0], [1 / np.sqrt(2), 0.0, 1 / np.sqrt(2)]]
TREE_1_BASED = [(1, 2), (1, 3), (2, 4), (2, 5), (3, 6), (3, 7), (4, 8), (5, 9), (6, 10)]


def _paper_quat():
    u = np.array(AXES, dtype=float)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    half = np.deg2rad(THETA_DEG)[:, None] / 2
    return np.hstack((u * np.sin(half), np.cos(half)))  # Q_i(0) = [u_i sin(theta_i/2), cos(theta_i/2)]


@pytest.mark.parametrize("make", [scenarios.paper_leaderless, scenarios.paper_leader_follower])
def test_paper_scenarios_match_section_vii(make):
    cfg = make()
    assert cfg.n_agents == 10 and cfg.dt == 0.01
    assert cfg.edges == tuple((u - 1, v - 1) for u, v in TREE_1_BASED)
    np.testing.assert_array_equal(cfg.inertia, np.broadcast_to(PAPER_J, (10, 3, 3)))
    np.testing.assert_allclose(cfg.ref_vectors, A_VECTORS, atol=1e-16)
    np.testing.assert_allclose(cfg.init_quat, _paper_quat(), atol=1e-16)
    # the same attitudes from SciPy: rotation by theta_i about u_i
    u = np.array(AXES, dtype=float) / np.linalg.norm(AXES, axis=1, keepdims=True)
    rv = u * np.deg2rad(THETA_DEG)[:, None]
    np.testing.assert_allclose(cfg.init_quat, Rotation.from_rotvec(rv).as_quat(), atol=1e-15)
    np.testing.assert_allclose(np.rad2deg(so3.angle(cfg.init_quat)), THETA_DEG, atol=1e-12)
    np.testing.assert_array_equal(cfg.init_omega, OMEGA0)
    # P_i(0) comes with the scenario's reference controller, beside the config
    p0 = scenarios.reference_controller(make.__name__)["aux_quat0"]
    np.testing.assert_array_equal(p0, np.tile([0.0, 0.0, 0.0, 1.0], (10, 1)))


def test_paper_gains():
    ll = scenarios.paper_leaderless()
    assert ll.mode == "leaderless" and ll.quat_d is None
    g = scenarios.reference_controller("paper_leaderless")["gains"]
    assert g["k_q"] == 0.04 and g["k_p"] == 0.1
    assert tuple(g["c_rho"]) == (2.0, 2.0) and tuple(g["c_gamma"]) == (2.0, 2.0)
    lf = scenarios.paper_leader_follower()
    assert lf.mode == "leader_follower"
    np.testing.assert_array_equal(lf.quat_d, so3.IDENTITY)  # our choice (docs/environment.md)
    g = scenarios.reference_controller("paper_leader_follower")["gains"]
    assert g["k_q"] == 0.08 and g["k_p"] == 0.1 and g["k_1"] == 0.16
    assert tuple(g["c_rho"]) == (1.0, 1.0) and tuple(g["c_d"]) == (1.0, 1.0) and tuple(g["c_gamma"]) == (2.0, 2.0)
    # the caller gets its own copy; the reference follows the scenario's mode and size
    g["k_1"] = 99.0
    assert scenarios.PAPER_GAINS_LEADER_FOLLOWER["k_1"] == 0.16
    ref = scenarios.reference_controller("default", mode="leader_follower", n_agents=4)
    assert ref["gains"] == scenarios.PAPER_GAINS["leader_follower"] and ref["aux_quat0"].shape == (4, 4)
    with pytest.raises(ValueError, match="unknown scenario"):
        scenarios.reference_controller("paper")


@pytest.mark.parametrize("name", ["paper_leaderless", "paper_leader_follower"])
def test_paper_env_starts_at_the_paper_initial_conditions(name):
    env = qs.parallel_env(config=scenarios.make_scenario(name))
    for seed in (0, 1):
        env.reset(seed=seed)
        np.testing.assert_allclose(env.sim.state()[0, :40].reshape(10, 4), _paper_quat(), atol=1e-15)
        np.testing.assert_array_equal(env.sim.state()[0, 40:].reshape(10, 3), OMEGA0)
        np.testing.assert_allclose(env.sim.quat_d[0], so3.IDENTITY, atol=0)


@pytest.mark.parametrize("name", ["paper_leaderless", "paper_leader_follower"])
def test_paper_scenario_with_other_agent_count_refuses_to_drop_the_initial_state(name):
    # the paper's ten initial attitudes and rates cannot carry over to six agents: an error, not a silent drop
    with pytest.raises(ValueError, match=r"n_agents=6: Section VII has 10 agents.*init_quat=\.\.\. and init_omega"):
        scenarios.make_scenario(name, n_agents=6)
    with pytest.raises(ValueError, match=r"Pass init_omega=\.\.\. explicitly"):
        scenarios.make_scenario(name, n_agents=6, init_quat=None)
    cfg = scenarios.make_scenario(name, n_agents=6, init_quat=None, init_omega=None)  # random, as asked
    assert cfg.n_agents == 6 and cfg.init_quat is None and cfg.init_omega is None
    assert scenarios.make_scenario(name, n_agents=10).init_quat is not None  # the paper's own count: unchanged


def test_default_training_and_make_scenario():
    d = scenarios.default_training()
    assert d.init_quat is None and d.init_omega is None and d.init_attitude == "uniform"
    assert d.edges == qs.graph.PAPER_TREE_EDGES and d.mode == "leaderless"
    np.testing.assert_array_equal(d.inertia[0], PAPER_J)
    assert scenarios.make_scenario("default", n_agents=4).n_agents == 4
    assert scenarios.make_scenario("paper_leaderless", dt=0.02).dt == 0.02
    lf = scenarios.paper_leaderless(mode="leader_follower")  # overrides named like _paper's arguments work
    assert lf.leader_follower
    with pytest.raises(ValueError, match=r"unknown scenario 'paper'; expected one of \[.*'default', .*'ring'"):
        scenarios.make_scenario("paper")
    # the paper's and the default scenarios, and the hard ones (quatsync_env.hard_scenarios)
    assert set(scenarios.SCENARIOS) == {
        "default",
        "default_leader_follower",
        "paper_leaderless",
        "paper_leader_follower",
    } | set(HARD_SCENARIOS)
    lf = scenarios.make_scenario("default_leader_follower", n_agents=5)
    assert lf.mode == "leader_follower" and lf.quat_d is None and lf.n_agents == 5
    assert scenarios.make_scenario("default_leader_follower", mode="leaderless").mode == "leaderless"
