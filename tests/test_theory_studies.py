"""The studies (e), (f), (g) of ``python -m train.verify_theory`` and the helpers they share."""

from __future__ import annotations

import numpy as np
import pytest

from baselines import Gains
from baselines import theory as th
from quatsync_env import Simulator, SyncConfig, graph, so3
from quatsync_env.scenarios import PAPER_INERTIA, make_scenario, paper_leaderless
from train import verify_theory
from train.theory import common, leader_far, monte_carlo, rings, stability_map

PAPER_LL = Gains.paper("leaderless")
DISTINCT_LL = common.DISTINCT_GAINS["leaderless"]


# ------------------------------------------------------------------------------------------------
# shared helpers
def test_wilson_interval_known_values():
    lo, hi = common.wilson_interval(8, 20)
    assert lo == pytest.approx(0.2188, abs=1e-3) and hi == pytest.approx(0.6134, abs=1e-3)
    assert common.wilson_interval(0, 10)[0] == 0.0 and common.wilson_interval(10, 10)[1] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="n must be positive"):
        common.wilson_interval(0, 0)


def test_desired_set_needs_rest_and_aux_error():
    t = np.arange(5.0)
    sync = np.array([[5, 2, 0.5, 0.4, 0.3], [5, 2, 0.5, 0.4, 0.3]])
    aux = np.array([[9, 3, 0.9, 0.2, 0.1], [9, 3, 0.9, 0.2, 1.5]])  # copy 1: P~ leaves again
    omega = np.array([[1, 0.1, 0.005, 0.001, 0.0], [1, 0.1, 0.005, 0.001, 0.0]])
    out = common.desired_set_times(sync, aux, omega, t)
    np.testing.assert_array_equal(out["sync"], [2.0, 2.0])
    assert out["desired"][0] == 2.0 and np.isinf(out["desired"][1])


def test_equilibrium_indices_are_data():
    cfg = paper_leaderless()
    eq = th.undesired_equilibrium(cfg, DISTINCT_LL, "edge", index=6, eig=1)
    assert (eq.case, eq.index, eq.eig) == ("edge", 6, 1)
    assert th.undesired_equilibrium(cfg, DISTINCT_LL, "desired").index == -1


# ------------------------------------------------------------------------------------------------
# (e) twisted equilibria
def test_the_cycle_of_tree_plus_chord():
    n, edges = rings.GRAPHS["tree+chord"]
    cyc = rings.the_cycle(rings.ring_config(n, edges))
    assert sorted(cyc) == [0, 1, 2, 3, 5]
    # consecutive agents on the cycle are neighbours
    pairs = {frozenset(e) for e in edges}
    assert all(frozenset((cyc[i], cyc[(i + 1) % 5])) in pairs for i in range(5))
    with pytest.raises(ValueError, match="exactly one cycle"):
        rings.the_cycle(paper_leaderless())


@pytest.mark.parametrize("name", ["ring6", "tree+chord"])
def test_twisted_states_are_equilibria_without_unstable_direction(name):
    paper = {r["eig"]: r for r in rings.twisted_linearisation(name, "paper", PAPER_LL)}
    distinct = {r["eig"]: r for r in rings.twisted_linearisation(name, "distinct", DISTINCT_LL)}
    for r in list(paper.values()) + list(distinct.values()):
        assert r["residual"] < 1e-12
    # about the eigenvector of the smallest eigenvalue of W_rho: no eigenvalue with positive real part,
    # only the zero modes of the family (common attitude: 3; paper gains: a free axis in the 2-eigenspace too)
    assert paper[0]["n_positive"] == 0 and paper[0]["n_zero"] == 4 and paper[0]["max_real_nonzero_eig"] < -0.05
    assert distinct[0]["n_positive"] == 0 and distinct[0]["n_zero"] == 3
    # about the eigenvector of the largest eigenvalue the twisted state is unstable
    assert paper[2]["n_positive"] >= 1 and distinct[2]["max_real_eig"] > 0.1


def test_twisted_state_off_an_eigenvector_is_no_equilibrium():
    n, edges = rings.GRAPHS["ring6"]
    cfg = rings.ring_config(n, edges)
    eq = rings.twisted_equilibrium(cfg, DISTINCT_LL, 0)
    axis = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
    bad = np.stack([so3.axis_angle(axis, 2 * np.pi * j / 6) for j in range(6)])
    assert th.equilibrium_residual(cfg, DISTINCT_LL, th.Equilibrium(bad, bad, None, "twisted", "")) > 1e-3
    assert th.equilibrium_residual(cfg, DISTINCT_LL, eq) < 1e-12


def test_classify_twisted_and_synchronised_states():
    n, edges = rings.GRAPHS["ring6"]
    cfg = rings.ring_config(n, edges)
    eq = rings.twisted_equilibrium(cfg, PAPER_LL, 0)
    settled = np.array([30.0, 5.0, 0.5, 0.2])
    assert rings.classify(cfg, eq.quat, settled, 0.0) == ("synchronised", 0)
    stuck = np.full(4, 60.0)
    assert rings.classify(cfg, eq.quat, stuck, 0.0) == ("twisted", 1)
    assert rings.classify(cfg, eq.quat, stuck, 0.5)[0] == "other"  # still moving
    half = eq.quat.copy()
    half[3] = so3.IDENTITY
    assert rings.classify(cfg, half, stuck, 0.0)[0] == "other"


def test_basin_finds_both_outcomes_on_a_ring():
    res = rings.basin("ring6", n_starts=6, horizon=40.0, seed=3)  # this seed: 1 twisted, 5 synchronised
    assert res["n_twisted"] >= 1 and res["n_synchronised"] >= 1 and res["n_other"] == 0
    assert res["windings"] == [1] and res["twisted_edge_angle_deg"] == 60.0
    lo, hi = res["twisted_fraction_ci95_wilson"]
    assert lo <= res["twisted_fraction"] <= hi


# ------------------------------------------------------------------------------------------------
# (f) the sampled, delayed linearisation
def test_sampled_map_without_delay_matches_the_continuous_spectrum():
    cfg = paper_leaderless()
    gains = Gains.paper(cfg.mode)
    ev = np.linalg.eigvals(th.chart_jacobian(cfg, gains, th.undesired_equilibrium(cfg, gains, "desired")))
    ev = ev[np.abs(ev) > 1e-7]  # without the 3 zero modes of the common attitude
    dt = 0.002
    rho = stability_map.spectral_radius(*stability_map.sampled_delay_matrix(cfg, gains, dt, 0))
    # the held-input map approximates exp(J dt) to O(dt^2)
    assert np.log(rho) / dt == pytest.approx(ev.real.max(), rel=0.02)


@pytest.mark.parametrize(("mode", "delay"), [("leaderless", 3), ("leader_follower", 0)])
def test_linear_delayed_map_predicts_the_env(mode, delay):
    """A tiny perturbation through the env + a queue of observations follows A^n z0."""
    dt = 0.02
    cfg = make_scenario(f"paper_{mode}", dt=dt, substeps=2)
    gains = Gains.paper(cfg.mode)
    a, _ = stability_map.sampled_delay_matrix(cfg, gains, dt, delay)
    eq = th.undesired_equilibrium(cfg, gains, "desired")
    n = cfg.n_agents
    rng = np.random.default_rng(0)
    x0 = 1e-5 * rng.normal(size=9 * n)
    x0[6 * n :] = 0.0  # omega = 0
    quat, aux, omega = th.chart_to_state(eq, x0)
    sim = Simulator(cfg)
    sim.reset()
    obs = sim.set_state(quat=quat[None], omega=omega[None])
    ctrl = common.controller(cfg)
    policy = stability_map.DelayedNeighbours(ctrl, cfg, delay)  # the queue, independent of the env's channel
    ctrl.set_aux_quat(aux)
    z = np.concatenate((x0, np.tile(x0[: 3 * n], delay)))  # the buffer starts at the first measurement
    for _ in range(40):
        obs, *_ = sim.step(policy.act_batch(obs))
        z = a @ z
    got = th.state_to_chart(eq, sim.quat[0], ctrl.aux_quat[0], sim.omega[0])
    assert np.abs(got - z[: 9 * n]).max() < 1e-3 * np.abs(z[: 9 * n]).max()


def test_delayed_neighbours_delays_only_neighbour_slots():
    cfg = paper_leaderless()

    class Echo:
        def act_batch(self, obs):
            self.seen = obs.copy()
            return np.zeros(obs.shape[:-1] + (3,))

    echo = Echo()
    pol = stability_map.DelayedNeighbours(echo, cfg, 2)
    lay = pol.nbr
    frames = [np.full((1, 10, 80), float(k)) for k in range(5)]
    for k, f in enumerate(frames):
        pol.act_batch(f)
        assert np.all(echo.seen[..., lay] == max(k - 2, 0)) and np.all(echo.seen[..., : lay.start] == k)


def test_common_rotation_is_factored_out():
    cfg = paper_leaderless()
    a, sym = stability_map.sampled_delay_matrix(cfg, Gains.paper(cfg.mode), 0.01, 2)
    assert sym.shape == (a.shape[0], 3)
    assert np.abs(np.linalg.eigvals(a)).max() == pytest.approx(1.0, abs=1e-9)  # the symmetry alone
    assert stability_map.spectral_radius(a, sym) < 1.0
    with pytest.raises(ValueError, match="delay"):
        stability_map.sampled_delay_matrix(cfg, Gains.paper(cfg.mode), 0.01, -1)


def test_boundary_agreement():
    stable = np.array([[1, 1, 0], [1, 0, 0], [0, 0, 0]], dtype=bool)
    same = stability_map.boundary_agreement(stable, stable)
    assert same["cells_agree"] == 9 and same["max_boundary_gap_steps"] == 0 and same["within_one_step"]
    sim = np.array([[1, 0, 0], [1, 0, 0], [1, 0, 0]], dtype=bool)
    off = stability_map.boundary_agreement(stable, sim)
    assert off["cells_agree"] == 7 and off["max_boundary_gap_steps"] == 1
    far = stability_map.boundary_agreement(stable, np.zeros_like(stable))
    assert not far["within_one_step"]


def test_stability_cells_either_side_of_the_margin():
    ok = stability_map.simulate_cell("leaderless", 0.03, 0, 40.0)
    bad = stability_map.simulate_cell("leaderless", 0.06, 0, 40.0)
    assert ok["converged"] and ok["final_error_deg"] < 0.1 * ok["initial_error_deg"]
    assert not bad["converged"] and bad["fitted_rate_second_half"] > 0


# ------------------------------------------------------------------------------------------------
# (g) far references, distinct gains, the desired set
def test_far_reference_is_slower():
    near, far = leader_far.far_reference((0.0, 120.0), seconds=80.0)
    assert near["error_at_60s_deg"] < 0.1 and far["error_at_60s_deg"] > 1.0
    assert far["time_to_1deg_s"] > near["time_to_1deg_s"] and far["time_to_desired_set_s"] is not None
    assert far["final_max_omega"] < common.OMEGA_TOL


def test_certificate_bounds_every_term_of_the_desired_set():
    cfg = make_scenario("paper_leader_follower")
    gains = Gains.paper("leader_follower")
    cert = monte_carlo.certificate(cfg, gains)
    w = gains.weight_matrices(cfg.ref_vectors)
    s2 = np.sin(np.deg2rad(0.5)) ** 2
    assert cert <= 0.5 * 2 * gains.k_p * np.linalg.eigvalsh(w["gamma"])[0] * s2
    assert cert <= 0.25 * float(np.linalg.eigvalsh(np.asarray(cfg.inertia)).min()) * common.OMEGA_TOL**2


def test_monte_carlo_with_distinct_gains_reaches_the_desired_set():
    recs = monte_carlo.monte_carlo_group(
        "leaderless", 4, tree_seed=2, n_ics=3, seed=5, horizon=150.0, max_rate=0.5, gains=DISTINCT_LL
    )
    for r in recs:
        assert r["synchronised"] and r["desired_set"], r
        assert r["time_to_desired_set_s"] >= r["time_to_1deg_s"]
        assert r["final_max_aux_error_deg"] < 1.0 and r["final_max_omega"] < common.OMEGA_TOL


# the 9-agent tree of (g) on which the distinct-gains leader-follower runs miss the desired set at dt = 0.01 s
G_TREE = dict(n_agents=9, tree_seed=95870915)


def _g_tree_config(dt: float = 0.01):
    """The configuration :func:`monte_carlo.monte_carlo_group` builds for that tree."""
    edges = graph.random_tree_edges(G_TREE["n_agents"], G_TREE["tree_seed"])
    return SyncConfig(n_agents=9, mode="leader_follower", edges=edges, inertia=PAPER_INERTIA, dt=dt)


def test_the_g_tree_sampled_loop_is_unstable_at_dt_001_and_stable_at_0002():
    gains = common.DISTINCT_GAINS["leader_follower"]
    cfg = _g_tree_config()
    assert cfg.quat_d is None  # the linearisation at Q_d = identity
    fine, coarse = (stability_map.sampled_loop_radius(cfg, gains, dt) for dt in (0.002, 0.01))
    assert coarse == pytest.approx(1.0000055, abs=5e-7) and coarse > 1.0
    assert fine == pytest.approx(0.9998862, abs=5e-7)
    # the radius depends on where the loop synchronises (anisotropic inertia): at a run's own Q_d
    qd = np.array([0.0, 0.0, np.sin(0.6), np.cos(0.6)])
    moved = stability_map.sampled_loop_radius(cfg, gains, 0.01, qd)
    assert moved == stability_map.sampled_loop_radius(cfg.replace(quat_d=qd), gains, 0.01)
    assert abs(moved - coarse) > 1e-6
    # leaderless: the same on the common attitude (identity by default)
    ll = cfg.replace(mode="leaderless")
    at_id = stability_map.sampled_loop_radius(ll, common.DISTINCT_GAINS["leaderless"], 0.01)
    assert at_id == stability_map.sampled_loop_radius(ll, common.DISTINCT_GAINS["leaderless"], 0.01, so3.IDENTITY)
    assert at_id < 1.0


def test_monte_carlo_reports_the_sampled_loop_and_reruns_failed_groups():
    gains = {m: common.DISTINCT_GAINS[m] for m in common.MODES}
    quiet = lambda s: None  # noqa: E731
    # 4 s is too short to settle: every group misses the desired set and runs again at dt = 0.005 s
    mc = monte_carlo.monte_carlo(2, 2, 4.0, 0.5, seed=3, sizes=(3,), log=quiet, gains=gains, rerun_dt=0.005)
    assert mc["summary"]["dt_s"] == 0.01
    assert len(mc["reruns"]) == 2 and {r["mode"] for r in mc["reruns"]} == set(common.MODES)
    for rec in mc["records"]:
        assert rec["dt_s"] == 0.01 and 0.9 < rec["sampled_loop_spectral_radius"] < 1.0
    for r in mc["reruns"]:
        assert r["before"]["dt_s"] == 0.01 and r["after"]["dt_s"] == 0.005 and r["after"]["n"] == 2
        assert all(x["dt_s"] == 0.005 for x in r["records_after"])
        # the same tree and initial conditions at the finer period: the same initial errors
        before = [x for x in mc["records"] if x["mode"] == r["mode"]]
        assert [x["initial_max_edge_angle_deg"] for x in r["records_after"]] == [
            x["initial_max_edge_angle_deg"] for x in before
        ]
        lo, hi = r["after"]["sampled_loop_spectral_radius_range"]
        assert lo <= hi < 1.0
    lf = mc["summary"]["modes"]["leader_follower"]
    assert lf["desired_set_if_sampled_loop_stable"] == [0, 2] and lf["desired_set_if_sampled_loop_unstable"] == [0, 0]
    # without rerun_dt nothing runs again
    assert monte_carlo.monte_carlo(1, 1, 2.0, 0.5, seed=3, sizes=(3,), log=quiet, modes=("leaderless",))["reruns"] == []


def test_cli_runs_the_new_studies(tmp_path):
    res = verify_theory.main(["--quick", "--only", "f", "--out", str(tmp_path), "--no-plots"])
    agree = res["f"]["modes"]["leaderless"]["agreement"]
    assert agree["within_one_step"], agree
    with pytest.raises(ValueError, match="--only"):
        verify_theory.main(["--only", "h", "--out", str(tmp_path)])


def test_sampled_margin_shrinks_with_the_maximum_degree():
    dts = [0.01, 0.02, 0.03, 0.05, 0.06]
    largest = {}
    for name, edges in stability_map.DEGREE_TREES.items():
        rho = stability_map.predicted_map("leaderless", dts, [0], edges)[:, 0]
        largest[name] = max(dt for dt, r in zip(dts, rho, strict=True) if r < 1.0)
    assert largest == {"path": 0.05, "paper tree": 0.03, "hub": 0.02, "star": 0.01}
    star = stability_map.DEGREE_TREES["star"]
    assert not stability_map.simulate_cell("leaderless", 0.02, 0, 40.0, edges=star)["converged"]
    assert stability_map.simulate_cell("leaderless", 0.02, 0, 40.0, edges=graph.path_edges(10))["converged"]


def test_env_link_delay_equals_the_queue_of_observations():
    cfg = make_scenario("paper_leaderless")
    queued = stability_map.DelayedNeighbours(common.controller(cfg), cfg, 4)
    cfg_d, ctrl = stability_map.delayed_loop(cfg, 4)
    assert cfg_d.link_delay == 4
    plain = common.controller(cfg)
    s1, s2, s3 = Simulator(cfg), Simulator(cfg_d), Simulator(cfg)
    o1, o2, o3 = s1.reset(), s2.reset(), s3.reset()
    for _ in range(200):
        o1, *_ = s1.step(queued.act_batch(o1))
        o2, *_ = s2.step(ctrl.act_batch(o2))
        o3, *_ = s3.step(plain.act_batch(o3))
    np.testing.assert_array_equal(s1.quat, s2.quat)
    assert np.abs(s1.quat - s3.quat).max() > 1e-4  # the delay changes the trajectory


def test_paper_start_with_delay_reports_the_marks():
    no_delay, late = stability_map.paper_start(delays=(0, 8), seconds=30.0)
    assert list(no_delay["error_at_deg"]) == ["30s"]
    assert no_delay["error_at_deg"]["30s"] < 0.02  # the paper's reproduction: 0.0086 deg at 30 s
    assert late["error_at_deg"]["30s"] > 1.0  # 8 periods at dt = 0.01 s: outside the map's stable region
    r = no_delay
    assert r["max_last_10s_deg"] >= r["error_at_deg"]["30s"]
