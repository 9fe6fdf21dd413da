"""The communication channel and the plant-side options, each against a small independent reference.

- delay: a plain-Python loop with a queue of past measurements;
- loss and jitter: every neighbour slot holds a past measurement of that neighbour, as old as the
  observed age says, and losses happen at the configured rate;
- directed and switching graphs: the slots and masks each agent sees;
- a rotating reference: the analytic ``Q_d(t)`` from SciPy;
- disturbances and sensor bias: the oracle of ``tests/oracle_step.py`` with the extra torque, and
  the renormalised biased vectors;
- every option: a batch of copies equals single environments seeded ``seed + b``, bit for bit.
"""

from __future__ import annotations

import copy
from collections import deque

import numpy as np
import oracle_step
import pytest
from scipy.spatial.transform import Rotation

from quatsync_env import so3
from quatsync_env.config import SyncConfig
from quatsync_env.core import Simulator

TREE = ((0, 1), (0, 2), (1, 3), (1, 4), (2, 5))


def _run(sim: Simulator, n: int, seed: int = 0, scale: float = 0.3):
    """Reset and step ``n`` times with random actions; yields (obs, exact measurements) after each."""
    rng = np.random.default_rng(seed)
    yield sim.reset(seed=seed).copy(), sim.measurements().copy()
    for _ in range(n):
        obs = sim.step(rng.uniform(-scale, scale, (sim.n_envs, sim.n_agents, 3)))[0].copy()
        yield obs, sim.measurements().copy()


@pytest.mark.parametrize("delay", [1, 3, 10])
def test_delayed_neighbours_match_a_queue(delay: int) -> None:
    cfg = SyncConfig(n_agents=6, edges=TREE, link_delay=delay, max_steps=200)
    sim = Simulator(cfg, 2)
    lay, g = sim.layout, sim.graph
    queue: deque[np.ndarray] = deque(maxlen=delay + 1)
    for t, (obs, b) in enumerate(_run(sim, 40)):
        queue.append(b)
        sent = queue[0]  # the report of step t - delay (before that: the step-0 report, queue[0] too)
        parts = lay.decode(obs)
        np.testing.assert_array_equal(parts["own"], b)  # own measurements are never delayed
        for i in range(6):
            for k, j in enumerate(g.neighbors(i)):
                np.testing.assert_array_equal(parts["neighbors"][:, i, k], sent[:, j], err_msg=f"t={t} i={i} j={j}")


@pytest.mark.parametrize("directed", [False, True])
def test_per_edge_delays_match_a_queue_per_link(directed: bool) -> None:
    delays = (0, 3, 1, 5, 2)
    cfg = SyncConfig(n_agents=6, edges=TREE, edge_delays=delays, directed=directed, max_steps=200)
    assert cfg.max_delay == 5 and cfg.channel_active
    sim = Simulator(cfg, 2)
    lay, g = sim.layout, sim.graph
    of_link = {}
    for k, (u, v) in enumerate(TREE):
        of_link[(u, v)] = delays[k]  # v receives from u
        if not directed:
            of_link[(v, u)] = delays[k]
    history = []
    for t, (obs, b) in enumerate(_run(sim, 30)):
        history.append(b)
        parts = lay.decode(obs)
        for i in range(6):
            for k, j in enumerate(g.neighbors(i)):
                d = of_link[(j, i)]
                np.testing.assert_array_equal(parts["neighbors"][:, i, k], history[max(t - d, 0)][:, j])
    with pytest.raises(ValueError, match="edge_delays has 2 entries for 5 edges"):
        SyncConfig(n_agents=6, edges=TREE, edge_delays=(1, 2))
    with pytest.raises(ValueError, match=r"edge_delays\[1\]"):
        SyncConfig(n_agents=6, edges=TREE, edge_delays=(1, -2, 0, 0, 0))


def test_zero_delay_channel_options_are_the_paper_step() -> None:
    """link_delay=0 and no loss is the instant channel; a lossy channel that happens to lose nothing
    (loss 1e-12) gives the same observations as the instant one."""
    a = Simulator(SyncConfig(n_agents=6, edges=TREE), 2)
    b = Simulator(SyncConfig(n_agents=6, edges=TREE, link_loss=1e-12), 2)
    for (oa, _), (ob, _) in zip(_run(a, 30), _run(b, 30), strict=True):
        np.testing.assert_array_equal(oa, ob)


@pytest.mark.parametrize(
    "kw", [dict(link_loss=0.4), dict(link_delay=2, link_jitter=3), dict(link_loss=0.3, link_jitter=2)]
)
def test_lossy_and_jittered_slots_hold_past_reports_as_old_as_observed(kw: dict) -> None:
    cfg = SyncConfig(n_agents=6, edges=TREE, observe_link_age=True, max_steps=500, **kw)
    sim = Simulator(cfg, 3)
    lay, g = sim.layout, sim.graph
    history, updates, chances = [], 0, 0
    previous = None
    for t, (obs, b) in enumerate(_run(sim, 300)):
        history.append(b)
        parts = lay.decode(obs)
        age_steps = np.rint(parts["link_age"] / cfg.dt).astype(int)
        for i in range(6):
            for k, j in enumerate(g.neighbors(i)):
                for c in range(3):
                    a = age_steps[c, i, k]
                    assert 0 <= a <= t
                    lo = kw.get("link_delay", 0)
                    if "link_loss" not in kw:
                        assert lo <= a <= lo + kw.get("link_jitter", 0) or t < lo, (t, a)
                    np.testing.assert_array_equal(parts["neighbors"][c, i, k], history[t - a][c, j])
        if previous is not None and set(kw) == {"link_loss"}:
            sent = t - age_steps
            updates += int((sent == t)[:, :, :].sum() - (parts["mask"] == 0).sum())
            chances += int((parts["mask"] > 0).sum())
        previous = parts
    if set(kw) == {"link_loss"}:  # without delays a slot is fresh exactly when its message got through
        rate = updates / chances
        p = kw["link_loss"]
        assert abs(rate - (1 - p)) < 4 * np.sqrt(p * (1 - p) / chances), rate


def test_directed_tree_agents_hear_their_parents_only() -> None:
    cfg = SyncConfig(n_agents=6, edges=TREE, directed=True)
    g = cfg.graph_obj
    assert g.directed and g.max_degree == 1
    assert [g.neighbors(i) for i in range(6)] == [[], [0], [0], [1], [1], [2]]
    sim = Simulator(cfg, 1)
    obs, b = next(_run(sim, 0))
    parts = sim.layout.decode(obs)
    assert parts["mask"][0, 0, 0] == 0.0 and parts["mask"][0, 3, 0] == 1.0
    np.testing.assert_array_equal(parts["neighbors"][0, 3, 0], b[0, 1])
    # reversed edges: parents hear their children; on a path the last agent is then the one root
    up = SyncConfig(n_agents=6, edges=tuple((i + 1, i) for i in range(5)), directed=True).graph_obj
    assert up.neighbors(0) == [1] and up.neighbors(5) == [] and up.roots().tolist() == [5]
    # the reversed tree has three leaves that hear no one: refused (tests/test_graph.py)
    with pytest.raises(ValueError, match="no rooted spanning tree"):
        SyncConfig(n_agents=6, edges=tuple((v, u) for u, v in TREE), directed=True)
    with pytest.raises(ValueError, match="duplicate"):
        SyncConfig(n_agents=3, edges=((0, 1), (0, 1), (1, 2)), directed=True)
    SyncConfig(n_agents=3, edges=((0, 1), (1, 0), (1, 2)), directed=True)  # both directions: fine


def test_switching_follows_the_schedule_and_links_that_are_down_show_mask_zero() -> None:
    g1 = ((0, 1), (1, 2), (2, 3))
    g2 = ((0, 2), (2, 1), (1, 3))
    cfg = SyncConfig(n_agents=4, switching_edges=(g1, g2), switch_period=0.05, dt=0.01)
    assert cfg.switch_period_steps == 5
    union = {frozenset(e) for e in cfg.edges}
    assert union == {frozenset(e) for e in g1 + g2}
    sim = Simulator(cfg, 1)
    g = sim.graph
    for t, (obs, b) in enumerate(_run(sim, 23)):
        active = {frozenset(e) for e in (g1 if (t // 5) % 2 == 0 else g2)}
        parts = sim.layout.decode(obs)
        for i in range(4):
            for k, j in enumerate(g.neighbors(i)):
                up = frozenset((i, j)) in active
                assert parts["mask"][0, i, k] == float(up), (t, i, j)
                np.testing.assert_array_equal(parts["neighbors"][0, i, k], b[0, j] if up else 0.0 * b[0, j])
    with pytest.raises(ValueError, match="switching_edges\\[1\\]"):
        SyncConfig(n_agents=4, switching_edges=(g1, ((0, 9),)))
    with pytest.raises(ValueError, match="either edges or switching_edges"):
        SyncConfig(n_agents=4, edges=g1, switching_edges=(g1, g2))
    with pytest.raises(ValueError, match="switch_mode"):
        SyncConfig(n_agents=4, switching_edges=(g1, g2), switch_mode="sometimes")


def test_random_switching_draws_per_copy_and_keeps_a_graph_for_a_period() -> None:
    g1, g2, g3 = ((0, 1), (1, 2)), ((0, 2), (1, 2)), ((0, 1), (0, 2))
    cfg = SyncConfig(n_agents=3, switching_edges=(g1, g2, g3), switch_period=0.03, switch_mode="random")
    sim = Simulator(cfg, 4)
    masks = []
    for obs, _ in _run(sim, 60):
        masks.append(sim.layout.decode(obs)["mask"].copy())
    masks = np.array(masks)  # (T, B, N, D)
    for t in range(1, 61):
        if t % 3:
            np.testing.assert_array_equal(masks[t], masks[t - 1])
    seen = {tuple(m.ravel()) for m in masks[:, 0]}
    assert len(seen) == 3  # every graph was drawn at some switch


def test_rotating_reference_is_the_analytic_flow() -> None:
    rate = np.array([0.05, -0.02, 0.1])
    qd0 = so3.axis_angle(np.array([1.0, 1.0, 0.0]), 2.0)
    cfg = SyncConfig(mode="leader_follower", quat_d=qd0, quat_d_rate=rate, max_steps=400)
    sim = Simulator(cfg, 2)
    for t, (obs, _) in enumerate(_run(sim, 300)):
        if t % 50 == 0:
            r = Rotation.from_quat(qd0) * Rotation.from_rotvec(rate * t * cfg.dt)
            assert so3.relative_angle(sim.quat_d[0], r.as_quat()) < 1e-12
            ref = sim.layout.decode(obs)["reference"][0, 0]
            np.testing.assert_allclose(ref, r.inv().apply(np.array(cfg.ref_vectors)), atol=1e-12)
    with pytest.raises(ValueError, match="leader_follower"):
        SyncConfig(quat_d_rate=(0.0, 0.0, 0.1))


def test_disturbance_torques_enter_the_dynamics_but_not_the_effort_term() -> None:
    cfg = SyncConfig(disturbance_torque=(0.01, -0.02, 0.005), disturbance_std=0.003, max_steps=100)
    sim = Simulator(cfg, 2)
    sim.reset(seed=3)
    rng = np.random.default_rng(1)
    for _ in range(20):
        action = rng.uniform(-0.5, 0.5, (2, 10, 3))
        draws = np.stack([copy.deepcopy(r).standard_normal((10, 3)) for r in sim.rngs])
        dist = np.asarray(cfg.disturbance_torque) + cfg.disturbance_std * draws
        torque = cfg.max_torque * action
        counts = oracle_step.substep_counts(sim.omega, torque + dist, *cfg.substep_rule, cfg.substeps)
        q, w = oracle_step.integrate_counts(
            sim.quat, sim.omega, torque + dist, sim.inertia, sim.inertia_inv, cfg.dt, counts
        )
        _, _, _, info = sim.step(action)
        np.testing.assert_allclose(sim.quat, q, rtol=0, atol=1e-12)
        np.testing.assert_allclose(sim.omega, w, rtol=0, atol=1e-12)
        np.testing.assert_allclose(info["reward_effort"], -cfg.dt * cfg.w_effort * (torque**2).sum(-1), rtol=1e-12)


def test_sensor_bias_is_fixed_per_episode_and_renormalised() -> None:
    cfg = SyncConfig(measurement_bias_std=0.05)
    sim = Simulator(cfg, 2)
    first = None
    for obs, b in _run(sim, 5):
        biased = b + sim.bias
        np.testing.assert_allclose(
            sim.layout.decode(obs)["own"], biased / np.linalg.norm(biased, axis=-1, keepdims=True), atol=1e-15
        )
        first = sim.bias.copy() if first is None else first
        np.testing.assert_array_equal(sim.bias, first)
    sim.reset()
    assert not np.array_equal(sim.bias, first)  # a new episode, a new bias
    assert 0.03 < first.std() < 0.07


ALL_OPTIONS = dict(
    n_agents=5,
    graph="ring",
    mode="leader_follower",
    link_delay=2,
    link_jitter=2,
    link_loss=0.2,
    observe_link_age=True,
    measurement_noise_std=0.01,
    measurement_bias_std=0.01,
    disturbance_torque=(0.001, 0.0, 0.0),
    disturbance_std=0.002,
    quat_d_rate=(0.0, 0.0, 0.05),
    max_steps=25,
)


@pytest.mark.filterwarnings("ignore::quatsync_env.graph.NotATreeWarning")
@pytest.mark.parametrize(
    "kw",
    [
        ALL_OPTIONS,
        dict(n_agents=4, switching_edges=(((0, 1), (1, 2), (2, 3)), ((0, 3), (1, 3), (2, 3))), switch_mode="random",
             switch_period=0.02, link_loss=0.1, max_steps=25),
    ],
)  # fmt: skip
def test_batched_copies_equal_single_environments(kw: dict) -> None:
    cfg = SyncConfig(**kw)
    batched = Simulator(cfg, 3)
    singles = [Simulator(cfg, 1) for _ in range(3)]
    ob = batched.reset(seed=20)
    for k, s in enumerate(singles):
        np.testing.assert_array_equal(s.reset(seed=20 + k)[0], ob[k])
    rng = np.random.default_rng(0)
    for _ in range(60):
        a = rng.uniform(-1, 1, (3, cfg.n_agents, 3))
        ob, rb, tb, ib = batched.step(a)
        for k, s in enumerate(singles):
            o, r, tr, i = s.step(a[k : k + 1])
            np.testing.assert_array_equal(o[0], ob[k])
            np.testing.assert_array_equal(r[0], rb[k])
            np.testing.assert_array_equal(s.quat[0], batched.quat[k])
            if tr[0]:
                s.reset()
        done = np.flatnonzero(tb)
        if done.size:
            batched.reset(env_indices=done)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(link_delay=-1), "link_delay"),
        (dict(link_delay=1.5), "link_delay"),
        (dict(link_jitter=True), "link_jitter"),
        (dict(link_loss=1.0), "link_loss"),
        (dict(link_loss=-0.1), "link_loss"),
        (dict(observe_link_age=1), "observe_link_age"),
        (dict(switch_period=0.0), "switch_period"),
        (dict(disturbance_torque=(1.0, 2.0)), "disturbance_torque"),
        (dict(disturbance_torque=(np.nan, 0, 0)), "disturbance_torque"),
        (dict(disturbance_std=-1.0), "disturbance_std"),
        (dict(measurement_bias_std=np.inf), "measurement_bias_std"),
        (dict(directed="yes"), "directed"),
        (dict(link_delay=10**6), "link_delay"),
    ],
)
def test_bad_channel_and_plant_options_are_refused_by_name(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SyncConfig(**kw)


def test_observation_space_bounds_the_link_age() -> None:
    cfg = SyncConfig(link_loss=0.5, observe_link_age=True, max_steps=50)
    sim = Simulator(cfg, 1)
    space = sim.layout.space(cfg)
    for obs, _ in _run(sim, 49):
        for row in obs[0].astype(np.float32):
            assert space.contains(row)


@pytest.mark.filterwarnings("ignore::quatsync_env.graph.NotATreeWarning")
def test_front_ends_pass_their_library_checks_with_every_option() -> None:
    import gymnasium
    from gymnasium.utils.env_checker import check_env
    from pettingzoo.test import parallel_api_test

    import quatsync_env

    kw = {k: v for k, v in ALL_OPTIONS.items() if k != "max_steps"}
    parallel_api_test(quatsync_env.parallel_env(max_steps=30, **kw), num_cycles=40)
    env = gymnasium.make("QuatSync-v0", max_steps=30, **kw)
    check_env(env.unwrapped, skip_render_check=True)


def test_strong_disturbances_stay_finite_or_are_refused_by_name() -> None:
    """The adaptive substeps count the disturbance too: a torque no RK4 step can follow is refused at
    construction (found by the fuzz test: disturbance_std = 1e22 once gave non-finite rewards); a strong one
    that is allowed spins the bodies up to max_rate, where the episode terminates with finite values."""
    with pytest.raises(ValueError, match="disturbance_std = 1e"):
        SyncConfig(disturbance_std=1e22)
    with pytest.raises(ValueError, match="disturbance_torque"):
        SyncConfig(disturbance_torque=(1e20, 0.0, 0.0))
    sim = Simulator(SyncConfig(disturbance_torque=(2.0, -1.0, 0.5), disturbance_std=1.0), 2)
    sim.reset(seed=0)
    for _ in range(200):
        obs, rew, _, info = sim.step(np.ones((2, 10, 3)))
        assert np.isfinite(obs).all() and np.isfinite(rew).all() and np.isfinite(sim.omega).all()
        if sim.terminated.all():
            break
    assert sim.terminated.all() and info["max_omega"].min() > 100.0


def test_channel_memory_is_bounded_per_copy_and_per_simulator():
    """The delay history grows with N x delay: a config needing more than 1 GiB a copy is refused with the
    size, and so are copies that together need more than 4 GiB."""
    from quatsync_env.channel import state_bytes

    with pytest.raises(ValueError, match=r"channel state needs 4.47 GiB per environment copy"):
        SyncConfig(n_agents=1000, graph="path", link_delay=100_000)
    cfg = SyncConfig(n_agents=1000, graph="path", link_delay=20_000)
    assert 0.8 * 2**30 < state_bytes(cfg) < 2**30
    with pytest.raises(ValueError, match=r"n_envs = 5 copies x .* MiB of channel state = 4.4\d GiB"):
        Simulator(cfg, n_envs=5)
    assert state_bytes(SyncConfig()) == 0  # no channel state without delays or losses
    small = SyncConfig(n_agents=3, graph="path", link_delay=4, link_jitter=1)
    ch = Simulator(small, n_envs=2).channel
    held = sum(a.nbytes for a in (ch.hist, ch.received, ch.sent_time, ch.delay, ch.age, ch.lost))
    assert held == 2 * state_bytes(small)
