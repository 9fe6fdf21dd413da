"""The analytic reference policies: the paper's law through the env, decentralisation, interfaces, gains."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import quatsync_env as qe
from baselines import (
    Gains,
    RateFeedbackController,
    RepeatedEigenvalueWarning,
    VelocityFreeController,
    ZeroTorquePolicy,
)
from quatsync_env import Simulator, SyncConfig, so3
from quatsync_env.scenarios import PAPER_INERTIA, paper_leader_follower, paper_leaderless

DISTINCT_LL = Gains(k_q=0.04, k_p=0.1, c_rho=(1.0, 2.0), c_gamma=(1.0, 2.0))
DISTINCT_LF = Gains(k_q=0.08, k_p=0.1, k_1=0.16, c_rho=(1.0, 2.0), c_gamma=(1.0, 2.0), c_d=(2.0, 1.0))


def _quiet(factory, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RepeatedEigenvalueWarning)
        return factory(*args, **kwargs)


def _run(config, policy, seconds):
    sim = Simulator(config, n_envs=policy.n_envs)
    obs = sim.reset(seed=0)
    policy.reset()
    clipped = 0
    for _ in range(int(round(seconds / config.dt))):
        obs, _, _, info = sim.step(policy.act_batch(obs))
        clipped += int(info["clipped"].sum())
    return sim, info, clipped


# ---------------------------------------------------------------------------------------------
# the paper's scenarios through the env
def test_paper_leaderless_synchronises_without_saturation():
    cfg = paper_leaderless()
    ctrl = _quiet(VelocityFreeController, cfg)
    _, info, clipped = _run(cfg, ctrl, 30.0)
    assert info["max_edge_angle_deg"][0] < 0.05
    assert ctrl.saturation_count == 0 and clipped == 0


def test_paper_leader_follower_synchronises_without_saturation():
    cfg = paper_leader_follower()
    ctrl = _quiet(VelocityFreeController, cfg)
    _, info, clipped = _run(cfg, ctrl, 40.0)
    assert info["max_angle_to_ref_deg"][0] < 0.2
    assert ctrl.saturation_count == 0 and clipped == 0


def test_zero_torque_floor_does_not_synchronise():
    cfg = paper_leaderless(max_steps=500)
    pol = ZeroTorquePolicy(cfg)
    sim, info, _ = _run(cfg, pol, 5.0)
    assert info["max_edge_angle_deg"][0] > 10.0
    assert np.all(pol.act_batch(sim.obs) == 0.0)


def test_rate_feedback_needs_rates_and_synchronises_with_them():
    with pytest.raises(ValueError, match="include_angular_velocity"):
        RateFeedbackController(paper_leaderless())
    for cfg in (paper_leaderless(include_angular_velocity=True), paper_leader_follower(include_angular_velocity=True)):
        ctrl = _quiet(RateFeedbackController, cfg)
        _, info, _ = _run(cfg, ctrl, 20.0)
        key = "max_angle_to_ref_deg" if cfg.leader_follower else "max_edge_angle_deg"
        assert info[key][0] < 0.1, (cfg.mode, info[key])
    with pytest.raises(ValueError, match="k_w"):
        _quiet(RateFeedbackController, paper_leaderless(include_angular_velocity=True), k_w=-1.0)


# ---------------------------------------------------------------------------------------------
# decentralised, measurement-only
def test_actions_depend_only_on_observations():
    """Q -> -Q (same attitudes) and a changed (unobserved) omega leave observations and actions unchanged."""
    cfg = paper_leader_follower()
    sim_a, sim_b = Simulator(cfg), Simulator(cfg)
    obs_a, _ = sim_a.reset(), sim_b.reset()
    rng = np.random.default_rng(3)
    obs_b = sim_b.set_state(quat=-sim_a.quat, omega=sim_a.omega + rng.normal(size=sim_a.omega.shape))
    np.testing.assert_array_equal(obs_a, obs_b)
    ca, cb = _quiet(VelocityFreeController, cfg), _quiet(VelocityFreeController, cfg)
    np.testing.assert_array_equal(ca.act_batch(obs_a), cb.act_batch(obs_b))
    # a whole trajectory with Q -> -Q only: the physics is the same, so are the actions
    sim_b.set_state(quat=-sim_a.quat, omega=sim_a.omega)
    for _ in range(200):
        act_a, act_b = ca.act_batch(sim_a.obs), cb.act_batch(sim_b.obs)
        np.testing.assert_allclose(act_a, act_b, rtol=0, atol=1e-12)
        sim_a.step(act_a)
        sim_b.step(act_b)
    assert np.all(np.abs(sim_a.quat + sim_b.quat) < 1e-9)


def _reference_per_agent(cfg: SyncConfig, gains: Gains, obs_row: np.ndarray, p: np.ndarray, dt: float):
    """Eqs. (16)/(40), (17), (12) (``eq:distributed_torque2`` / ``lt``, ``eq:auxiliary``,
    ``eq:auxiliary_system_agent``) for ONE agent from its observation row, with explicit loops and SciPy.

    Returns (torque (3,), P at t + dt (4,)).
    """
    lay = qe.ObsLayout.from_config(cfg)
    m = cfg.n_vectors
    own = obs_row[lay.own].reshape(m, 3)
    slots = obs_row[lay.neighbors].reshape(-1, m, 3)
    mask = obs_row[lay.mask]
    flag = obs_row[lay.leader_flag][0]
    ref = obs_row[lay.reference].reshape(m, 3)
    r_p = Rotation.from_quat(p).as_matrix()
    tau = np.zeros(3)
    s_aux = np.zeros(3)
    for l_ in range(m):
        for s in range(len(mask)):
            if mask[s] > 0:
                tau += gains.k_q * gains.c_rho[l_] * np.cross(slots[s, l_], own[l_])
        b_aux = r_p.T @ cfg.ref_vectors[l_]
        s_aux += gains.c_gamma[l_] * np.cross(b_aux, own[l_])
        if flag > 0:
            tau += gains.k_1 * gains.c_d[l_] * np.cross(ref[l_], own[l_])
    tau += gains.k_p * s_aux
    beta = -s_aux
    p_next = (Rotation.from_quat(p) * Rotation.from_rotvec(beta * dt)).as_quat()
    return tau, p_next


@pytest.mark.parametrize("mode", ["leaderless", "leader_follower"])
def test_batched_controller_equals_per_agent_reference(mode):
    n, b_envs = 7, 3
    edges = qe.graph.random_tree_edges(n, 5)
    gains = DISTINCT_LF if mode == "leader_follower" else DISTINCT_LL
    rng = np.random.default_rng(11)
    aux0 = so3.random_quat(rng, n)
    cfg = SyncConfig(n_agents=n, mode=mode, edges=edges, inertia=PAPER_INERTIA, init_max_rate=0.5)
    sim = Simulator(cfg, n_envs=b_envs)
    obs = sim.reset(seed=2)
    ctrl = VelocityFreeController(cfg, gains=gains, n_envs=b_envs, aux_quat0=aux0)
    p_ref = np.tile(aux0, (b_envs, 1, 1))
    for _ in range(60):
        torque_ref = np.zeros((b_envs, n, 3))
        p_next = np.zeros_like(p_ref)
        for e in range(b_envs):
            for i in range(n):
                torque_ref[e, i], p_next[e, i] = _reference_per_agent(cfg, gains, obs[e, i], p_ref[e, i], cfg.dt)
        act = ctrl.act_batch(obs)
        np.testing.assert_allclose(ctrl.last_torque, torque_ref, rtol=0, atol=1e-13)
        np.testing.assert_allclose(act, np.clip(torque_ref / cfg.max_torque, -1, 1), rtol=0, atol=1e-13)
        # P and -P are the same attitude; compare rotation matrices
        np.testing.assert_allclose(so3.rotation_matrix(ctrl.aux_quat), so3.rotation_matrix(p_next), rtol=0, atol=1e-12)
        p_ref = p_next
        obs, _, _, _ = sim.step(act)


def test_dict_form_equals_batched_form_and_is_decentralised():
    cfg = _quiet(paper_leader_follower)
    sim = Simulator(cfg)
    obs = sim.reset()
    c_dict, c_batch, c_split = (_quiet(VelocityFreeController, cfg) for _ in range(3))
    names = [f"agent_{i}" for i in range(cfg.n_agents)]
    for _ in range(30):
        act_b = c_batch.act_batch(obs)
        act_d = c_dict({a: obs[0, i] for i, a in enumerate(names)})
        np.testing.assert_array_equal(np.stack([act_d[a] for a in names]), act_b[0])
        # decentralised: two calls with disjoint subsets of agents give the same actions and states
        act_s = c_split({a: obs[0, i] for i, a in enumerate(names[:4])})
        act_s.update(c_split({a: obs[0, i] for i, a in enumerate(names) if i >= 4}))
        np.testing.assert_array_equal(np.stack([act_s[a] for a in names]), act_b[0])
        assert set(act_d) == set(names) and all(v.shape == (3,) for v in act_d.values())
        obs, _, _, _ = sim.step(act_b)
    np.testing.assert_array_equal(c_split.aux_quat, c_batch.aux_quat)
    with pytest.raises(ValueError, match="unknown agent"):
        c_dict({"agent_99": obs[0, 0]})
    with pytest.raises(ValueError, match="shape"):
        c_dict({"agent_0": obs[0, 0, :5]})
    with pytest.raises(ValueError, match="shape"):
        c_batch.act_batch(obs[0])


def test_parallel_env_dict_loop_matches_simulator_loop():
    """The PettingZoo loop (float32 observations, dict form) reproduces the float64 batched loop closely."""
    cfg = paper_leaderless(max_steps=300)
    env = qe.parallel_env(cfg)
    obs, _ = env.reset()
    ctrl = _quiet(VelocityFreeController, cfg)
    while env.agents:
        obs, _, _, _, infos = env.step(ctrl(obs))
    sim, info, _ = _run(cfg, _quiet(VelocityFreeController, cfg), 3.0)
    assert abs(infos["agent_0"]["max_edge_angle_deg"] - info["max_edge_angle_deg"][0]) < 1e-3


def test_reset_restores_aux_quat_of_selected_copies_only():
    cfg = paper_leaderless()
    sim = Simulator(cfg, n_envs=2)
    obs = sim.reset()
    ctrl = _quiet(VelocityFreeController, cfg, n_envs=2)
    for _ in range(10):
        obs, _, _, _ = sim.step(ctrl.act_batch(obs))
    moved = ctrl.aux_quat.copy()
    assert not np.allclose(moved[1], ctrl.aux_quat0)
    ctrl.reset(env_indices=[0])
    np.testing.assert_array_equal(ctrl.aux_quat[0], ctrl.aux_quat0)
    np.testing.assert_array_equal(ctrl.aux_quat[1], moved[1])
    with pytest.raises(ValueError, match="env_indices"):
        ctrl.reset(env_indices=[2])


def test_saturation_is_clipped_and_counted():
    cfg = paper_leaderless(max_torque=0.05)
    sim = Simulator(cfg)
    obs = sim.reset()
    ctrl = _quiet(VelocityFreeController, cfg)
    act = ctrl.act_batch(obs)
    expected = int((np.abs(ctrl.last_torque) > 0.05).sum())
    assert expected > 0 and ctrl.saturation_count == expected
    assert np.abs(act).max() <= 1.0
    np.testing.assert_allclose(act, np.clip(ctrl.last_torque / 0.05, -1, 1))
    ctrl.reset()
    assert ctrl.saturation_count == 0


# ---------------------------------------------------------------------------------------------
# gains
def test_paper_gains_and_defaults():
    ll, lf = Gains.paper("leaderless"), Gains.paper("leader_follower")
    assert (ll.k_q, ll.k_p, ll.c_rho, ll.c_gamma, ll.k_1) == (0.04, 0.1, (2.0, 2.0), (2.0, 2.0), None)
    assert (lf.k_q, lf.k_p, lf.k_1, lf.c_rho, lf.c_gamma, lf.c_d) == (
        0.08,
        0.1,
        0.16,
        (1.0, 1.0),
        (2.0, 2.0),
        (1.0, 1.0),
    )
    with pytest.raises(ValueError, match="mode"):
        Gains.paper("leaderfollower")
    # gains=None: the paper's for the mode; a dict of Gains fields works too
    cfg = SyncConfig(n_agents=3, mode="leader_follower", graph="path")
    assert _quiet(VelocityFreeController, cfg).gains == lf
    assert VelocityFreeController(cfg, gains=DISTINCT_LF.to_dict()).gains == DISTINCT_LF


def test_the_scenario_hands_over_its_reference_controller():
    """quatsync_env.scenarios holds the reference gains and P_i(0) as plain data; baselines reads them."""
    for name, mode in (("paper_leaderless", "leaderless"), ("default_leader_follower", "leader_follower")):
        assert Gains.for_scenario(name) == Gains.paper(mode)
    assert Gains.for_scenario("default", mode="leader_follower") == Gains.paper("leader_follower")
    with pytest.raises(TypeError, match=r"Gains.paper\(config.mode\)"):
        Gains.for_config(paper_leaderless())
    ctrl = _quiet(VelocityFreeController.for_scenario, "paper_leader_follower", n_envs=2, dt=0.02)
    assert ctrl.config.dt == 0.02 and ctrl.config.leader_follower and ctrl.n_envs == 2
    assert ctrl.gains == Gains.paper("leader_follower")
    np.testing.assert_array_equal(ctrl.aux_quat, np.tile(so3.IDENTITY, (2, 10, 1)))


def test_aux_quat0_is_the_controllers_and_validated():
    cfg = SyncConfig(n_agents=3, graph="path")
    p0 = so3.random_quat(np.random.default_rng(0), 3)
    ctrl = _quiet(VelocityFreeController, cfg, n_envs=2, aux_quat0=p0)
    np.testing.assert_array_equal(ctrl.aux_quat, np.stack([p0, p0]))
    with pytest.raises(ValueError, match="aux_quat0 must hold unit quaternions"):
        VelocityFreeController(cfg, aux_quat0=np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"aux_quat0 must have shape \(3, 4\)"):
        VelocityFreeController(cfg, aux_quat0=p0[:2])
    # the old SyncConfig fields name their new place
    with pytest.raises(TypeError, match=r"aux_quat0 moved to baselines.VelocityFreeController\(config, aux_quat0="):
        SyncConfig(aux_quat0=p0)
    with pytest.raises(TypeError, match="controller_gains moved to baselines.VelocityFreeController"):
        cfg.replace(controller_gains=DISTINCT_LL.to_dict())


def test_gain_validation_errors():
    a = paper_leaderless().ref_vectors
    with pytest.raises(ValueError, match="k_q"):
        Gains(k_q=-0.1, k_p=0.1, c_rho=(1, 2), c_gamma=(1, 2))
    with pytest.raises(ValueError, match="c_gamma"):
        Gains(k_q=0.1, k_p=0.1, c_rho=(1, 2), c_gamma=(1, 0))
    with pytest.raises(ValueError, match="c_rho has 3 weights"):
        Gains(k_q=0.1, k_p=0.1, c_rho=(1, 2, 3), c_gamma=(1, 2)).validate(a, "leaderless")
    with pytest.raises(ValueError, match="leader_follower mode needs"):
        DISTINCT_LL.validate(a, "leader_follower")
    with pytest.raises(ValueError, match="k_1 and c_d"):
        Gains(k_q=0.1, k_p=0.1, c_rho=(1, 2), c_gamma=(1, 2), k_1=0.1)
    with pytest.raises(ValueError, match="Assumption 1"):
        DISTINCT_LL.validate(np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]), "leaderless")
    with pytest.raises(ValueError, match="unknown gain"):
        Gains.from_dict({"k_q": 1, "k_p": 1, "c_rho": (1, 1), "c_gamma": (1, 1), "kq": 2})
    with pytest.raises(ValueError, match="leader_follower mode needs"):
        VelocityFreeController(paper_leader_follower(), gains=DISTINCT_LL)


def test_repeated_eigenvalue_warning(monkeypatch):
    from baselines import gains as gains_mod

    monkeypatch.setattr(gains_mod, "_WARNED", set())
    a = paper_leaderless().ref_vectors
    # the paper's own weights (Section VII, at its scalar gains or tuned ones) pass silently
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Gains.paper("leaderless").validate(a, "leaderless")
        Gains.paper("leader_follower").validate(a, "leader_follower")
        Gains.from_dict({**Gains.paper("leaderless").to_dict(), "k_q": 0.3}).validate(a, "leaderless")
        VelocityFreeController(paper_leader_follower())
    # other repeated weights warn, once per process and spectrum
    own_ll = Gains(k_q=0.04, k_p=0.1, c_rho=(3.0, 3.0), c_gamma=(3.0, 3.0))
    own_lf = Gains(k_q=0.04, k_p=0.1, k_1=0.1, c_rho=(3.0, 3.0), c_gamma=(3.0, 3.0), c_d=(5.0, 5.0))
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        own_ll.validate(a, "leaderless")
        own_lf.validate(a, "leader_follower")
        own_ll.validate(a, "leaderless")  # shown once per process: nothing new
    msgs = [str(w.message) for w in rec if issubclass(w.category, RepeatedEigenvalueWarning)]
    # leaderless: W_rho and W_gamma share the spectrum (3, 3, 6) but are two matrices; leader-follower adds
    # only W_d (5, 5, 10)
    assert len(msgs) == 3, msgs
    assert msgs[0].startswith("W_rho has repeated eigenvalues [3.0, 3.0, 6.0]")
    assert msgs[2].startswith("W_d has repeated eigenvalues [5.0, 5.0, 10.0]")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        DISTINCT_LF.validate(a, "leader_follower")  # eigenvalues (1, 2, 3): no warning
        VelocityFreeController(paper_leader_follower(), gains=DISTINCT_LF)
