"""The slew law for saturated actuators (baselines/saturated.py), the plant limit (baselines/plant_limit.py),
the laws by name with their tuned gains (baselines/tuned.py) and the gain search (train/tune_gains.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from baselines import plant_limit, tuned
from baselines.saturated import SaturatedSlewController, relative_rotvec
from quatsync_env import SyncConfig
from quatsync_env.scenarios import default_training, make_scenario
from train import evaluate as ev


def _body_vectors(rot: Rotation, a: np.ndarray) -> np.ndarray:
    """b_l = R^T a_l for each rotation (body to inertial): (K, m, 3)."""
    return np.stack([rot.inv().apply(np.array(v)) for v in a], axis=1)


def test_relative_rotvec_is_the_rotation_between_the_frames():
    a = np.array([[1.0, 0.0, 0.0], [0.0, 0.6, 0.8]])
    ri, rj = Rotation.random(200, random_state=1), Rotation.random(200, random_state=2)
    got = relative_rotvec(_body_vectors(ri, a), _body_vectors(rj, a))
    want = (ri.inv() * rj).as_rotvec()  # C_ij = R_i^T R_j, the rotation taking body i to body j
    np.testing.assert_allclose(got, want, atol=1e-12)
    # near pi and at identity
    r = Rotation.from_rotvec([[math.pi - 1e-7, 0.0, 0.0], [0.0, 0.0, 0.0]])
    got = relative_rotvec(_body_vectors(Rotation.identity(2), a), _body_vectors(r, a))
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), [math.pi - 1e-7, 0.0], atol=1e-7)


def test_slew_law_estimates_the_rate_exactly_for_a_constant_rate():
    cfg = default_training(n_agents=3, edges=[(0, 1), (1, 2)], inertia=np.eye(3) * 0.02)
    law = SaturatedSlewController(cfg)
    w = np.array([0.3, -0.2, 0.5])
    r0 = Rotation.random(3, random_state=0)
    a = np.array(cfg.ref_vectors)
    for k in range(3):
        rk = r0 * Rotation.from_rotvec(np.tile(w * cfg.dt * k, (3, 1)))
        parts = {
            "own": _body_vectors(rk, a)[None],
            "neighbors": np.zeros((1, 3, cfg.graph_obj.max_degree, 2, 3)),
            "mask": np.zeros((1, 3, cfg.graph_obj.max_degree)),
            "leader_flag": np.zeros((1, 3)),
            "reference": np.zeros((1, 3, 2, 3)),
        }
        law._torque(parts, slice(None))
        want = np.zeros((3, 3)) if k == 0 else np.tile(w, (3, 1))
        np.testing.assert_allclose(law.omega_hat[0], want, atol=1e-10)


def test_slew_law_keeps_the_torque_direction_when_it_saturates_and_refuses_bad_gains():
    cfg = default_training()
    law = SaturatedSlewController(cfg, k_e=50.0, a_c=300.0, k_w=90.0, n_envs=2)
    from quatsync_env.core import Simulator

    sim = Simulator(cfg, 2)
    obs = sim.reset(seed=3)
    law.act_batch(obs)
    act = law.act_batch(obs)
    assert np.abs(act).max() <= 1.0
    torque = law.last_torque
    assert np.abs(torque).max() <= cfg.max_torque * (1 + 1e-12)  # scaled as a vector, never clipped per axis
    assert law.saturation_count == 0
    for bad in (dict(k_e=0.0), dict(a_c=-1.0), dict(k_w=math.nan), dict(filter_time=-0.1), dict(k_d=True)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            SaturatedSlewController(cfg, **bad)


def test_slew_law_synchronises_the_default_scenario_in_leader_follower_mode_too():
    for cfg in (default_training(max_steps=1500), default_training(max_steps=2500, mode="leader_follower")):
        law = tuned.make_law("slew", cfg, {"k_e": 15.0, "a_c": 5.0, "k_w": 40.0}, n_envs=4)
        res = ev.rollout(law, cfg, 4, seed=ev.EVAL_SEED)
        assert res["success_0.1deg"].mean() == 1.0, cfg.mode


# ----------------------------------------------------------------------------------------------
# the plant limit


def test_limit_of_two_bodies_at_rest_is_the_double_integrator_time():
    """Two spheres at rest, 180 deg apart, no gyroscopic term: each accelerates at A = |tau|/J, the relative
    angle at 2A; the bound is the rest-to-rest time 2 sqrt((pi - L theta) / (2 A)) (end rates ~ 0)."""
    j = 0.02
    cfg = SyncConfig(n_agents=2, graph="path", inertia=np.eye(3) * j, max_steps=1000, max_torque=0.01)
    a, g = plant_limit.acceleration_constants(cfg)
    np.testing.assert_allclose(a, math.sqrt(3) * 0.01 / j)
    np.testing.assert_allclose(g, 0.0)
    q = np.array([[[0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0]]])
    t = plant_limit.time_bound(cfg, q, np.zeros((1, 2, 3)), threshold_deg=1.0)[0]
    theta = math.radians(1.0)
    gap, acc = math.pi - theta, 2 * a[0]
    # with end rates theta/s allowed, a little faster than rest to rest, never slower
    assert 2 * math.sqrt(gap / acc) - 2 * theta / acc <= t <= 2 * math.sqrt(gap / acc) + 1e-6


def test_limit_grows_with_inertia_and_shrinks_with_torque_and_is_zero_in_the_set():
    cfg = default_training(max_steps=500)
    from quatsync_env.core import Simulator

    sim = Simulator(cfg, 3)
    sim.reset(seed=ev.EVAL_SEED)
    t0 = plant_limit.time_bound(cfg, sim.quat, sim.omega)
    t_heavy = plant_limit.time_bound(cfg.replace(inertia=4 * np.asarray(cfg.inertia)), sim.quat, sim.omega)
    t_strong = plant_limit.time_bound(cfg.replace(max_torque=4.0), sim.quat, sim.omega)
    assert np.all(t_heavy > t0) and np.all(t_strong < t0)
    np.testing.assert_allclose(t_heavy, 2 * t0, rtol=0.05)  # rate-limited: sqrt(4) from rest
    at_rest = np.tile([0.0, 0.0, 0.0, 1.0], (1, 10, 1))
    assert plant_limit.time_bound(cfg, at_rest, np.zeros((1, 10, 3)))[0] == 0.0
    with pytest.raises(ValueError, match="quat must be"):
        plant_limit.time_bound(cfg, sim.quat[:, :3], sim.omega)


def test_disturbance_adds_to_the_torque_box():
    cfg = make_scenario("disturbed_weak_actuators")
    box = plant_limit.torque_bounds(cfg)
    np.testing.assert_allclose(box, 0.02 + np.abs([0.002, -0.001, 0.0015]) + 6 * 0.001)


# ----------------------------------------------------------------------------------------------
# laws by name, tuned gains, the search


def test_laws_by_name_default_to_the_untuned_gains():
    cfg = default_training()
    paper = tuned.make_law("paper", cfg)
    assert paper.gains.k_q == 0.04 and paper.gains.k_p == 0.1
    diff = tuned.make_law("diff_lp", cfg, {"k_q": 2.0})
    assert diff.gains.k_q == 2.0 and diff.k_w == 0.03 and diff.filter_time == 0.05
    lf = default_training(mode="leader_follower")
    assert tuned.law_keys("slew", lf)[-1] == "k_d" and tuned.law_keys("paper", lf)[-1] == "k_1"
    assert tuned.config_for("rate_ref", cfg).include_angular_velocity
    with pytest.raises(ValueError, match="takes"):
        tuned.make_law("paper", cfg, {"k_w": 1.0})
    with pytest.raises(ValueError, match="unknown law"):
        tuned.make_law("pid", cfg)


def test_every_tuned_entry_names_its_budget_command_and_beats_its_untuned_start():
    data = json.loads(tuned.TUNED_FILE.read_text())
    assert data["scenarios"], "no tuned gains recorded"
    for scen, laws in data["scenarios"].items():
        cfg = make_scenario(scen)
        for law, e in laws.items():
            assert set(e["params"]) <= set(tuned.law_keys(law, cfg)), (scen, law)
            assert e["command"].startswith("python -m train.tune_gains") and e["budget"]["trials"] >= 1
            assert e["budget"]["seed"] + e["budget"]["episodes"] <= ev.TRAIN_SEED_LIMIT  # never held-out seeds
            assert e["search"]["objective"] <= e["untuned"]["objective"] + 1e-9, (scen, law)
            tuned.make_law(law, cfg, e["params"])  # builds


def test_tune_gains_writes_a_record_that_reproduces(tmp_path):
    from train import tune_gains

    out = tmp_path / "tuned.json"
    argv = ["--scenarios", "default", "--laws", "diff_raw", "--trials", "3", "--episodes", "2", "--out", str(out)]
    tune_gains.main(argv)
    first = json.loads(out.read_text())["scenarios"]["default"]["diff_raw"]
    assert first["untuned"]["params"] == {"k_q": 0.04, "k_w": 0.03}
    assert first["budget"] == {"trials": 3, "episodes": 2, "seed": tune_gains.TUNE_SEED, "sampler": "TPE(seed=0)"}
    tune_gains.main(argv)  # same seeds, same sampler: same gains
    again = json.loads(out.read_text())["scenarios"]["default"]["diff_raw"]
    assert again["params"] == first["params"] and again["search"] == first["search"]
    with pytest.raises(SystemExit):
        tune_gains.main(["--laws", "pid"])
    with pytest.raises(SystemExit):
        tune_gains.main(["--seed", str(ev.TRAIN_SEED_LIMIT)])
