"""The actuator lag (``SyncConfig.actuator_lag``, quatsync_env/actuator_lag.py) against its closed form.

``T dtau/dt = u - tau`` with the command ``u`` held over a period: the actuator's state follows
``tau+ = u + (tau - u) e^{-dt/T}`` exactly and the body feels the period's mean torque, so a body
spinning about a principal axis with the torque along it gains exactly ``impulse / J`` per period.
"""

from __future__ import annotations

import numpy as np
import pytest

from quatsync_env import SyncConfig, parallel_env
from quatsync_env.core import Simulator


def _axis_state(n: int) -> tuple[np.ndarray, np.ndarray]:
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    omega = np.zeros((n, 3))
    omega[:, 2] = 0.3
    return quat, omega


@pytest.mark.parametrize("lag", [0.003, 0.05, 2.0])
def test_lagged_torque_and_rate_follow_the_closed_form(lag: float) -> None:
    cfg = SyncConfig(n_agents=2, graph="path", actuator_lag=lag, max_torque=0.5, w_kinetic=0.0)
    sim = Simulator(cfg, n_envs=3)
    sim.reset(seed=0)
    quat, omega = _axis_state(2)
    tau0 = np.zeros((2, 3))
    tau0[:, 2] = [0.2, -0.4]
    sim.reset(seed=0, options={"quat": quat, "omega": omega, "actuator_torque": tau0})
    rng = np.random.default_rng(1)
    tau = np.broadcast_to(tau0, (3, 2, 3)).copy()
    w = np.broadcast_to(omega, (3, 2, 3)).copy()
    jz = cfg.inertia[:, 2, 2][:, None]  # (N, 1) per-agent inertia
    dt = cfg.dt
    decay = np.exp(-dt / lag)
    for _ in range(40):
        action = np.zeros((3, 2, 3))
        action[..., 2] = rng.uniform(-1.2, 1.2, (3, 2))  # some commands clipped
        u = cfg.max_torque * np.clip(action, -1.0, 1.0)
        impulse = u * dt + (tau - u) * lag * (1.0 - decay)  # the integral of tau(t) over the period
        tau = u + (tau - u) * decay
        w = w + impulse / jz
        _, _, _, info = sim.step(action)
        np.testing.assert_allclose(sim.fields.actuator_torque, tau, rtol=0, atol=1e-13)
        np.testing.assert_allclose(sim.omega, w, rtol=0, atol=1e-12)
        # the effort term is the commanded torque's
        np.testing.assert_allclose(info["reward_effort"], -dt * cfg.w_effort * (u * u).sum(-1), rtol=1e-12, atol=0)


def test_no_lag_is_the_paper_step_and_has_no_actuator_state() -> None:
    base, zero = SyncConfig(), SyncConfig(actuator_lag=0.0)
    a, b = Simulator(base, 2), Simulator(zero, 2)
    a.reset(seed=4), b.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(5):
        act = rng.uniform(-1, 1, (2, 10, 3))
        oa, ob = a.step(act)[0], b.step(act)[0]
        np.testing.assert_array_equal(oa, ob)
    assert a.state().shape == (2, 70)
    with pytest.raises(ValueError, match=r"options\['actuator_torque'\] is only meaningful with actuator_lag > 0"):
        a.reset(options={"actuator_torque": np.zeros((10, 3))})


def test_a_tiny_lag_approaches_the_instantaneous_actuator() -> None:
    a, b = Simulator(SyncConfig(), 1), Simulator(SyncConfig(actuator_lag=1e-6), 1)
    a.reset(seed=2), b.reset(seed=2)
    act = np.random.default_rng(3).uniform(-1, 1, (1, 10, 3))
    for _ in range(20):
        a.step(act), b.step(act)
    # the actuator starts at rest, so its first period delivers a share 1 - T/dt of the command
    np.testing.assert_allclose(b.quat, a.quat, atol=1e-5)
    assert not np.array_equal(b.quat, a.quat)


def test_the_actuator_state_is_in_the_global_state_and_the_reset_options() -> None:
    env = parallel_env(actuator_lag=0.1, max_torque=0.5, state_dtype="float64")
    env.reset(seed=0)
    n = env.config.n_agents
    assert env.state_space.shape == (10 * n,) and env.state().shape == (10 * n,)
    np.testing.assert_array_equal(env.state_space.high[7 * n :], 0.5)
    np.testing.assert_array_equal(env.state()[7 * n :], 0.0)  # an episode starts with the actuator at rest
    tau = np.full((n, 3), 0.25)
    env.reset(seed=0, options={"actuator_torque": tau})
    np.testing.assert_array_equal(env.state()[7 * n :], tau.ravel())
    env.step({a: np.zeros(3, dtype=np.float32) for a in env.agents})
    np.testing.assert_allclose(env.state()[7 * n :], 0.25 * np.exp(-env.config.dt / 0.1), rtol=1e-12)
    with pytest.raises(ValueError, match=r"options\['actuator_torque'\] must lie within \+-max_torque"):
        env.reset(options={"actuator_torque": np.full((n, 3), 0.6)})
    with pytest.raises(ValueError, match="actuator_torque"):
        env.reset(options={"actuator_torque": np.zeros((n, 2))})


def test_a_terminated_copy_coasts_torque_free_with_a_lag() -> None:
    cfg = SyncConfig(n_agents=2, graph="path", actuator_lag=0.5, max_rate=1.0, init_max_rate=0.0)
    sim = Simulator(cfg, 2)
    quat, omega = _axis_state(2)
    omega[:, 2] = 0.99
    sim.reset(seed=0, options={"quat": quat, "omega": omega})
    push = np.zeros((2, 2, 3))
    push[..., 2] = 1.0
    while not sim.terminated.all():
        sim.step(push)
    w = sim.omega.copy()
    sim.step(push)
    np.testing.assert_array_equal(sim.fields.actuator_torque, 0.0)
    np.testing.assert_allclose(sim.omega, w, rtol=0, atol=1e-15)  # a z spin with no torque keeps its rate


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), "0.1", True])
def test_bad_actuator_lag_is_refused_by_name(bad) -> None:
    with pytest.raises(ValueError, match="actuator_lag"):
        SyncConfig(actuator_lag=bad)
