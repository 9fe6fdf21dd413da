"""Integration at every reachable state (docs/reliability.md): accurate against ``solve_ivp`` up to
``max_rate``, a documented termination above it, and never NaN or inf from finite inputs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from quatsync_env import dynamics, so3
from quatsync_env.config import SyncConfig
from quatsync_env.core import TERMINATION_REASON, Simulator
from quatsync_env.gym_env import QuatSyncEnv
from quatsync_env.parallel_env import QuatSyncParallelEnv

TARGET = dynamics.ATTITUDE_ERROR_PER_SECOND

_ROT = np.linalg.qr(np.random.default_rng(0).standard_normal((3, 3)))[0]
INERTIAS = np.stack(
    [
        np.diag([0.021, 0.018, 0.032]),  # the default
        _ROT @ np.diag([0.01, 0.03, 0.05]) @ _ROT.T,  # non-diagonal, principal moments 5x apart
        np.diag([0.005, 0.02, 0.021]),  # elongated
    ]
)


def _reference(inertia: np.ndarray, quat: np.ndarray, omega: np.ndarray, torque: np.ndarray, t: float):
    """One body over ``t`` seconds with ``solve_ivp`` (DOP853, rtol 1e-12), written independently."""
    ji = np.linalg.inv(inertia)

    def f(_t, y):
        q, w = y[:4], y[4:]
        dq = np.concatenate((0.5 * (q[3] * w + np.cross(q[:3], w)), [-0.5 * q[:3] @ w]))
        return np.concatenate((dq, ji @ (torque - np.cross(w, inertia @ w))))

    sol = solve_ivp(f, (0.0, t), np.concatenate((quat, omega)), method="DOP853", rtol=1e-12, atol=1e-14)
    assert sol.success
    return sol.y[:4, -1] / np.linalg.norm(sol.y[:4, -1]), sol.y[4:, -1]


def _attitude_errors(sim: Simulator, q0, w0, torque, t: float) -> np.ndarray:
    out = []
    for i in range(sim.n_agents):
        q_ref, _ = _reference(sim.inertia[i], q0[i], w0[i], torque[i], t)
        out.append(float(so3.relative_angle(sim.quat[0, i], q_ref)))
    return np.array(out)


@pytest.mark.parametrize("rate", [1.0, 10.0, 50.0, 100.0, pytest.param(1000.0, marks=pytest.mark.slow)])
def test_torque_free_tumble_matches_solve_ivp(rate: float) -> None:
    """1 s torque-free tumbles of three body shapes at ``rate``: attitude error below 1e-6 rad (with
    ``max_rate`` high enough that the tumble runs to the end; printed with ``-s``)."""
    cfg = SyncConfig(n_agents=3, graph="path", inertia=INERTIAS, max_rate=max(100.0, 2.0 * rate), init_max_rate=0.0)
    sim = Simulator(cfg)
    rng = np.random.default_rng(int(rate))
    d = rng.standard_normal((3, 3))
    w0 = rate * d / np.linalg.norm(d, axis=-1, keepdims=True)
    q0 = so3.random_quat(rng, 3)
    sim.reset(options={"quat": q0, "omega": w0})
    for _ in range(100):
        sim.step(np.zeros((1, 3, 3)))
    assert not sim.terminated.any()
    err = _attitude_errors(sim, q0, w0, np.zeros((3, 3)), 1.0)
    print(f"\n{rate:g} rad/s, 1 s torque-free: attitude error {err.tolist()} rad")
    assert err.max() < TARGET


def test_rates_above_max_rate_are_refused_at_reset() -> None:
    cfg = SyncConfig(n_agents=2, graph="path")
    sim = Simulator(cfg)
    with pytest.raises(ValueError, match=r"options\['omega'\].*max_rate"):
        sim.reset(options={"omega": [[1000.0, 0.0, 0.0], [0.0, 0.0, 0.0]]})
    with pytest.raises(ValueError, match="init_omega.*max_rate"):
        SyncConfig(n_agents=1, init_omega=[[0.0, 200.0, 0.0]])
    with pytest.raises(ValueError, match="init_max_rate"):
        SyncConfig(init_max_rate=150.0)


def test_full_torque_default_episode_is_accurate_then_terminates() -> None:
    """Default ParallelEnv, action 1 on every axis: finite at every step, every agent's attitude
    within 1e-6 rad of solve_ivp over each second, then a termination with the reason in infos."""
    env = QuatSyncParallelEnv()
    env.reset(seed=0)
    sim = env.sim
    torque = np.full((10, 3), env.config.max_torque)
    q0, w0, k0 = sim.quat[0].copy(), sim.omega[0].copy(), 0
    worst = 0.0
    for k in range(1, env.config.horizon + 1):
        obs, rew, term, trunc, infos = env.step({a: np.ones(3) for a in env.agents})
        assert all(np.isfinite(o).all() for o in obs.values()) and np.isfinite(list(rew.values())).all()
        ended = any(term.values())
        if k - k0 == 100 or ended:
            worst = max(worst, _attitude_errors(sim, q0, w0, torque, 0.01 * (k - k0)).max())
            q0, w0, k0 = sim.quat[0].copy(), sim.omega[0].copy(), k
        if ended:
            break
    print(f"\nfull torque: terminated at t = {0.01 * k:.2f} s, worst attitude error per second {worst:.2e} rad")
    assert worst < TARGET
    assert all(term.values()) and not any(trunc.values()) and not env.agents
    assert all(i["termination_reason"] == TERMINATION_REASON for i in infos.values())
    assert max(i["max_omega"] for i in infos.values()) > env.config.max_rate


def test_gym_env_terminates_and_refuses_to_step_past_the_end() -> None:
    env = QuatSyncEnv(n_agents=2, graph="path")
    env.reset(seed=1)
    terminated = False
    for _ in range(2000):
        _, r, terminated, truncated, info = env.step(np.ones(6, dtype=np.float32))
        assert np.isfinite(r)
        if terminated or truncated:
            break
    assert terminated and not truncated and info["termination_reason"] == TERMINATION_REASON
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(6, dtype=np.float32))
    env.reset()
    env.step(np.zeros(6, dtype=np.float32))
    # and the time limit: no integration past the horizon
    env = QuatSyncEnv(n_agents=2, graph="path", max_steps=3)
    env.reset(seed=1)
    for _ in range(3):
        out = env.step(np.zeros(6, dtype=np.float32))
    assert out[3] and not out[2]
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(6, dtype=np.float32))


def test_terminated_copy_coasts_torque_free_until_reset() -> None:
    cfg = SyncConfig(n_agents=2, graph="path", max_rate=20.0)
    sim = Simulator(cfg, n_envs=2)
    sim.reset(seed=0)
    act = np.zeros((2, 2, 3))
    act[0] = 1.0
    while not sim.terminated[0]:
        sim.step(act)
    assert not sim.terminated[1]
    energy = dynamics.kinetic_energy(sim.omega[0], sim.inertia)
    for _ in range(50):
        sim.step(act)  # the action of copy 0 is ignored now
    np.testing.assert_allclose(dynamics.kinetic_energy(sim.omega[0], sim.inertia), energy, rtol=1e-9)
    assert sim.terminated[0]
    sim.reset(env_indices=[0])
    assert not sim.terminated.any()


@pytest.mark.parametrize("disturbance", [dict(disturbance_torque=(0.05, -0.02, 0.03)), dict(disturbance_std=0.05)])
def test_terminated_copy_coasts_without_its_disturbance(disturbance) -> None:
    """A disturbance acts on a running copy but not on a terminated one, which coasts torque-free as
    documented (energy and angular momentum kept); the running copy's draws are unchanged by it."""
    cfg = SyncConfig(n_agents=2, graph="path", max_rate=20.0, **disturbance)
    sim = Simulator(cfg, n_envs=2)
    sim.reset(seed=0)
    act = np.zeros((2, 2, 3))
    act[0] = 1.0
    while not sim.terminated[0]:
        sim.step(act)
    assert not sim.terminated[1]
    ref = Simulator(cfg, n_envs=1)  # copy 1 alone: what a disturbance does to it
    ref.reset(seed=1)
    ref.set_state(quat=sim.quat[1], omega=sim.omega[1])
    ref.rngs[0].bit_generator.state = sim.rngs[1].bit_generator.state
    energy = dynamics.kinetic_energy(sim.omega[0], sim.inertia)
    rate = np.linalg.norm(sim.omega[0], axis=-1)
    for _ in range(500):  # 5 s
        sim.step(act)
        ref.step(act[1:])
    np.testing.assert_allclose(dynamics.kinetic_energy(sim.omega[0], sim.inertia), energy, rtol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(sim.omega[0], axis=-1), rate, rtol=0.5)  # no spin-up
    np.testing.assert_array_equal(sim.omega[1], ref.omega[0])  # the disturbance still acts on copy 1
    assert np.abs(sim.omega[1]).max() > 0.1


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["full", "random"])
def test_soak_one_million_agent_steps(policy: str) -> None:
    """>= 10^6 agent-steps (32 copies x 10 agents x 3200 steps), copies reset when they end (as the
    SB3 adapter does): everything finite, |Q| = 1 to 1e-12, rates never far above max_rate."""
    cfg = SyncConfig()
    sim = Simulator(cfg, n_envs=32)
    sim.reset(seed=5)
    rng = np.random.default_rng(5)
    n_term = 0
    for _ in range(3200):
        act = np.ones((32, 10, 3)) if policy == "full" else rng.uniform(-1.0, 1.0, (32, 10, 3))
        obs, rew, trunc, info = sim.step(act)
        assert np.isfinite(obs).all() and np.isfinite(rew).all()
        assert all(np.isfinite(v).all() for v in info.values())
        assert np.abs(np.linalg.norm(sim.quat, axis=-1) - 1.0).max() < 1e-12
        assert info["max_omega"].max() < cfg.max_rate + 2.0
        done = trunc | sim.terminated
        n_term += int(sim.terminated.sum())
        if done.any():
            sim.reset(env_indices=np.flatnonzero(done))
    assert (n_term > 0) == (policy == "full")


def test_sb3_adapter_marks_termination_without_time_limit() -> None:
    from train.vec_env import QuatSyncVecEnv

    venv = QuatSyncVecEnv(SyncConfig(n_agents=2, graph="path", max_rate=10.0), n_copies=2, seed=0)
    venv.reset()
    act = np.zeros((4, 3), dtype=np.float32)
    act[:2] = 1.0  # copy 0 spins up, copy 1 rests
    for _ in range(1000):
        obs, rew, done, infos = venv.step(act)
        assert np.isfinite(obs).all() and np.isfinite(rew).all()
        if done.any():
            break
    assert done.tolist() == [True, True, False, False]
    for k in (0, 1):
        assert infos[k]["termination_reason"] == TERMINATION_REASON and "TimeLimit.truncated" not in infos[k]
        assert "terminal_observation" in infos[k]
    assert not venv.sim.terminated.any()  # copy 0 was reset automatically
    with pytest.raises(ValueError, match="actions must have shape"):
        venv.step(np.zeros((3, 3), dtype=np.float32))
    for bad in (1.5, "7", True, -1):
        with pytest.raises(ValueError, match="seed"):
            venv.seed(bad)
