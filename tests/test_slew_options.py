"""The slew law's options (baselines/saturated.py items 5 and 6): the disturbance observer against a constant
torque and the rate feed-forward of a turning reference; decentralised, and built by name (baselines/tuned.py)."""

from __future__ import annotations

import numpy as np
import pytest

from baselines import tuned
from baselines.saturated import SaturatedSlewController, rotate_by_rotvec
from quatsync_env import SyncConfig, so3
from quatsync_env.core import Simulator
from quatsync_env.scenarios import default_training, make_scenario
from train import evaluate as ev

FAST = {"k_e": 3.0, "a_c": 1.5}
"""Slew gains for the weak actuators (0.02 N m)."""


def _run(law, sim, steps):
    obs = sim.obs
    for _ in range(steps):
        obs, *_ = sim.step(law.act_batch(obs))


def _synchronised(cfg, n_envs, rng):
    """A simulator of ``cfg`` at rest with every body at one random attitude (the reference's, leader-follower)."""
    sim = Simulator(cfg, n_envs)
    sim.reset(seed=0)
    q = np.repeat(so3.random_quat(rng, (n_envs, 1)), cfg.n_agents, axis=1)
    omega = np.broadcast_to(np.asarray(cfg.quat_d_rate, dtype=float), (n_envs, cfg.n_agents, 3))
    sim.set_state(quat=q, omega=omega, quat_d=q[:, 0] if cfg.leader_follower else None)
    return sim


def test_rotate_by_rotvec_is_scipys_rotation(rng):
    from scipy.spatial.transform import Rotation

    phi = rng.normal(size=(50, 3)) * np.array([[1.0]] * 49 + [[1e-10]])
    v = rng.normal(size=(50, 3))
    np.testing.assert_allclose(rotate_by_rotvec(phi, v), Rotation.from_rotvec(phi).apply(v), atol=1e-12)


def test_the_observer_recovers_the_rate_and_a_constant_torque_and_stops_the_formation(rng):
    """A constant torque turns a synchronised formation held by relative attitudes as a whole; the observer's
    estimate of it cancels it (noise-free here, so its rate at the sample time is exact)."""
    cfg = make_scenario("disturbed_weak_actuators", disturbance_std=0.0)
    d = np.asarray(cfg.disturbance_torque)
    rates = {}
    for observer in (False, True):
        sim = _synchronised(cfg, 2, np.random.default_rng(1))
        law = tuned.make_law("slew_dob" if observer else "slew", cfg, FAST, n_envs=2)
        _run(law, sim, 500)
        rates[observer] = ev.rate_error_deg_s(sim)
        if observer:
            np.testing.assert_allclose(law.disturbance_hat, np.broadcast_to(d, law.disturbance_hat.shape), atol=2e-6)
            np.testing.assert_allclose(law.omega_hat, sim.omega, atol=1e-6)
    assert np.all(rates[False] > 0.3)  # the plain slew law: the formation turns at about 0.6 deg/s
    assert np.all(rates[True] < 1e-3), rates
    # with the scenario's white torque noise the rates stay within the one-period floor (~0.05 deg/s rms)
    cfg = make_scenario("disturbed_weak_actuators")
    sim = _synchronised(cfg, 2, rng)
    _run(tuned.make_law("slew_dob", cfg, FAST, n_envs=2), sim, 500)
    assert np.all(ev.rate_error_deg_s(sim) < 0.3) and np.all(ev.sync_error_deg(sim) < 0.05)


def test_the_feed_forward_tracks_a_turning_reference_that_the_plain_law_lags(rng):
    cfg = make_scenario("rotating_reference")
    gains = {"k_e": 22.0, "a_c": 56.0, "k_w": 15.5, "k_d": 2.57}
    err = {}
    for name in ("slew", "slew_ff"):
        sim = _synchronised(cfg, 2, np.random.default_rng(2))
        law = tuned.make_law(name, cfg, gains, n_envs=2)
        _run(law, sim, 800)
        err[name] = ev.sync_error_deg(sim)
        if name == "slew_ff":
            assert np.all(np.linalg.norm(law.omega_ff, axis=-1) <= law.ff_max * (1 + 1e-12))
            # every body's feed-forward is the reference's rate, each in its own frame (all at Q_d here)
            np.testing.assert_allclose(law.omega_ff, np.broadcast_to(cfg.quat_d_rate, law.omega_ff.shape), atol=1e-5)
    assert np.all(err["slew"] > 1.0), err  # the lag: a drag of N omega_d through k_e k_d, more than 1 deg
    assert np.all(err["slew_ff"] < 0.01), err


def test_options_are_refused_where_they_do_not_apply():
    cfg = default_training()
    with pytest.raises(ValueError, match="ff_max.*leader_follower"):
        SaturatedSlewController(cfg, ff_max=0.1)
    with pytest.raises(ValueError, match="needs a leader-follower"):
        tuned.make_law("slew_ff", cfg)
    assert not tuned.applies("slew_ff", cfg) and tuned.applies("slew_dob", cfg)
    for bad in (dict(l_w=2.0), dict(l_w=0.0), dict(t_d=0.0), dict(ff_max=-1.0), dict(observer=1)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            SaturatedSlewController(cfg.replace(mode="leader_follower"), **bad)
    with pytest.raises(ValueError, match="filter_time must be 0 with observer"):
        SaturatedSlewController(cfg, observer=True, filter_time=0.01)
    lf = make_scenario("rotating_reference")
    assert tuned.law_keys("slew_ff", lf)[-1] == "k_d" and "ff_max" in tuned.law_keys("slew_ff", lf)
    assert tuned.default_params("slew_dob", cfg)["k_w"] == pytest.approx(1.0 / cfg.dt)  # dead-beat


@pytest.mark.parametrize("name", ["slew_dob", "slew_ff"])
def test_decentralised_and_batched_equals_single(name):
    """Agent i's action from its own observation row and its own state only (its own controller, fed nothing
    else), batched copies equal single ones: on a star with a constant torque and a turning reference."""
    cfg = SyncConfig(
        n_agents=5,
        graph="star",
        mode="leader_follower",
        quat_d_rate=(0.0, 0.0, 0.05),
        disturbance_torque=(0.002, -0.001, 0.0015),
        max_steps=50,
    )
    B = 3
    sim = Simulator(cfg, B)
    obs = sim.reset(seed=2)
    params = {"k_e": 5.0, "a_c": 2.0, "k_w": 30.0}
    batched = tuned.make_law(name, cfg, params, n_envs=B)
    singles = [tuned.make_law(name, cfg, params) for _ in range(B)]
    per_agent = [tuned.make_law(name, cfg, params) for _ in range(cfg.n_agents)]
    for _ in range(30):
        a = batched.act_batch(obs)
        for b in range(B):
            np.testing.assert_allclose(singles[b].act_batch(obs[b : b + 1])[0], a[b], rtol=0, atol=1e-13)
        for i, pol in enumerate(per_agent):
            out = pol({f"agent_{i}": obs[0, i]})
            np.testing.assert_allclose(out[f"agent_{i}"], a[0, i], rtol=0, atol=1e-13)
        obs, *_ = sim.step(a)
    batched.reset([1])
    assert np.all(batched.omega_ff[1] == 0) and np.all(batched.disturbance_hat[1] == 0)
    assert not batched._has_prev[1].any() and batched._has_prev[0].all()


def test_comparison_rows_show_each_option_where_it_acts():
    from train import compare

    args = compare.Args(episodes=2, reps=10, plots=False)
    rows = {
        scen: set(compare._analytic_policies(make_scenario(scen, max_steps=20), 2, args, scen))
        for scen in ("default", "disturbed_weak_actuators", "rotating_reference")
    }
    tuned_label = compare.TUNED
    assert not any(r.startswith((compare.SLEW_DOB, compare.SLEW_FF)) for r in rows["default"])
    assert compare.SLEW_DOB + tuned_label in rows["disturbed_weak_actuators"]
    assert compare.SLEW_FF + tuned_label in rows["rotating_reference"]
    assert not any(r.startswith(compare.SLEW_FF) for r in rows["disturbed_weak_actuators"])
    assert tuned.LAWS["slew_dob"].label == compare.SLEW_DOB and tuned.LAWS["slew_ff"].label == compare.SLEW_FF


def test_the_torque_noise_floor_the_docs_quote():
    """disturbed_weak_actuators' white torque kicks each body's rate by sigma dt J^-1 per period (0.046 deg/s
    rms), after the period's torque was chosen: no controller removes it before the sample. The largest of the
    ten bodies' kicks passes the 0.1 deg/s of the 0.1 deg desired set on a few percent of the samples, about
    the 5% of the final window the success rule allows (a Monte Carlo of the kicks alone)."""
    cfg = make_scenario("disturbed_weak_actuators")
    inertia = np.diagonal(np.asarray(cfg.inertia), axis1=-2, axis2=-1)  # (N, 3), diagonal here
    kick = cfg.disturbance_std * cfg.dt / inertia  # rad/s per axis
    rms = np.rad2deg(np.sqrt((kick**2).sum(axis=-1)))
    np.testing.assert_allclose(rms, 0.0456, atol=5e-4)
    z = np.random.default_rng(0).standard_normal((200, 500, cfg.n_agents, 3)) * kick
    largest = np.rad2deg(np.linalg.norm(z, axis=-1).max(axis=-1))  # (episodes, samples) [deg/s]
    outside = (largest >= 0.1).mean()
    assert 0.03 < outside < 0.07, outside
