"""The compiled control laws (baselines.laws) against plain-numpy oracles of ``eq:auxiliary_system_agent``,
``eq:distributed_torque2``, ``eq:auxiliary`` and ``lt``.

The oracles below are the vectorised numpy implementation the controllers used before the laws were
compiled, kept here verbatim in substance: the compiled loops must reproduce them to rounding (1e-12)
step after step, through the controllers' batched and dict forms, on random graphs, gains, states and
subsets of agents.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from baselines import (
    DifferentiatedRateController,
    Gains,
    RateFeedbackController,
    RepeatedEigenvalueWarning,
    VelocityFreeController,
    omega_from_vector_rates,
    velocity_free_law,
)
from baselines.laws import rate_feedback_law
from quatsync_env import Simulator, SyncConfig, graph, so3
from quatsync_env.layout import ObsLayout
from quatsync_env.measurements import body_vectors

TOL = 1e-12
LL = Gains(k_q=0.04, k_p=0.1, c_rho=(1.0, 2.0), c_gamma=(1.5, 0.5))
LF = Gains(k_q=0.08, k_p=0.1, k_1=0.16, c_rho=(1.0, 2.0), c_gamma=(1.0, 2.0), c_d=(2.0, 1.0))


# ---------------------------------------------------------------------------------------------
# the oracles
def _weighted_cross_sum(x, y, c):
    return np.einsum("l,...li->...i", np.asarray(c), so3.cross(x, y))


def _edge_and_leader(parts, gains):
    """``k_Q sum_j sum_l c_rho_l (b_j^l x b_i^l)`` and ``k_1 flag sum_l c_d_l (b_d^l x b_i^l)``
    (``eq:distributed_torque2``, ``lt``)."""
    edge = np.einsum(
        "...d,l,...dli->...i",
        parts["mask"],
        np.asarray(gains.c_rho),
        so3.cross(parts["neighbors"], parts["own"][..., None, :, :]),
    )
    lead = np.zeros_like(edge)
    if gains.k_1 is not None:
        lead = (gains.k_1 * parts["leader_flag"])[..., None] * _weighted_cross_sum(
            parts["reference"], parts["own"], gains.c_d
        )
    return gains.k_q * edge, lead


def oracle_velocity_free(parts, aux_vectors, gains):
    """Eqs. (16)/(40) and (17): torque and beta."""
    edge, lead = _edge_and_leader(parts, gains)
    aux = _weighted_cross_sum(aux_vectors, parts["own"], gains.c_gamma)
    return edge + gains.k_p * aux + lead, -aux


def oracle_velocity_free_step(parts, p, a, gains, dt):
    """One control period: torque, beta and P(t + dt) by ``eq:auxiliary_system_agent`` with beta held (exact flow)."""
    torque, beta = oracle_velocity_free(parts, body_vectors(p, a), gains)
    return torque, beta, so3.quat_normalize(so3.quat_mul(p, so3.exp_map(0.5 * dt * beta)))


def oracle_rate_feedback(parts, gains, k_w, omega):
    edge, lead = _edge_and_leader(parts, gains)
    return edge - k_w * omega + lead


def oracle_vector_rates(b, d):
    m = b.shape[-2]
    gram = m * np.eye(3) - np.einsum("...li,...lj->...ij", b, b)
    return np.linalg.solve(gram, np.cross(d, b).sum(axis=-2)[..., None])[..., 0]


# ---------------------------------------------------------------------------------------------
def _random_parts(rng, lead, m, d, leader=True):
    own = rng.standard_normal(lead + (m, 3))
    own /= np.linalg.norm(own, axis=-1, keepdims=True)
    mask = (rng.random(lead + (d,)) < 0.7).astype(float)
    nbrs = rng.standard_normal(lead + (d, m, 3)) * mask[..., None, None]
    flag = (rng.random(lead) < 0.3).astype(float) if leader else np.zeros(lead)
    ref = rng.standard_normal(lead + (m, 3)) * flag[..., None, None]
    return {"own": own, "neighbors": nbrs, "mask": mask, "leader_flag": flag, "reference": ref}


@pytest.mark.parametrize("gains", [LL, LF], ids=["leaderless", "leader_follower"])
@pytest.mark.parametrize("lead", [(), (5,), (3, 4), (2, 3, 7)])
def test_laws_equal_numpy_oracles_on_random_inputs(gains, lead):
    rng = np.random.default_rng(len(lead) + 10 * (gains.k_1 is None))
    parts = _random_parts(rng, lead, 2, 4)
    aux_vec = rng.standard_normal(lead + (2, 3))
    torque, beta = velocity_free_law(
        parts["own"], parts["neighbors"], parts["mask"], parts["leader_flag"], parts["reference"], aux_vec, gains
    )
    t_ref, b_ref = oracle_velocity_free(parts, aux_vec, gains)
    assert torque.shape == beta.shape == lead + (3,)
    np.testing.assert_array_equal(torque, t_ref)
    np.testing.assert_array_equal(beta, b_ref)
    omega = rng.standard_normal(lead + (3,))
    np.testing.assert_array_equal(
        rate_feedback_law(parts, gains, 0.03, omega), oracle_rate_feedback(parts, gains, 0.03, omega)
    )
    b = rng.standard_normal(lead + (3, 3))  # m = 3 unit vectors
    b /= np.linalg.norm(b, axis=-1, keepdims=True)
    d = rng.standard_normal(lead + (3, 3))
    np.testing.assert_allclose(omega_from_vector_rates(b, d), oracle_vector_rates(b, d), rtol=1e-12, atol=TOL)


def test_velocity_free_law_broadcasts_like_numpy():
    """theory.py hands over broadcast (read-only, zero-stride) masks and per-agent arrays of other shapes."""
    rng = np.random.default_rng(1)
    parts = _random_parts(rng, (6, 5), 2, 3)
    mask = np.broadcast_to(parts["mask"][0], (6, 5, 3))
    parts["mask"] = mask
    aux_vec = rng.standard_normal((5, 2, 3))  # broadcast over the first axis
    torque, _ = velocity_free_law(
        parts["own"], parts["neighbors"], mask, parts["leader_flag"], parts["reference"], aux_vec, LF
    )
    np.testing.assert_array_equal(torque, oracle_velocity_free(parts, aux_vec, LF)[0])


def _quiet(factory, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RepeatedEigenvalueWarning)
        return factory(*args, **kwargs)


@pytest.mark.parametrize("mode", ["leaderless", "leader_follower"])
def test_controllers_equal_oracles_along_closed_loop_trajectories(mode):
    """act_batch of all three controllers against the oracles, the state advanced by the oracle each step."""
    n, b_envs = 9, 4
    cfg = SyncConfig(
        n_agents=n, mode=mode, edges=graph.random_tree_edges(n, 3), init_max_rate=0.5, include_angular_velocity=True
    )
    gains = LF if mode == "leader_follower" else LL
    rng = np.random.default_rng(5)
    p = so3.random_quat(rng, (b_envs, n))
    vf = VelocityFreeController(cfg, gains=gains, n_envs=b_envs, aux_quat0=p[0])
    vf.set_aux_quat(p)
    rf = _quiet(RateFeedbackController, cfg, n_envs=b_envs)
    dr = _quiet(DifferentiatedRateController, cfg, filter_time=0.05, n_envs=b_envs)
    lay = ObsLayout.from_config(cfg)
    sim = Simulator(cfg, n_envs=b_envs)
    obs = sim.reset(seed=4)
    prev, est = None, np.zeros((b_envs, n, 3))
    alpha = cfg.dt / (0.05 + cfg.dt)
    for _ in range(40):
        parts = lay.decode(obs)
        t_ref, b_ref, p_ref = oracle_velocity_free_step(parts, vf.aux_quat.copy(), cfg.ref_vectors, gains, cfg.dt)
        act = vf.act_batch(obs)
        # the compiled loops add in the oracle's order: bit for bit (the paper reproduction stays identical)
        np.testing.assert_array_equal(vf.last_torque, t_ref)
        np.testing.assert_array_equal(vf.last_beta, b_ref)
        np.testing.assert_array_equal(vf.aux_quat, p_ref)
        np.testing.assert_array_equal(act, np.clip(t_ref / cfg.max_torque, -1.0, 1.0))
        rf.act_batch(obs)
        np.testing.assert_array_equal(rf.last_torque, oracle_rate_feedback(parts, rf.gains, rf.k_w, parts["omega"]))
        dr.act_batch(obs)
        d = np.zeros_like(parts["own"]) if prev is None else (parts["own"] - prev) / cfg.dt
        est = est + alpha * (oracle_vector_rates(parts["own"], d) - est)
        prev = parts["own"].copy()
        np.testing.assert_allclose(dr.omega_hat, est, rtol=0, atol=1e-10)  # rates ~1: 1e-10 is still rounding
        np.testing.assert_allclose(dr.last_torque, oracle_rate_feedback(parts, dr.gains, dr.k_w, est), atol=1e-12)
        obs, _, _, _ = sim.step(act)


def test_dict_form_subset_advances_only_its_agents_as_the_oracle():
    cfg = SyncConfig(n_agents=6, mode="leader_follower", graph="star")
    ctrl = VelocityFreeController(cfg, gains=LF)
    rng = np.random.default_rng(8)
    ctrl.set_aux_quat(so3.random_quat(rng, 6))
    sim = Simulator(cfg)
    obs = sim.reset(seed=1)
    p0 = ctrl.aux_quat.copy()
    some = [0, 3, 4]
    act = ctrl({f"agent_{i}": obs[0, i] for i in some})
    parts = ObsLayout.from_config(cfg).decode(obs[:, some])
    t_ref, _, p_ref = oracle_velocity_free_step(parts, p0[:, some], cfg.ref_vectors, LF, cfg.dt)
    np.testing.assert_allclose(np.stack([act[f"agent_{i}"] for i in some]), t_ref[0], rtol=0, atol=TOL)
    np.testing.assert_allclose(ctrl.aux_quat[:, some], p_ref, rtol=0, atol=TOL)
    untouched = [1, 2, 5]
    np.testing.assert_array_equal(ctrl.aux_quat[:, untouched], p0[:, untouched])
