"""Rigid-body dynamics ``eq:followersa``-``eq:followersb``, the RK4 integrator's accuracy, and the batched
Simulator's stepping.

The measured numbers quoted in ``quatsync_env/dynamics.py`` come from the tests below (run with
``pytest -s tests/test_dynamics.py`` to print them); each asserted tolerance leaves a margin of
about 10x over the measured value on this machine.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import PAPER_J, random_spd
from scipy.integrate import solve_ivp

from quatsync_env import dynamics as dyn
from quatsync_env import so3
from quatsync_env.config import SyncConfig
from quatsync_env.core import Simulator


def _inertias(n: int, seed: int = 3) -> np.ndarray:
    """Paper inertia for agent 0, random non-diagonal SPD inertias for the others, (n, 3, 3)."""
    rng = np.random.default_rng(seed)
    return np.stack([PAPER_J] + [random_spd(rng) for _ in range(n - 1)])


def _rhs(inertia: np.ndarray, torque: np.ndarray):
    """Eqs. (2)-(3) (``eq:followersa``-``eq:followersb``) for solve_ivp, written independently of quatsync_env
    (np.cross, np.linalg.solve)."""
    n = inertia.shape[0]

    def f(_t, y):
        quat, omega = y[: 4 * n].reshape(n, 4), y[4 * n :].reshape(n, 3)
        v, e = quat[:, :3], quat[:, 3:]
        dq = np.concatenate((0.5 * (e * omega + np.cross(v, omega)), -0.5 * np.sum(v * omega, 1, keepdims=True)), 1)
        jw = np.einsum("nij,nj->ni", inertia, omega)
        dw = np.linalg.solve(inertia, (torque - np.cross(omega, jw))[..., None])[..., 0]
        return np.concatenate((dq.ravel(), dw.ravel()))

    return f


def _simulate(quat, omega, torque, inertia, dt, n_steps, substeps=1):
    jinv = np.linalg.inv(inertia)
    qs, ws = [quat], [omega]
    for _ in range(n_steps):
        quat, omega = dyn.integrate(quat, omega, torque, inertia, jinv, dt, substeps)
        qs.append(quat)
        ws.append(omega)
    return np.stack(qs), np.stack(ws)


# --------------------------------------------------------------------------------------------
# right-hand sides


def test_quat_kinematics_is_eq1(rng):
    q, w = so3.random_quat(rng, (4, 5)), rng.standard_normal((4, 5, 3))
    pure = np.concatenate((w, np.zeros((4, 5, 1))), axis=-1)
    np.testing.assert_allclose(dyn.quat_kinematics(q, w), 0.5 * so3.quat_mul(q, pure), atol=1e-15)
    # the derivative is tangent to S^3: d|Q|^2/dt = 2 Q . dQ/dt = 0
    np.testing.assert_allclose(np.sum(q * dyn.quat_kinematics(q, w), axis=-1), 0.0, atol=1e-15)


def test_euler_rates_is_eq2(rng):
    j = _inertias(4)
    w, tau = rng.standard_normal((6, 4, 3)), rng.standard_normal((6, 4, 3))
    got = dyn.euler_rates(w, tau, j, np.linalg.inv(j))
    jw = np.einsum("nij,bnj->bni", j, w)
    np.testing.assert_allclose(np.einsum("nij,bnj->bni", j, got), tau - np.cross(w, jw), atol=1e-12)
    np.testing.assert_allclose(dyn.kinetic_energy(w, j), 0.5 * np.einsum("bni,bni->bn", w, jw), atol=1e-15)


def test_integrate_does_not_modify_inputs_and_keeps_shapes(rng):
    j = _inertias(3)
    q, w, tau = so3.random_quat(rng, (2, 3)), rng.standard_normal((2, 3, 3)), rng.standard_normal((2, 3, 3))
    q0, w0 = q.copy(), w.copy()
    q1, w1 = dyn.integrate(q, w, tau, j, np.linalg.inv(j), 0.01, 3)
    np.testing.assert_array_equal(q, q0)
    np.testing.assert_array_equal(w, w0)
    assert q1.shape == q.shape and w1.shape == w.shape


def test_substeps_are_rk4_steps_of_dt_over_substeps(rng):
    j = _inertias(2)
    jinv = np.linalg.inv(j)
    q, w, tau = so3.random_quat(rng, 2), rng.standard_normal((2, 3)), 0.01 * rng.standard_normal((2, 3))
    qa, wa = dyn.integrate(q, w, tau, j, jinv, 0.02, substeps=4)
    qb, wb = q, w
    for _ in range(4):
        qb, wb = dyn.rk4_step(qb, wb, tau, j, jinv, 0.005)
    np.testing.assert_array_equal(qa, qb)
    np.testing.assert_array_equal(wa, wb)


def test_isotropic_body_follows_the_exponential_map(rng):
    """J = I: omega stays constant and Q(t) = Q(0) (x) exp_map(omega t / 2) exactly (``eq:followersa``)."""
    j = np.tile(0.02 * np.eye(3), (5, 1, 1))
    q0, w0 = so3.random_quat(rng, 5), rng.uniform(-2, 2, (5, 3))
    qs_, ws = _simulate(q0, w0, np.zeros((5, 3)), j, 0.01, 300)
    np.testing.assert_allclose(ws[-1], w0, atol=1e-15)
    exact = so3.quat_mul(q0, so3.exp_map(w0 * 3.0 / 2.0))
    np.testing.assert_allclose(qs_[-1], exact, atol=1e-11)


# --------------------------------------------------------------------------------------------
# accuracy of the integrator (numbers quoted in dynamics.py)


def test_torque_free_motion_conserves_momentum_and_energy():
    """Over 10 s at dt = 0.01 s (1000 RK4 steps, |w(0)| = 1 rad/s): the inertial angular momentum
    R J w and the kinetic energy are conserved. Measured relative drifts (max over the trajectory):
    paper J: 2.6e-11 (R J w) and 6.6e-13 (energy); two non-diagonal J with principal moments up to
    5x apart: up to 3.9e-10 and 1.9e-11. Asserted with a 10x margin."""
    n = 3
    j = _inertias(n)
    rng = np.random.default_rng(7)
    w0 = rng.standard_normal((n, 3))
    w0 /= np.linalg.norm(w0, axis=-1, keepdims=True)  # |w| = 1 rad/s
    quat, omega = _simulate(so3.random_quat(rng, n), w0, np.zeros((n, 3)), j, 0.01, 1000)
    mom = so3.rotate(quat, np.einsum("nij,tnj->tni", j, omega))  # R J w in the inertial frame
    energy = dyn.kinetic_energy(omega, j)
    drift_l = (np.linalg.norm(mom - mom[0], axis=-1) / np.linalg.norm(mom[0], axis=-1)).max(axis=0)
    drift_e = (np.abs(energy - energy[0]) / energy[0]).max(axis=0)
    print(f"\ntorque-free 10 s, dt=0.01, per body: rel. drift of R J w {drift_l}, of energy {drift_e}")
    assert drift_l[0] < 3e-10 and drift_e[0] < 1e-11  # paper inertia
    assert drift_l.max() < 4e-9 and drift_e.max() < 2e-10
    # the motion is not trivial: the body rates do change (tumbling about non-principal axes)
    assert np.abs(omega - omega[0]).max() > 0.1


@pytest.fixture(scope="module")
def constant_torque_reference():
    """Two bodies (paper J and a non-diagonal J) under constant torques for 10 s, solved by
    DOP853 at rtol 1e-12 / atol 1e-14; its own error (against rtol 1e-13) is about 1.6e-12."""
    n = 2
    j = _inertias(n, seed=5)
    q0 = np.stack((so3.axis_angle(np.array([1.0, 2.0, 3.0]), 0.7), so3.axis_angle(np.array([-1.0, 0.5, 2.0]), 2.0)))
    w0 = np.array([[0.6, -0.5, 0.6], [-0.3, 0.8, 0.2]])
    tau = np.array([[0.002, -0.004, 0.003], [-0.003, 0.001, 0.002]])  # [N m]; |w| stays below ~2 rad/s
    y0 = np.concatenate((q0.ravel(), w0.ravel()))
    sol = solve_ivp(_rhs(j, tau), (0.0, 10.0), y0, method="DOP853", rtol=1e-12, atol=1e-14, dense_output=True)
    assert sol.success
    return j, q0, w0, tau, sol


def test_constant_torque_matches_solve_ivp(constant_torque_reference):
    """dt = 0.01 s, 10 s: measured max |Q - Q_ref| = 2.7e-10 and max |w - w_ref| = 4.5e-10 rad/s
    over the whole trajectory with one substep (1.7e-11, 2.8e-11 with two); asserted 3e-9 and 3e-10.
    (The reference's own error is ~1.6e-12.)"""
    j, q0, w0, tau, sol = constant_torque_reference
    n = j.shape[0]
    ref = sol.sol(0.01 * np.arange(1001)).T
    q_ref, w_ref = ref[:, : 4 * n].reshape(-1, n, 4), ref[:, 4 * n :].reshape(-1, n, 3)
    for substeps, tol in ((1, 3e-9), (2, 3e-10)):
        quat, omega = _simulate(q0, w0, tau, j, 0.01, 1000, substeps)
        err_q = np.linalg.norm(quat - q_ref, axis=-1).max()
        err_w = np.linalg.norm(omega - w_ref, axis=-1).max()
        print(f"\nconstant torque 10 s vs solve_ivp, {substeps} substep(s): max |dQ| {err_q:.2e}, max |dw| {err_w:.2e}")
        assert err_q < tol
        assert err_w < tol
    assert np.linalg.norm(w_ref[-1] - w0, axis=-1).min() > 0.1  # the torque really acts
    # the solution keeps |Q| = 1 at every step
    np.testing.assert_allclose(np.linalg.norm(quat, axis=-1), 1.0, atol=1e-15)


def test_order_of_convergence_is_four(constant_torque_reference):
    """Global error at t = 2 s for h = 0.04, 0.02, 0.01 s with |w| ~ 3 rad/s: the observed order
    log2(e(2h) / e(h)) measures 4.04 and 4.01 (errors 5.1e-6, 3.1e-7, 1.9e-8)."""
    j, q0, _, tau, _ = constant_torque_reference
    w0 = np.array([[2.0, -1.5, 1.8], [-1.0, 2.5, 0.7]])
    t_end = 2.0
    y0 = np.concatenate((q0.ravel(), w0.ravel()))
    sol = solve_ivp(_rhs(j, tau), (0.0, t_end), y0, method="DOP853", rtol=1e-13, atol=1e-15)
    ref = sol.y[:, -1]
    errors = []
    for h in (0.04, 0.02, 0.01):
        quat, omega = _simulate(q0, w0, tau, j, h, int(round(t_end / h)))
        errors.append(np.abs(np.concatenate((quat[-1].ravel(), omega[-1].ravel())) - ref).max())
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    print(f"\nerrors at t=2 s for h=0.04,0.02,0.01: {errors}, observed orders {orders}")
    assert errors[-1] > 1e-11  # well above the reference's own error
    assert np.all((orders > 3.5) & (orders < 4.5))


@pytest.mark.slow
def test_unit_norm_after_1e5_steps():
    """|Q| = 1 to 1e-12 after 10^5 steps of 0.01 s (1000 s), 2 x 10 bodies tumbling at up to 5 rad/s."""
    rng = np.random.default_rng(1)
    j = np.tile(PAPER_J, (10, 1, 1))
    jinv = np.linalg.inv(j)
    quat, omega = so3.random_quat(rng, (2, 10)), rng.uniform(-5.0, 5.0, (2, 10, 3))
    tau = np.zeros((2, 10, 3))
    energy0 = dyn.kinetic_energy(omega, j)
    for _ in range(100_000):
        quat, omega = dyn.rk4_step(quat, omega, tau, j, jinv, 0.01)
    norm_err = np.abs(np.linalg.norm(quat, axis=-1) - 1.0).max()
    energy_err = np.abs(dyn.kinetic_energy(omega, j) / energy0 - 1.0).max()
    print(f"\n1e5 steps: max ||Q| - 1| {norm_err:.1e}, rel. energy drift {energy_err:.1e}")
    assert norm_err < 1e-12
    # and it is still a sensible rigid-body motion after 1000 s
    assert energy_err < 1e-4


# --------------------------------------------------------------------------------------------
# the Simulator's stepping


def test_simulator_applies_max_torque_times_clipped_action(rng):
    cfg = SyncConfig(n_agents=3, edges=((0, 1), (1, 2)), max_torque=0.3, substeps=2)
    sim = Simulator(cfg)
    sim.reset(seed=0)
    q0, w0 = sim.quat.copy(), sim.omega.copy()
    action = np.array([[[0.5, -0.2, 1.0], [2.0, -3.0, 0.1], [0.0, 0.0, -1.0]]])
    sim.step(action)
    q_ref, w_ref = dyn.integrate(
        q0, w0, 0.3 * np.clip(action, -1, 1), cfg.inertia, np.linalg.inv(cfg.inertia), cfg.dt, 2
    )
    np.testing.assert_array_equal(sim.quat, q_ref)
    np.testing.assert_array_equal(sim.omega, w_ref)
    assert sim.steps.tolist() == [1]


@pytest.mark.parametrize("noise", [0.0, 0.05], ids=["exact", "noisy"])
@pytest.mark.parametrize("mode", ["leaderless", "leader_follower"])
def test_batched_step_equals_single_environments(noise, mode):
    """Simulator(n_envs=B) seeded s is bit-identical to B Simulators seeded s + b, step after step."""
    cfg = SyncConfig(mode=mode, measurement_noise_std=noise, include_angular_velocity=True, max_steps=15)
    n_envs, seed = 4, 21
    batched = Simulator(cfg, n_envs=n_envs)
    singles = [Simulator(cfg) for _ in range(n_envs)]
    obs_b = batched.reset(seed=seed)
    for b, s in enumerate(singles):
        np.testing.assert_array_equal(obs_b[b], s.reset(seed=seed + b)[0])
    np.testing.assert_array_equal(batched.quat_d, np.concatenate([s.quat_d for s in singles]))
    rng = np.random.default_rng(0)
    for _ in range(15):
        action = rng.uniform(-1.2, 1.2, (n_envs, cfg.n_agents, 3))
        obs, rew, trunc, info = batched.step(action)
        for b, s in enumerate(singles):
            o1, r1, t1, i1 = s.step(action[b : b + 1])
            np.testing.assert_array_equal(obs[b], o1[0])
            np.testing.assert_array_equal(rew[b], r1[0])
            assert trunc[b] == t1[0]
            np.testing.assert_array_equal(batched.state()[b], s.state()[0])
            assert set(info) == set(i1)
            for k in info:
                np.testing.assert_array_equal(info[k][b], i1[k][0], err_msg=k)
    assert trunc.all()
    # the copies really differ from one another
    assert not np.array_equal(batched.state()[0], batched.state()[1])


def test_partial_reset_and_set_state(rng):
    cfg = SyncConfig(n_agents=4, graph="path", max_steps=5)
    sim = Simulator(cfg, n_envs=3)
    sim.reset(seed=3)
    for _ in range(5):
        _, _, trunc, _ = sim.step(np.zeros((3, 4, 3)))
    assert trunc.all()
    before = sim.state().copy()
    sim.reset(seed=100, env_indices=[1])
    assert sim.steps.tolist() == [5, 0, 5]
    np.testing.assert_array_equal(sim.state()[[0, 2]], before[[0, 2]])
    fresh = Simulator(cfg)
    fresh.reset(seed=100)  # the k-th listed copy gets seed + k
    np.testing.assert_array_equal(sim.state()[1], fresh.state()[0])
    quat = so3.random_quat(rng, 4)
    obs = sim.set_state(quat=quat, omega=np.zeros((4, 3)), env_indices=[2])
    np.testing.assert_array_equal(sim.quat[2], quat)
    np.testing.assert_allclose(
        sim.layout.decode(obs[2])["own"], so3.rotate_inv(quat[:, None], cfg.ref_vectors), atol=1e-15
    )


def test_simulator_bad_inputs():
    cfg = SyncConfig(n_agents=3, graph="path")
    with pytest.raises(TypeError, match="config must be a SyncConfig"):
        Simulator({"n_agents": 3})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_envs must be a positive integer, got 0"):
        Simulator(cfg, n_envs=0)
    sim = Simulator(cfg, n_envs=2)
    with pytest.raises(RuntimeError, match=r"step\(\) called before reset\(\)"):
        sim.step(np.zeros((2, 3, 3)))
    sim.reset(seed=0, env_indices=[0])
    with pytest.raises(RuntimeError, match=r"before reset\(\) \(environment copies \[1\]\)"):
        sim.step(np.zeros((2, 3, 3)))
    sim.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(2, 3, 3\), got \(3, 3\)"):
        sim.step(np.zeros((3, 3)))
    bad = np.zeros((2, 3, 3))
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="action for agent_2 of environment copy 1 is not finite"):
        sim.step(bad)
    bad[1, 2, 0] = -np.inf
    with pytest.raises(ValueError, match="agent_2 of environment copy 1 is not finite"):
        sim.step(bad)
    with pytest.raises(ValueError, match="action must be numeric"):
        sim.step("zero")
