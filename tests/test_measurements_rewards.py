"""Measurements (``vector``, ``l2``), measurement noise, the reward and its terms, and the episode metrics."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import rot, rotmat
from scipy.spatial.transform import Rotation

import quatsync_env as qs
from quatsync_env import so3
from quatsync_env.config import SyncConfig
from quatsync_env.core import Simulator
from quatsync_env.measurements import add_noise, body_vectors

REWARD_TERMS = ("reward_attitude", "reward_leader", "reward_kinetic", "reward_effort")


def test_body_vectors_are_eq3(rng):
    q = so3.random_quat(rng, (3, 5))
    a = np.array([[0.0, 1.0, 0.0], [1 / np.sqrt(2), 0.0, 1 / np.sqrt(2)], [0.6, 0.0, 0.8]])
    b = body_vectors(q, a)
    assert b.shape == (3, 5, 3, 3)
    np.testing.assert_allclose(b, np.einsum("xyji,lj->xyli", rotmat(q), a), atol=1e-15)
    np.testing.assert_allclose(body_vectors(-q, a), b, atol=1e-15)  # sign invariant


def test_add_noise_unit_and_seeded(rng):
    b = body_vectors(so3.random_quat(rng, (4, 10)), np.eye(3)[:2])
    assert add_noise(b, 0.0, rng) is b
    n1 = add_noise(b, 0.1, np.random.default_rng(3))
    n2 = add_noise(b, 0.1, np.random.default_rng(3))
    np.testing.assert_array_equal(n1, n2)
    np.testing.assert_allclose(np.linalg.norm(n1, axis=-1), 1.0, atol=1e-15)
    assert 0.05 < np.linalg.norm(n1 - b, axis=-1).mean() < 0.3


def _sim(n_envs=1, **overrides):
    cfg = qs.apply_overrides(None, overrides)
    return Simulator(cfg, n_envs=n_envs)


def test_observation_is_exact_by_default():
    sim = _sim(n_agents=5, graph="star")
    obs = sim.reset(seed=4)
    exact = sim.measurements()
    np.testing.assert_array_equal(sim.layout.decode(obs)["own"], exact)
    obs, *_ = sim.step(np.zeros((1, 5, 3)))
    np.testing.assert_array_equal(sim.layout.decode(obs)["own"], sim.measurements())


def test_measurement_noise_is_seeded_unit_and_from_the_env_generator():
    std = 0.05
    a, b, c = (_sim(n_agents=4, graph="path", measurement_noise_std=std) for _ in range(3))
    global_state = np.random.get_state()[1].copy()  # noqa: NPY002 - checking it stays untouched
    oa, ob, oc = a.reset(seed=1), b.reset(seed=1), c.reset(seed=2)
    np.testing.assert_array_equal(oa, ob)
    assert not np.array_equal(oa, oc)
    for _ in range(5):
        act = np.full((1, 4, 3), 0.1)
        oa, *_ = a.step(act)
        ob, *_ = b.step(act)
        np.testing.assert_array_equal(oa, ob)
    np.testing.assert_array_equal(np.random.get_state()[1], global_state)  # noqa: NPY002
    parts = a.layout.decode(oa)
    np.testing.assert_allclose(np.linalg.norm(parts["own"], axis=-1), 1.0, atol=1e-15)
    used = parts["mask"] > 0
    np.testing.assert_allclose(np.linalg.norm(parts["neighbors"][used], axis=-1), 1.0, atol=1e-15)
    err = np.linalg.norm(parts["own"] - a.measurements(), axis=-1)
    assert 0.0 < err.mean() < 5 * std
    # each agent's own reading and its copy in a neighbour's slot are one measurement (the agent broadcasts it)
    nbr = a.graph.neighbor_index
    np.testing.assert_array_equal(parts["neighbors"][0, 1, 0], parts["own"][0, nbr[1, 0]])


def test_noisy_reward_equals_exact_reward():
    noisy = _sim(n_agents=4, graph="path", measurement_noise_std=0.2)
    exact = _sim(n_agents=4, graph="path")
    noisy.reset(seed=5)
    exact.reset(seed=5)
    exact.set_state(quat=noisy.quat.copy(), omega=noisy.omega.copy())
    act = np.random.default_rng(0).uniform(-1, 1, (1, 4, 3))
    _, r1, _, i1 = noisy.step(act)
    _, r2, _, i2 = exact.step(act)
    np.testing.assert_allclose(r1, r2, rtol=0, atol=1e-15)
    np.testing.assert_allclose(i1["max_edge_angle_deg"], i2["max_edge_angle_deg"], atol=1e-12)


def _expected_terms(cfg, quat, omega, quat_d, torque):
    """Independent per-agent cost terms (before the -dt and weights) from SciPy rotations."""
    n = cfg.n_agents
    w = so3.weight_matrix(cfg.ref_vectors, cfg.reward_vector_weights)
    att = np.zeros(n)
    for u, v in cfg.edges:
        qt = (rot(quat[v]) * rot(quat[u]).inv()).as_quat()[0, :3]  # Q~ = Q_v (x) Q_u^-1
        e = 4.0 * qt @ w @ qt
        if cfg.directed:  # only v receives over (u, v): it pays the whole term
            att[v] += e
        else:
            att[u] += 0.5 * e
            att[v] += 0.5 * e
    lead = np.zeros(n)
    if cfg.leader_follower:
        qt = (rot(quat_d) * rot(quat[0]).inv()).as_quat()[0, :3]
        lead[0] = 4.0 * qt @ w @ qt
    kin = 0.5 * np.einsum("ni,nij,nj->n", omega, cfg.inertia, omega)
    eff = np.sum(torque**2, axis=-1)
    return att, lead, kin, eff


@pytest.mark.parametrize("mode", ["leaderless", "leader_follower"])
@pytest.mark.parametrize("shared", [False, True])
def test_reward_terms_match_the_lyapunov_terms_and_sum_to_the_reward(mode, shared):
    weights = dict(w_attitude=1.3, w_leader=0.7, w_kinetic=2.0, w_effort=0.05)
    cfg = SyncConfig(
        n_agents=6, graph="random_tree", graph_seed=2, mode=mode, max_torque=0.5, shared_reward=shared, **weights
    )
    sim = Simulator(cfg)
    sim.reset(seed=8)
    rng = np.random.default_rng(1)
    for _ in range(3):
        act = rng.uniform(-1, 1, (1, 6, 3))
        _, reward, _, info = sim.step(act)
    att, lead, kin, eff = _expected_terms(cfg, sim.quat[0], sim.omega[0], sim.quat_d[0], 0.5 * act[0])
    s = -cfg.dt
    np.testing.assert_allclose(info["reward_attitude"][0], s * 1.3 * att, rtol=1e-12, atol=1e-17)
    np.testing.assert_allclose(info["reward_leader"][0], s * 0.7 * lead, rtol=1e-12, atol=1e-17)
    np.testing.assert_allclose(info["reward_kinetic"][0], s * 2.0 * kin, rtol=1e-12, atol=1e-17)
    np.testing.assert_allclose(info["reward_effort"][0], s * 0.05 * eff, rtol=1e-12, atol=1e-17)
    total = sum(info[k] for k in REWARD_TERMS)
    if shared:
        np.testing.assert_allclose(reward, np.broadcast_to(total.mean(axis=-1, keepdims=True), (1, 6)), rtol=1e-14)
        assert np.all(reward == reward[0, 0])
    else:
        np.testing.assert_allclose(reward, total, rtol=1e-14, atol=1e-18)
    np.testing.assert_allclose(reward.sum(), total.sum(), rtol=1e-12)  # the team's reward either way
    if mode == "leader_follower":
        assert info["reward_leader"][0, 0] < 0 and np.all(info["reward_leader"][0, 1:] == 0.0)
    else:
        assert np.all(info["reward_leader"] == 0.0)
    assert np.all(reward < 0)


def test_directed_links_count_once_in_the_team_cost_as_undirected_ones():
    """Directed: the edge's receiver pays its whole term e_k, so the team's attitude cost is
    w_attitude sum_k e_k as on the same undirected edges (not half of it)."""
    edges = ((0, 1), (0, 2), (1, 3), (1, 4), (2, 5))
    out = {}
    for directed in (False, True):
        cfg = SyncConfig(n_agents=6, edges=edges, directed=directed, w_attitude=1.3)
        sim = Simulator(cfg)
        sim.reset(seed=3)
        _, _, _, info = sim.step(np.zeros((1, 6, 3)))
        att, _, _, _ = _expected_terms(cfg, sim.quat[0], sim.omega[0], sim.quat_d[0], np.zeros((6, 3)))
        np.testing.assert_allclose(info["reward_attitude"][0], -cfg.dt * 1.3 * att, rtol=1e-12, atol=1e-17)
        out[directed] = info["reward_attitude"][0]
    assert out[True][0] == 0.0 and np.all(out[True][1:] < 0)  # the root receives nothing
    np.testing.assert_allclose(out[True].sum(), out[False].sum(), rtol=1e-12)


def test_perfect_synchronisation_at_rest_scores_zero(rng):
    for mode in ("leaderless", "leader_follower"):
        sim = _sim(n_agents=10, mode=mode)
        common = so3.random_quat(rng)
        signs = np.where(rng.random(10) < 0.5, -1.0, 1.0)[:, None]  # Q and -Q are the same attitude
        sim.reset(seed=0, options={"quat": signs * common, "omega": np.zeros((10, 3))})
        if mode == "leader_follower":
            sim.set_state(quat_d=-common[None])
        _, reward, _, info = sim.step(np.zeros((1, 10, 3)))
        np.testing.assert_allclose(reward, 0.0, atol=1e-28)
        np.testing.assert_allclose(info["max_edge_angle_deg"], 0.0, atol=1e-6)
        if mode == "leader_follower":
            np.testing.assert_allclose(info["leader_angle_deg"], 0.0, atol=1e-6)


def test_metrics_agree_with_scipy_relative_rotations():
    cfg = SyncConfig(mode="leader_follower", init_max_rate=1.0)
    sim = Simulator(cfg, n_envs=3)
    sim.reset(seed=11)
    _, _, _, info = sim.step(np.random.default_rng(2).uniform(-1, 1, (3, 10, 3)))
    for b in range(3):
        q, qd = sim.quat[b], sim.quat_d[b]
        edges = np.array(cfg.edges)
        rel = (Rotation.from_quat(q[edges[:, 0]]) * Rotation.from_quat(q[edges[:, 1]]).inv()).magnitude()
        np.testing.assert_allclose(info["max_edge_angle_deg"][b], np.rad2deg(rel.max()), atol=1e-10)
        to_ref = (Rotation.from_quat(np.tile(qd, (10, 1))) * Rotation.from_quat(q).inv()).magnitude()
        np.testing.assert_allclose(info["leader_angle_deg"][b], np.rad2deg(to_ref[0]), atol=1e-10)
        np.testing.assert_allclose(info["max_angle_to_ref_deg"][b], np.rad2deg(to_ref.max()), atol=1e-10)
        np.testing.assert_allclose(info["max_omega"][b], np.linalg.norm(sim.omega[b], axis=-1).max(), rtol=1e-15)
    lless = Simulator(SyncConfig(n_agents=3, graph="path"))
    lless.reset(seed=0)
    _, _, _, info = lless.step(np.zeros((1, 3, 3)))
    assert "leader_angle_deg" not in info and "max_angle_to_ref_deg" not in info


def test_clipping_is_counted_and_applied():
    a, b = _sim(n_agents=3, graph="path"), _sim(n_agents=3, graph="path")
    a.reset(seed=0)
    b.reset(seed=0)
    act = np.array([[[1.5, 0.2, -1.0], [-3.0, 2.0, 1.0001], [0.0, 0.0, 0.0]]])
    _, ra, _, ia = a.step(act)
    _, rb, _, ib = b.step(np.clip(act, -1, 1))
    assert ia["clipped"].tolist() == [[1, 3, 0]] and ib["clipped"].tolist() == [[0, 0, 0]]
    assert ia["clipped"].dtype.kind in "iu"
    np.testing.assert_array_equal(a.state(), b.state())
    np.testing.assert_array_equal(ra, rb)  # the effort term uses the clipped torque


def test_parallel_env_infos_hold_every_term_and_metric():
    env = qs.parallel_env(mode="leader_follower", n_agents=4, graph="star", max_steps=5)
    env.reset(seed=0)
    _, rewards, _, _, infos = env.step({a: np.full(3, 2.0) for a in env.agents})
    for a in env.possible_agents:
        inf = infos[a]
        for k in (*REWARD_TERMS, "clipped", "max_edge_angle_deg", "max_omega", "leader_angle_deg"):
            assert k in inf, k
        assert inf["clipped"] == 3 and isinstance(inf["clipped"], int)
        assert all(isinstance(inf[k], float) for k in REWARD_TERMS)
        np.testing.assert_allclose(sum(inf[k] for k in REWARD_TERMS), rewards[a], rtol=1e-12, atol=1e-18)
    assert infos["agent_0"]["reward_leader"] < 0 and infos["agent_1"]["reward_leader"] == 0.0


@pytest.mark.parametrize("shared", [False, True])
def test_precision_term_is_the_log_of_the_attitude_cost_and_off_by_default(shared):
    from quatsync_env.rewards import precision_term

    base = SyncConfig(n_agents=4, graph="star", mode="leader_follower", shared_reward=shared)
    cfg = base.replace(w_precision=0.5, precision_eps=1e-6)
    a, b = Simulator(base, 2), Simulator(cfg, 2)
    a.reset(seed=4)
    b.reset(seed=4)
    act = np.random.default_rng(0).uniform(-1, 1, (2, 4, 3))
    _, r0, _, i0 = a.step(act)
    _, r1, _, i1 = b.step(act)
    assert "reward_precision" not in i0
    cost = (i1["reward_attitude"] + i1["reward_leader"] + i1["reward_kinetic"]) / -cfg.dt
    expected = cfg.dt * 0.5 * precision_term(cost, 1e-6)
    np.testing.assert_allclose(i1["reward_precision"], expected, rtol=1e-12)
    np.testing.assert_allclose(expected, -cfg.dt * 0.5 * np.log10(1 + cost / 1e-6), rtol=1e-12)
    added = expected.mean(axis=-1, keepdims=True) if shared else expected
    np.testing.assert_allclose(r1, r0 + added, rtol=1e-12, atol=1e-15)
    assert np.all(i1["reward_precision"] <= 0)
    with pytest.raises(ValueError, match="precision_eps"):
        base.replace(precision_eps=0.0)
    with pytest.raises(ValueError, match="w_precision"):
        base.replace(w_precision=-1.0)
