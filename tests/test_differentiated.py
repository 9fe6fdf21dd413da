"""Velocity-free by differentiation (baselines/differentiated.py): the rate estimate, decentralisation,
batched = single, and the numbers without noise."""

from __future__ import annotations

import numpy as np
import pytest

from baselines import DifferentiatedRateController, omega_from_vector_rates
from quatsync_env import Simulator, SyncConfig, so3
from quatsync_env.measurements import body_vectors


def test_least_squares_rate_is_exact_for_exact_derivatives(rng):
    a = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 1.0]]) / np.array([[1.0], [np.sqrt(2.0)]])
    q = so3.random_quat(rng, (50,))
    w = rng.normal(size=(50, 3))
    b = body_vectors(q, a)  # (50, 2, 3)
    d = np.cross(b, w[:, None, :])  # db/dt = -w x b = b x w
    np.testing.assert_allclose(omega_from_vector_rates(b, d), w, rtol=1e-10, atol=1e-12)


def test_estimate_from_the_frame_difference_is_first_order_in_dt(rng):
    """The controller's omega_hat after one period equals the true rate to O(dt): the error halves with dt."""
    errs = []
    for dt in (0.004, 0.002, 0.001):
        cfg = SyncConfig(n_agents=3, graph="path", dt=dt, init_max_rate=2.0)
        sim = Simulator(cfg, 4)
        obs = sim.reset(seed=11)
        ctrl = DifferentiatedRateController(cfg, n_envs=4)
        ctrl.act_batch(obs)  # the first period has no previous measurement: omega_hat = 0
        assert np.all(ctrl.omega_hat == 0.0)
        obs, *_ = sim.step(np.zeros((4, 3, 3)))
        ctrl.act_batch(obs)
        errs.append(np.abs(ctrl.omega_hat - sim.omega).max())
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all((ratios > 1.7) & (ratios < 2.3)), (errs, ratios)
    assert errs[-1] < 1e-2


def test_decentralised_and_batched_equals_single(rng):
    cfg = SyncConfig(n_agents=5, graph="star", mode="leader_follower", max_steps=50)
    B = 3
    sim = Simulator(cfg, B)
    obs = sim.reset(seed=2)
    batched = DifferentiatedRateController(cfg, filter_time=0.05, n_envs=B)
    singles = [DifferentiatedRateController(cfg, filter_time=0.05) for _ in range(B)]
    per_agent = [DifferentiatedRateController(cfg, filter_time=0.05) for _ in range(cfg.n_agents)]
    for _ in range(30):
        a = batched.act_batch(obs)
        for b in range(B):
            np.testing.assert_array_equal(singles[b].act_batch(obs[b : b + 1])[0], a[b])
        # agent i's action from its own observation row only (its own controller, fed nothing else)
        for i, pol in enumerate(per_agent):
            out = pol({f"agent_{i}": obs[0, i]})
            np.testing.assert_array_equal(out[f"agent_{i}"], a[0, i])
        obs, *_ = sim.step(a)


def test_reset_restarts_only_the_given_copies():
    cfg = SyncConfig(n_agents=3, graph="path")
    sim = Simulator(cfg, 2)
    obs = sim.reset(seed=0)
    ctrl = DifferentiatedRateController(cfg, n_envs=2)
    ctrl.act_batch(obs)
    obs, *_ = sim.step(np.zeros((2, 3, 3)))
    ctrl.act_batch(obs)
    ctrl.reset([1])
    assert np.all(ctrl.omega_hat[1] == 0) and np.any(ctrl.omega_hat[0] != 0)
    assert ctrl._has_prev[0].all() and not ctrl._has_prev[1].any()


def test_bad_filter_time_is_refused():
    cfg = SyncConfig(n_agents=2, graph="path")
    for bad in (-0.1, float("nan"), "0.1", True):
        with pytest.raises(ValueError, match="filter_time"):
            DifferentiatedRateController(cfg, filter_time=bad)
    with pytest.raises(ValueError, match="k_w"):
        DifferentiatedRateController(cfg, k_w=0.0)


@pytest.mark.slow
def test_reproduces_the_numbers_without_noise():
    """20 episodes of 40 s of the default scenario: all reach 0.1 deg, median final about 1e-6 deg, time to
    1 deg about 10 s, return about -4.2 (the paper's law on the same episodes: about 19 s and 0.06 deg)."""
    from quatsync_env.scenarios import default_training
    from train import evaluate as ev

    cfg = default_training()
    res = ev.rollout(DifferentiatedRateController(cfg, n_envs=20), cfg, 20, seed=12345)
    assert res["success_0.1deg"].mean() == 1.0
    assert np.median(res["final_error_deg"]) < 1e-5
    assert 8.0 < np.median(res["time_to_1deg_s"]) < 12.5
    assert -4.6 < res["return"].mean() < -3.8
