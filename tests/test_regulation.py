"""baselines.regulation: every body turns to R = I from its own measurements, with no neighbour's."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from baselines.regulation import IndependentRegulationController
from quatsync_env import SyncConfig
from quatsync_env.core import Simulator
from train import common
from train import evaluate as ev


def test_it_synchronises_without_reading_a_neighbour():
    config = common.make_config("default", ["max_steps=600"])
    res = ev.rollout(IndependentRegulationController(config, n_envs=8), config, 8, seed=123)
    assert res["success_0.1deg"].mean() == 1.0 and np.median(res["time_to_1deg_s"]) < 2.0

    # the neighbour slots do not enter: scrambled, the action is the same
    sim = Simulator(config, n_envs=2)
    obs = sim.reset(seed=4).copy()
    nxt, *_ = sim.step(np.zeros((2, config.n_agents, 3)))
    law = IndependentRegulationController(config, n_envs=2)
    law.act_batch(obs)
    u = law.act_batch(nxt)
    scrambled = nxt.copy()
    scrambled[..., law.layout.neighbors] = np.random.default_rng(0).uniform(
        -1, 1, scrambled[..., law.layout.neighbors].shape
    )
    law.reset()
    law.act_batch(obs)
    np.testing.assert_array_equal(law.act_batch(scrambled), u)
    assert np.all(np.abs(u) <= 1.0) and np.abs(u).max() > 0.01


def test_the_torque_turns_a_body_back_to_the_inertial_frame():
    """At rest at R = I the torque is zero; a small rotation theta about x, at rest, gives a torque along -x
    (``-k_q (sum_l (I - a_l a_l^T)) theta``), and a rate gives its damping ``-k_w J omega``."""
    config = SyncConfig(n_agents=1, edges=(), ref_vectors=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)))
    law = IndependentRegulationController(config, k_q=2.0, k_w=5.0)
    a = np.array(config.ref_vectors)
    theta = np.array([1e-3, 0.0, 0.0])
    b = Rotation.from_rotvec(theta).inv().apply(a)  # b = R^T a
    row = np.zeros((1, 1, law.obs_dim))
    row[..., law.layout.own] = b.reshape(-1)
    law.act_batch(row)  # first period: no rate
    tau = law.last_torque[0, 0]
    m_a = 2 * np.eye(3) - a.T @ a
    np.testing.assert_allclose(tau, -2.0 * m_a @ theta, rtol=1e-5, atol=1e-12)
    law.reset()
    ident = np.zeros_like(row)
    ident[..., law.layout.own] = a.reshape(-1)
    law.act_batch(ident)
    assert np.all(law.act_batch(ident) == 0.0)
    # a rate omega about z over one period: b(t + dt) = exp(-dt omega)^x b(t)
    omega = np.array([0.0, 0.0, 0.2])
    turned = np.zeros_like(row)
    turned[..., law.layout.own] = Rotation.from_rotvec(omega * config.dt).inv().apply(a).reshape(-1)
    law.act_batch(turned)
    J = np.asarray(config.inertia)[0]
    np.testing.assert_allclose(
        law.last_torque[0, 0][2], -5.0 * (J @ omega)[2] - 2.0 * (m_a @ omega * config.dt)[2], rtol=2e-2
    )


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="leader-follower"):
        IndependentRegulationController(SyncConfig(mode="leader_follower"))
    with pytest.raises(ValueError, match="k_q must be"):
        IndependentRegulationController(SyncConfig(), k_q=0.0)
    with pytest.raises(ValueError, match="k_w must be"):
        IndependentRegulationController(SyncConfig(), k_w=float("nan"))
    with pytest.raises(ValueError, match="c must be 2 positive"):
        IndependentRegulationController(SyncConfig(), c=np.array([1.0, -1.0]))


def test_the_comparison_script_tunes_per_scenario_and_keeps_its_results(tmp_path, capsys):
    """scripts/independent_regulation.py: a grid per scenario on training episodes, the regulator and the tuned
    slew law on held-out ones, one table printed and the results file written once (never overwritten)."""
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "independent_regulation.py"
    spec = importlib.util.spec_from_file_location("independent_regulation", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "reg.json"
    argv = ["--episodes", "2", "--tune-episodes", "1", "--scenarios", "default", "--out", str(out)]
    mod.main(argv)
    data = json.loads(out.read_text())
    (row,) = data["rows"]
    assert row["scenario"] == "default" and len(row["grid"]) == len(mod.K_Q) * len(mod.K_W)
    assert row["gains"]["k_q"] in mod.K_Q and row["regulation"]["success_1deg"] == 1.0
    assert data["provenance"]["command"] and data["eval_seed"] == ev.EVAL_SEED
    assert "| default |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        mod.main(argv)  # the results file exists: refused, not overwritten
    assert json.loads(out.read_text()) == data


def test_the_regulator_is_a_law_of_the_comparisons_in_leaderless_mode_only():
    from baselines import tuned
    from train import compare

    cfg = SyncConfig(n_agents=3, max_steps=20)
    lf = SyncConfig(n_agents=3, max_steps=20, mode="leader_follower")
    assert tuned.applies("regulation", cfg) and not tuned.applies("regulation", lf)
    assert tuned.default_params("regulation", cfg) == tuned.REGULATION_DEFAULTS
    with pytest.raises(ValueError, match="needs a leaderless config"):
        tuned.default_params("regulation", lf)
    law = tuned.make_law("regulation", cfg, {"k_q": 3.0}, n_envs=2)
    assert isinstance(law, IndependentRegulationController) and (law.k_q, law.k_w) == (3.0, 40.0)
    args = compare.Args(episodes=2, plots=False)
    assert compare.REGULATION + " (untuned)" in compare._analytic_policies(cfg, 2, args)
    assert not any(k.startswith(compare.REGULATION) for k in compare._analytic_policies(lf, 2, args))
    off = compare.Args(episodes=2, plots=False, include_regulation=False)
    assert not any(k.startswith(compare.REGULATION) for k in compare._analytic_policies(cfg, 2, off))
    assert tuned.LAWS["regulation"].label == compare.REGULATION


def test_the_rate_estimate_can_be_low_passed():
    """``filter_time > 0``: the differentiated rate passes a first-order low-pass, ``a = dt / (T + dt)``."""
    config = SyncConfig(n_agents=1, edges=(), ref_vectors=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)))
    a = np.array(config.ref_vectors)
    omega = np.array([0.0, 0.0, 0.2])
    rows = np.zeros((2, 1, 1, IndependentRegulationController(config).obs_dim))
    law = IndependentRegulationController(config, filter_time=0.05)
    rows[0][..., law.layout.own] = a.reshape(-1)
    rows[1][..., law.layout.own] = Rotation.from_rotvec(omega * config.dt).inv().apply(a).reshape(-1)
    raw = IndependentRegulationController(config)
    for r in rows:
        law.act_batch(r)
        raw.act_batch(r)
    alpha = config.dt / (0.05 + config.dt)
    np.testing.assert_allclose(law.omega_hat[0, 0], alpha * raw.omega_hat[0, 0], rtol=1e-12)
    np.testing.assert_allclose(raw.omega_hat[0, 0], omega, rtol=1e-3, atol=1e-6)
    with pytest.raises(ValueError, match="filter_time must be"):
        IndependentRegulationController(config, filter_time=-1.0)
