"""The JAX twin (quatsync_env.jax) against the numba Simulator, its gradients, jit/vmap, float32.

The agreement tests run the numba :class:`~quatsync_env.core.Simulator` under a non-trivial action
sequence (the differentiated-rate controller plus seeded Gaussian exploration, some actions beyond
the clip), record its random draws after every step (disturbance, noise, delays, losses, the active
graph) and feed them, with the same actions, to :func:`quatsync_env.jax.step_core`; state,
observation, reward and the info terms must agree to 1e-10 over 1,000 steps.
"""

from __future__ import annotations

import numpy as np
import pytest

jax = pytest.importorskip("jax")
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

from baselines.differentiated import DifferentiatedRateController  # noqa: E402
from quatsync_env import Simulator, SyncConfig, so3  # noqa: E402
from quatsync_env.jax import twin  # noqa: E402

TOL = 1e-10
STEPS = 1000

SWITCH = (((0, 1), (1, 2), (2, 3)), ((0, 2), (2, 3), (3, 1)))
CONFIGS = {
    "default": {},
    # leader-follower with a moving reference, the observed rate and the precision term
    "leader_follower": dict(
        mode="leader_follower", quat_d_rate=(0.05, 0.0, -0.03), include_angular_velocity=True, w_precision=0.1
    ),
    # sensor noise and bias, random and constant disturbance torques, shared reward, start near a common attitude
    "noise": dict(
        measurement_noise_std=0.02,
        measurement_bias_std=0.01,
        disturbance_std=0.02,
        disturbance_torque=(0.01, 0.0, -0.005),
        shared_reward=True,
        init_attitude="near",
    ),  # fmt: skip
    # per-edge delays with jitter, the link age observed; 5 fixed substeps
    "delayed": dict(n_agents=5, edge_delays=(3, 0, 5, 1), link_jitter=2, observe_link_age=True, substeps=5),
    # losses with age on a directed tree
    "lossy": dict(
        n_agents=6,
        edges=((0, 1), (0, 2), (1, 3), (1, 4), (2, 5)),
        directed=True,
        link_loss=0.3,
        observe_link_age=True,
        link_delay=1,
    ),  # fmt: skip
    # random switching between two graphs, with a delay so the channel runs too
    "switching": dict(
        n_agents=4, switching_edges=SWITCH, switch_mode="random", switch_period=0.05, link_delay=2, w_precision=0.05
    ),
    # cyclic switching; bodies spun up (by the controller's action negated) beyond the adaptive-substep
    # threshold (7.4 rad/s) and past max_rate, where the copies terminate and coast
    "spinning": dict(n_agents=4, switching_edges=SWITCH, switch_period=0.1, init_max_rate=20.0, max_rate=30.0),
}
SPIN_UP = {"spinning"}


def record(config: SyncConfig, n_envs: int, steps: int, seed: int = 3, sign: float = 1.0) -> dict:
    """Run the numba simulator; return its initial state and draws, actions, draws and outputs per step
    (actions: ``sign`` times the controller's, plus exploration)."""
    sim = Simulator(config, n_envs)
    obs = sim.reset(seed=seed)
    B, N, m, D = n_envs, config.n_agents, config.n_vectors, config.graph_obj.max_degree
    ctrl = DifferentiatedRateController(config, n_envs=B, filter_time=0.05)
    rng = np.random.default_rng(seed + 100)
    ch = sim.channel

    def noise():
        return sim._noise.copy() if sim._noisy else np.zeros((B, N, m, 3))

    def graph():
        return ch._current.copy()

    def channel_draws():
        if not ch.active:
            return np.zeros((B, N, D), np.int64), np.zeros((B, N, D), bool)
        return ch.delay.copy(), ch.lost.astype(bool)

    bias = sim.bias.copy() if sim._biased else np.zeros((B, N, m, 3))
    init = dict(
        quat=sim.quat.copy(), omega=sim.omega.copy(), quat_d=sim.quat_d.copy(), bias=bias, noise=noise(),
        graph=graph(), obs=obs.copy(),
    )  # fmt: skip
    keys = ("action", "disturbance", "noise", "delay", "lost", "graph", "quat", "omega", "obs", "reward", "terminated")
    rec = {k: [] for k in keys}
    infos: dict[str, list] = {}
    for _ in range(steps):
        action = sign * ctrl.act_batch(obs) + 0.4 * rng.standard_normal((B, N, 3))
        obs, reward, _, info = sim.step(action)
        delay, lost = channel_draws()
        for k, v in (
            ("action", action), ("disturbance", sim.plant.torque.copy()), ("noise", noise()), ("delay", delay),
            ("lost", lost), ("graph", graph()), ("quat", sim.quat.copy()), ("omega", sim.omega.copy()),
            ("obs", obs.copy()), ("reward", reward.copy()), ("terminated", sim.terminated.copy()),
        ):  # fmt: skip
            rec[k].append(v)
        for k, v in info.items():
            infos.setdefault(k, []).append(np.array(v))
        done = sim.terminated
        if done.any():  # the controller's state of a coasting copy no longer matters; keep it finite
            ctrl.reset(np.flatnonzero(done))
    out = {k: np.stack(v) for k, v in rec.items()}
    out["info"] = {k: np.stack(v) for k, v in infos.items()}
    out["init"] = init
    return out


def run_twin(params: twin.TwinParams, rec: dict, batched: bool = True) -> dict:
    """Feed the recorded actions and draws to the twin (``vmap`` over copies, or one copy unbatched)."""
    init = rec["init"]

    def one(init_b, seq_b):
        state, obs0 = twin.reset_core(
            init_b["quat"], init_b["omega"], init_b["quat_d"], init_b["bias"], init_b["noise"], init_b["graph"], params
        )

        def body(state, x):
            draws = twin.Draws(x["disturbance"], x["noise"], x["delay"], x["lost"], x["graph"])
            state, obs, reward, done, info = twin.step_core(state, x["action"], draws, params)
            return state, dict(quat=state.quat, omega=state.omega, obs=obs, reward=reward, info=info)

        _, ys = jax.lax.scan(body, state, seq_b)
        return obs0, ys

    seq = {k: rec[k] for k in ("action", "disturbance", "noise", "delay", "lost", "graph")}
    seq = {k: np.swapaxes(v, 0, 1) for k, v in seq.items()}  # (B, T, ...); numpy: no eager JAX op compiles
    init_n = {k: v for k, v in init.items() if k != "obs"}
    if batched:
        obs0, ys = jax.jit(jax.vmap(one))(init_n, seq)
    else:
        assert init["quat"].shape[0] == 1
        obs0, ys = jax.jit(one)({k: v[0] for k, v in init_n.items()}, {k: v[0] for k, v in seq.items()})
        obs0, ys = jax.tree.map(lambda x: np.asarray(x)[None], (obs0, ys))
    ys = jax.tree.map(lambda x: np.swapaxes(np.asarray(x), 0, 1), ys)  # (T, B, ...)
    ys["obs0"] = np.asarray(obs0)
    return ys


def assert_agrees(rec: dict, out: dict, config: SyncConfig) -> None:
    np.testing.assert_allclose(out["obs0"], rec["init"]["obs"], rtol=0, atol=TOL, err_msg="reset observation")
    for k in ("quat", "omega", "obs", "reward"):
        np.testing.assert_allclose(out[k], rec[k], rtol=0, atol=TOL, err_msg=k)
    np.testing.assert_array_equal(out["info"]["terminated"], rec["terminated"])
    for k, v in rec["info"].items():
        if k == "clipped":
            np.testing.assert_array_equal(out["info"][k], v)
        else:
            np.testing.assert_allclose(out["info"][k], v, rtol=1e-12, atol=TOL * 1e3 if "deg" in k else TOL, err_msg=k)


@pytest.mark.parametrize(
    "name", [n if n not in ("noise", "lossy") else pytest.param(n, marks=pytest.mark.slow) for n in CONFIGS]
)
def test_twin_equals_numba_batched(name):
    config = SyncConfig(**CONFIGS[name])
    rec = record(config, 4, STEPS, sign=-1.0 if name in SPIN_UP else 1.0)
    out = run_twin(twin.TwinParams.from_config(config), rec)
    assert_agrees(rec, out, config)
    # the action sequence is not trivial: it clips sometimes and moves the bodies
    assert rec["info"]["clipped"].sum() > 0
    assert np.ptp(rec["quat"][:, :, :, 3]) > 1e-3
    if name == "spinning":
        assert out["info"]["substeps"].max() > 1  # the adaptive rule was exercised
        assert rec["terminated"][-1].any()  # and some copy ended above max_rate


@pytest.mark.parametrize(
    "name",
    ["default"]
    + [pytest.param(n, marks=pytest.mark.slow) for n in ("leader_follower", "noise", "delayed", "lossy", "switching")],
)
def test_twin_equals_numba_single(name):
    config = SyncConfig(**CONFIGS[name])
    rec = record(config, 1, STEPS, seed=11)
    assert_agrees(rec, run_twin(twin.TwinParams.from_config(config), rec, batched=False), config)


# ------------------------------------------------------------------------------------------------
# gradients, jit and vmap, float32, the twin's own draws
def episode_return(params: twin.TwinParams, steps: int, seed: int = 0):
    """A scalar function of a policy gain ``theta`` (3,): the team's return over ``steps`` steps of a
    tanh-linear policy, with the step's random draws from a fixed key."""
    rng = np.random.default_rng(seed)
    W = 0.5 * rng.standard_normal((params.obs_dim, 3))
    key0 = np.asarray(jax.random.PRNGKey(seed))
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(seed + 1), steps))

    def ret(theta):
        state0, obs0 = twin.reset(key0, params)

        def body(carry, key):
            state, obs = carry
            action = 0.05 * jnp.tanh((obs @ W) * theta)
            state, obs, reward, _, info = twin.step(key, state, action, params)
            return (state, obs), (jnp.sum(reward), jnp.sum(info["substeps_capped"]))

        _, (r, capped) = jax.lax.scan(body, (state0, obs0), keys)
        return jnp.sum(r), jnp.sum(capped)

    return ret


@pytest.mark.parametrize(
    "overrides",
    [
        pytest.param(dict(w_precision=0.1, precision_eps=1e-4), id="default_precision"),
        pytest.param(
            dict(
                mode="leader_follower",
                measurement_noise_std=0.01,
                n_agents=5,
                link_delay=2,
                link_loss=0.2,
                disturbance_std=0.01,
            ),
            id="leader_noise_channel",
            marks=pytest.mark.slow,
        ),
    ],  # fmt: skip
)
def test_grad_matches_central_differences(overrides):
    config = SyncConfig(**overrides)
    params = twin.TwinParams.from_config(config, substep_bound=config.substeps)
    ret = episode_return(params, 200)
    theta = np.array([0.8, -0.5, 1.2])
    value_and_grad = jax.jit(jax.value_and_grad(ret, has_aux=True))  # one compile, used for the differences too
    (value, capped), grad = value_and_grad(theta)
    assert int(capped) == 0  # the bound held: the same step as the numba one

    def f(t):
        return float(value_and_grad(t)[0][0])

    h = 1e-5
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd = (f(theta + e) - f(theta - e)) / (2 * h)
        assert abs(float(grad[k]) - float(fd)) <= 1e-5 * abs(float(fd)), (k, float(grad[k]), float(fd))
    assert np.all(np.abs(np.asarray(grad)) > 0)  # every gain moves the return
    assert np.isfinite(float(value))


def test_grad_needs_a_substep_bound():
    """Without ``substep_bound`` the adaptive substeps run in a while_loop, which reverse mode refuses."""
    params = twin.TwinParams.from_config(SyncConfig(n_agents=3))
    ret = episode_return(params, 5)
    with pytest.raises(ValueError, match="while_loop"):
        jax.make_jaxpr(jax.grad(lambda t: ret(t)[0]))(np.ones(3))  # refused while tracing


def test_substep_bound_caps_and_counts():
    """A body that needs more substeps than the bound gets the bound, counted in substeps_capped."""
    config = SyncConfig(n_agents=2, init_omega=((20.0, 0.0, 0.0), (0.1, 0.0, 0.0)))
    exact = twin.TwinParams.from_config(config)
    capped = twin.TwinParams.from_config(config, substep_bound=2)
    s0, _ = jax.jit(twin.reset)(jax.random.PRNGKey(0), exact)
    a = np.zeros((2, 3))
    step = jax.jit(twin.step)
    s1, _, _, _, info1 = jax.device_get(step(jax.random.PRNGKey(1), s0, a, exact))
    s2, _, _, _, info2 = jax.device_get(step(jax.random.PRNGKey(1), s0, a, capped))
    assert int(info1["substeps"][0]) > 2 and int(info1["substeps"][1]) == 1
    np.testing.assert_array_equal(np.asarray(info2["substeps_capped"]), [True, False])
    np.testing.assert_array_equal(np.asarray(s1.omega[1]), np.asarray(s2.omega[1]))  # the slow body: unchanged
    assert 0 < np.abs(s1.quat[0] - s2.quat[0]).max() < 1e-4  # the fast one: a coarser step
    # the numba step agrees with the exact form
    sim = Simulator(config, 1)
    sim.reset(seed=0)
    sim.set_state(quat=np.asarray(s0.quat))
    sim.step(np.zeros((1, 2, 3)))
    np.testing.assert_allclose(np.asarray(s1.quat), sim.quat[0], rtol=0, atol=TOL)
    with pytest.raises(ValueError, match="substep_bound"):
        twin.TwinParams.from_config(SyncConfig(substeps=3), substep_bound=2)


def test_jit_vmap_and_batched_equals_single():
    config = SyncConfig(**CONFIGS["lossy"])
    params = twin.TwinParams.from_config(config)
    B = 6
    state, obs = jax.jit(twin.reset_batch, static_argnums=2)(jax.random.PRNGKey(4), params, B)
    assert obs.shape == (B, config.n_agents, params.obs_dim) and state.quat.shape == (B, config.n_agents, 4)
    action = np.full((B, config.n_agents, 3), 0.3)
    key = jax.random.PRNGKey(5)
    out = jax.device_get(jax.jit(twin.step_batch)(key, state, action, params))
    keys = np.asarray(jax.jit(jax.random.split, static_argnums=1)(key, B))
    state_n = jax.device_get(state)
    step1 = jax.jit(twin.step)
    for b in range(B):
        single = step1(keys[b], jax.tree.map(lambda x, b=b: x[b], state_n), action[b], params)
        np.testing.assert_array_equal(np.asarray(single[1]), out[1][b])
        np.testing.assert_array_equal(np.asarray(single[2]), out[2][b])
    # the copies differ (their own draws), and the state stays on the unit sphere
    assert np.abs(out[1][0] - out[1][1]).max() > 1e-3
    np.testing.assert_allclose(np.linalg.norm(out[0].quat, axis=-1), 1.0, atol=1e-12)


def test_float32_runs_finite_and_close_to_float64():
    """The float32 twin runs the float64 model in single precision: over 300 steps of an open-loop action
    pattern from the numba simulator's initial state, its returns agree with the numba (float64) ones."""
    config = SyncConfig(**CONFIGS["leader_follower"])
    p32 = twin.TwinParams.from_config(config, dtype=jnp.float32)
    B, T, N = 2, 300, config.n_agents
    sim = Simulator(config, B)
    sim.reset(seed=5)
    phase = np.random.default_rng(0).uniform(0, 2 * np.pi, (N, 3))
    actions = np.stack([np.broadcast_to(0.3 * np.sin(0.05 * t + phase), (B, N, 3)) for t in range(T)])
    ref = np.stack([sim.step(a)[1] for a in actions])  # (T, B, N) float64 rewards
    zeros = np.zeros((B, N, config.n_vectors, 3))

    def run(quat, omega, quat_d, acts):
        state, _ = jax.vmap(twin.reset_core, in_axes=(0, 0, 0, 0, 0, None, None))(
            quat, omega, quat_d, zeros, zeros, 0, p32
        )

        def body(state, a):
            state, obs, reward, _, _ = twin.step_batch(jax.random.PRNGKey(0), state, a, p32)
            return state, (reward, obs)

        return jax.lax.scan(body, state, acts)

    init = Simulator(config, B)
    init.reset(seed=5)
    state, (r32, obs32) = jax.device_get(jax.jit(run)(init.quat, init.omega, init.quat_d, actions))
    assert state.quat.dtype == np.float32 and r32.dtype == np.float32 and obs32.dtype == np.float32
    assert np.isfinite(r32).all() and np.isfinite(obs32).all()
    # float32 rounding, not a different model: the returns agree to 1e-3 relative over 3 s
    np.testing.assert_allclose(r32.sum(0), ref.sum(0), rtol=1e-3)
    assert not np.allclose(r32.sum(0), ref.sum(0), rtol=1e-12)  # and it did run in single precision


def test_reset_draws_follow_the_config():
    base = dict(n_agents=7, init_max_rate=0.3)
    for overrides in ({}, dict(init_attitude="near", init_max_angle_deg=10.0, mode="leader_follower")):
        config = SyncConfig(**base, **overrides)
        params = twin.TwinParams.from_config(config)
        state, obs = jax.device_get(jax.jit(twin.reset_batch, static_argnums=2)(jax.random.PRNGKey(2), params, 64))
        q = state.quat
        np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
        w = np.linalg.norm(np.asarray(state.omega), axis=-1)
        assert w.max() <= 0.3 and w.max() > 0.2
        if overrides.get("init_attitude") == "near":  # every pair within 2 x 10 deg
            rel = so3.relative_angle(q[:, :, None], q[:, None, :])
            assert rel.max() <= np.radians(20.0) + 1e-9
        if config.leader_follower:
            assert np.abs(state.quat_d[0] - state.quat_d[1]).max() > 1e-3
        # the observation of the drawn state is the numba observation of it
        sim = Simulator(config, 64)
        sim.reset(seed=0)
        ref = sim.set_state(quat=q, omega=np.asarray(state.omega))
        if config.leader_follower:
            ref = sim.set_state(quat_d=np.asarray(state.quat_d))
        np.testing.assert_allclose(np.asarray(obs), ref, rtol=0, atol=TOL)


def test_params_refuse_bad_input():
    with pytest.raises(TypeError, match="SyncConfig"):
        twin.TwinParams.from_config({"n_agents": 3})
    with pytest.raises(ValueError, match="dtype"):
        twin.TwinParams.from_config(SyncConfig(), dtype=jnp.float16)
    with pytest.raises(ValueError, match="substep_bound"):
        twin.TwinParams.from_config(SyncConfig(), substep_bound=0)


NOT_IN_TWIN = {"actuator_lag"}
"""SyncConfig fields only the numba step implements (the twin refuses them away from their default)."""


def test_every_config_field_is_covered(monkeypatch):
    """The twin implements every SyncConfig field but those of NOT_IN_TWIN; a field it does not know, set away
    from its default, is refused by name (a new field must be added to the twin, or stay at its default, before
    the twin runs it)."""
    import dataclasses

    assert {f.name for f in dataclasses.fields(SyncConfig)} == set(twin.COVERED_FIELDS) | NOT_IN_TWIN
    with pytest.raises(ValueError, match="SyncConfig.actuator_lag"):
        twin.TwinParams.from_config(SyncConfig(actuator_lag=0.1))
    monkeypatch.setattr(twin, "COVERED_FIELDS", twin.COVERED_FIELDS - {"link_jitter"})
    twin.TwinParams.from_config(SyncConfig())  # at its default: accepted
    with pytest.raises(ValueError, match="SyncConfig.link_jitter"):
        twin.TwinParams.from_config(SyncConfig(link_jitter=2, link_delay=1))


@pytest.mark.slow
def test_analytic_gradients_improve_a_linear_policy():
    """Back-propagation through 200 steps (B = 8 copies) as a policy optimiser: 30 Adam steps on a
    tanh-linear policy of the observation (rates observed) raise the return by more than 40%."""
    import optax

    config = SyncConfig(n_agents=4, include_angular_velocity=True, init_max_rate=0.5, max_steps=200)
    params = twin.TwinParams.from_config(config, substep_bound=1)
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(0), 8))

    def ret(W):
        state, obs = jax.vmap(twin.reset, in_axes=(0, None))(keys, params)

        def body(carry, _):
            state, obs = carry
            step = jax.vmap(twin.step, in_axes=(None, 0, 0, None))
            state, obs, reward, _, _ = step(jax.random.PRNGKey(0), state, jnp.tanh(obs @ W), params)
            return (state, obs), jnp.mean(jnp.sum(reward, axis=-1))

        return jnp.sum(jax.lax.scan(body, (state, obs), None, 200)[1])

    value_and_grad = jax.jit(jax.value_and_grad(ret))
    W = np.zeros((params.obs_dim, 3))
    opt = optax.adam(0.02)
    opt_state = opt.init(W)
    first = None
    for _ in range(30):
        value, grad = value_and_grad(W)
        first = float(value) if first is None else first
        updates, opt_state = opt.update(-grad, opt_state, W)
        W = optax.apply_updates(W, updates)
    last = float(value_and_grad(W)[0])
    assert first < 0 and last > 0.6 * first, (first, last)


def test_reference_error_is_the_leaders_reward_term_for_every_agent():
    """``reference_error``: ``sum_l w_l |R_i^T a_l - R_d^T a_l|^2`` per agent (SciPy's rotations as the oracle),
    batched, and for the leader exactly what the reward charges it (its leader term over ``k``)."""
    from scipy.spatial.transform import Rotation

    config = SyncConfig(mode="leader_follower", n_agents=4, reward_vector_weights=(1.0, 2.0))
    p = twin.TwinParams.from_config(config)
    rng = np.random.default_rng(4)
    quat = Rotation.random(2 * 4, random_state=rng).as_quat().reshape(2, 4, 4)  # scalar-last, as the paper
    quat_d = Rotation.random(2, random_state=rng).as_quat()
    got = np.asarray(twin.reference_error(jnp.asarray(quat), jnp.asarray(quat_d), p))
    a = np.array(config.ref_vectors)  # a writable copy (SciPy refuses read-only buffers)
    w = np.asarray(config.reward_vector_weights)
    for b in range(2):
        b_d = Rotation.from_quat(quat_d[b]).inv().apply(a)
        for i in range(4):
            b_i = Rotation.from_quat(quat[b, i]).inv().apply(a)
            assert got[b, i] == pytest.approx(float(np.sum(w * np.sum((b_i - b_d) ** 2, axis=-1))), rel=1e-12)
    exact = twin._body_vectors(jnp.asarray(quat[0]), p.ref_vectors)
    ref_b = twin._body_vectors(jnp.asarray(quat_d[0]), p.ref_vectors)
    _, terms = twin.reward_stage(exact, ref_b, jnp.zeros((4, 3)), jnp.zeros((4, 3)), p)
    assert float(terms["leader"][0]) == pytest.approx(float(p.k[1]) * got[0, 0], rel=1e-12)
    assert np.all(np.asarray(terms["leader"][1:]) == 0.0) and np.all(got[0, 1:] > 0.0)
