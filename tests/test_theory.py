"""The paper's theory, checked numerically: Lyapunov functions, almost-global convergence, undesired
equilibria, the sampled-data margin; and the two scripts' command lines."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from baselines import Gains
from baselines import theory as th
from quatsync_env import so3
from quatsync_env.rewards import edge_terms
from quatsync_env.scenarios import paper_leader_follower, paper_leaderless
from train import reproduce_paper, verify_theory

DISTINCT = verify_theory.DISTINCT_GAINS


@pytest.mark.parametrize("mode", ["leaderless", "leader_follower"])
def test_lyapunov_rate_equals_minus_kp_psi_squared(mode):
    r = verify_theory.lyapunov_identity(mode, n_states=10, seed=4)
    assert r["max_abs_rate"] > 0.1  # the states are far from equilibrium
    assert r["max_rel_error"] < 1e-6, r


def test_lyapunov_terms_are_sign_invariant_and_match_measurement_form():
    cfg = paper_leader_follower()
    gains = Gains.paper("leader_follower")
    rng = np.random.default_rng(0)
    quat, aux = so3.random_quat(rng, (5, 10)), so3.random_quat(rng, (5, 10))
    omega, qd = rng.normal(size=(5, 10, 3)), so3.random_quat(rng, 5)
    t1 = th.lyapunov_terms(cfg, gains, quat, aux, omega, qd)
    t2 = th.lyapunov_terms(cfg, gains, -quat, -aux, omega, -qd)
    for k in t1:
        np.testing.assert_allclose(t1[k], t2[k], rtol=1e-12)
    # sum_l c_l |b_i - b_j|^2 = 4 q~^T W q~: the edge terms are k_Q / 2 times the measurement sums
    b = np.einsum("...ij,lj->...li", np.swapaxes(so3.rotation_matrix(quat), -1, -2), cfg.ref_vectors)
    g = cfg.graph_obj
    meas = edge_terms(b, g.src, g.dst, np.array(gains.c_rho)).sum(axis=-1)
    np.testing.assert_allclose(t1["edges"], 0.5 * gains.k_q * meas, rtol=1e-10)


def test_leader_follower_terms_name_a_missing_k_1_or_quat_d():
    cfg = paper_leader_follower()
    quat = so3.random_quat(np.random.default_rng(0), 10)
    with pytest.raises(ValueError, match="k_1"):
        th.lyapunov_terms(cfg, Gains.paper("leaderless"), quat, quat, np.zeros((10, 3)), so3.IDENTITY)
    gains = Gains.paper("leader_follower")
    eq = dataclasses.replace(th.undesired_equilibrium(cfg, gains, "desired"), quat_d=None)
    with pytest.raises(ValueError, match="quat_d"):
        th.paper_jacobian(cfg, gains, eq)


@pytest.mark.parametrize("mode", ["leaderless", "leader_follower"])
def test_lyapunov_non_increasing_along_sampled_trajectories(mode):
    coarse = verify_theory.lyapunov_trajectory(mode, dt=0.02, seconds=10.0)
    fine = verify_theory.lyapunov_trajectory(mode, dt=0.01, seconds=10.0)
    # non-increasing up to a discretisation error that shrinks with dt
    assert fine["max_step_increase_rel_V0"] < 1e-5
    assert fine["max_step_increase"] < max(coarse["max_step_increase"], 0.0) + 1e-12
    assert fine["V_end"] < 0.1 * fine["V0"]
    # the finite-difference rate matches -k_P |psi|^2 to O(dt)
    assert fine["fd_rate_mismatch_rel"] < 0.1
    assert fine["fd_rate_mismatch_rel"] < 0.7 * coarse["fd_rate_mismatch_rel"]


@pytest.mark.slow
def test_monte_carlo_small_all_synchronise():
    mc = verify_theory.monte_carlo(
        n_per_mode=8, group_size=4, horizon=300.0, max_rate=0.5, seed=1, log=lambda s: None, sizes=(10, 5)
    )
    recs = mc["records"]
    assert len(recs) == 16 and {r["mode"] for r in recs} == {"leaderless", "leader_follower"}
    assert {r["n_agents"] for r in recs} == {10, 5}
    # uniform attitudes: far from synchronised at the start
    assert np.median([r["initial_max_edge_angle_deg"] for r in recs]) > 60.0
    for r in recs:
        assert r["synchronised"], r
        assert r["final_max_edge_angle_deg"] < 1.0 and r.get("final_leader_angle_deg", 0.0) < 1.0
        assert 0.0 < r["time_to_1deg_s"] <= 300.0
        assert r["saturation_count"] == 0
    assert mc["summary"]["modes"]["leader_follower"]["fraction"] == 1.0


def test_chart_round_trip():
    cfg = paper_leaderless()
    eq = th.undesired_equilibrium(cfg, DISTINCT["leaderless"], "edge", index=3, eig=1)
    x = np.random.default_rng(1).normal(scale=0.3, size=9 * cfg.n_agents)
    np.testing.assert_allclose(th.state_to_chart(eq, *th.chart_to_state(eq, x)), x, atol=1e-12)


@pytest.mark.parametrize("mode", ["leaderless", "leader_follower"])
def test_desired_equilibrium_has_no_unstable_direction(mode):
    cfg = paper_leader_follower() if mode == "leader_follower" else paper_leaderless()
    r = verify_theory.analyse_equilibrium(cfg, DISTINCT[mode], "desired", 0, 0)
    assert r["max_real_eig"] < 1e-6
    assert r["n_zero"] == (3 if mode == "leaderless" else 0)  # leaderless: the free common attitude


@pytest.mark.parametrize(
    ("mode", "case", "index", "eig"),
    [("leaderless", "edge", 4, 2), ("leaderless", "aux", 3, 0), ("leader_follower", "leader", 0, 1)],
)
def test_undesired_equilibria_are_unstable(mode, case, index, eig):
    cfg = paper_leader_follower() if mode == "leader_follower" else paper_leaderless()
    r = verify_theory.analyse_equilibrium(cfg, DISTINCT[mode], case, index, eig)
    assert r["residual"] < 1e-12  # it is an equilibrium
    assert r["max_real_eig"] > 0.05 and abs(r["max_real_eig_imag"]) < 1e-9  # a real positive eigenvalue
    assert r["spectra_match"] < 1e-6  # the paper's analytic Jacobian has the same spectrum
    assert r["n_zero"] == (3 if mode == "leaderless" else 0)


def test_perturbation_leaves_an_undesired_equilibrium():
    cfg = paper_leaderless()
    gains = DISTINCT["leaderless"]
    r = verify_theory.analyse_equilibrium(cfg, gains, "aux", 2, 1)
    pr = verify_theory.perturbation_run(cfg, gains, r, eps=1e-6, settle=15.0)
    assert pr["case_angle_start_deg"] > 179.99
    assert abs(pr["fitted_growth_rate"] - r["max_real_eig"]) < 0.05 * r["max_real_eig"]
    assert pr["time_to_depart_10deg_s"] is not None
    assert pr["case_angle_end_deg"] < 5.0 and pr["V_end"] < 0.01 * pr["V_star"]


def test_sampled_data_margin():
    ok, bad = verify_theory.dt_sweep("leaderless", [0.01, 0.05], seconds=40.0)
    assert ok["converging"] and ok["angle_at_30s_deg"] < 0.02
    assert not bad["converging"] and bad["angle_at_30s_deg"] > 5.0


def test_scripts_write_run_folders(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        reproduce_paper.main(["--help"])
    assert e.value.code == 0
    s = reproduce_paper.main(["--duration", "3", "--out", str(tmp_path)])
    s2 = reproduce_paper.main(["--duration", "3", "--out", str(tmp_path), "--no-plots", "--frontend", "parallel_env"])
    dirs = sorted(p for p in tmp_path.iterdir() if p.name.startswith("reproduce_paper__"))
    assert len(dirs) == 2  # a second run never reuses the first folder
    assert (dirs[0] / "fig2_leaderless.png").stat().st_size > 10_000
    assert (dirs[0] / "fig3_leader_follower.png").stat().st_size > 10_000
    saved = json.loads((dirs[0] / "summary.json").read_text())
    assert saved["choices_not_in_paper"]["quat_d"] == "identity"
    assert saved["leaderless"]["saturation_count"] == 0
    assert abs(s["leaderless"]["final_max_edge_angle_deg"] - s2["leaderless"]["final_max_edge_angle_deg"]) < 1e-3
    res = verify_theory.main(["--quick", "--only", "d", "--out", str(tmp_path), "--no-plots"])
    assert res["d"]["margin"]["leaderless"] == {"largest_converging_dt": 0.01, "smallest_failing_dt": 0.05}
    assert "results written to" in capsys.readouterr().out
    with pytest.raises(ValueError, match="--only"):
        verify_theory.main(["--only", "x", "--out", str(tmp_path)])
