"""train.compare: the normalised score, the metrics, identical initial conditions across policies."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from baselines import RateFeedbackController, VelocityFreeController, ZeroTorquePolicy
from quatsync_env.scenarios import default_training, paper_leader_follower
from train import compare


def _cfg(**kw):
    return default_training(n_agents=4, max_steps=60, **kw)


def _quiet(factory):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return factory()


def test_score_is_exactly_one_for_baseline_and_zero_for_zero_torque():
    cfg = _cfg()
    res = {
        compare.BASELINE: compare.rollout(_quiet(lambda: VelocityFreeController(cfg, n_envs=3)), cfg, 3, seed=8),
        compare.ZERO: compare.rollout(ZeroTorquePolicy(cfg, n_envs=3), cfg, 3, seed=8),
    }
    rows = {r["policy"]: r for r in compare.summarize(res)}
    assert rows[compare.BASELINE]["score"] == 1.0
    assert rows[compare.ZERO]["score"] == 0.0
    assert rows[compare.ZERO]["effort"] == 0.0 and rows[compare.ZERO]["saturation"] == 0.0
    # a policy halfway between in return scores 0.5
    half = {k: v.copy() for k, v in res[compare.BASELINE].items()}
    half["return"] = 0.5 * (res[compare.BASELINE]["return"] + res[compare.ZERO]["return"])
    rows = {r["policy"]: r for r in compare.summarize({**res, "half": half})}
    assert rows["half"]["score"] == pytest.approx(0.5, abs=1e-12)
    with pytest.raises(ValueError, match="baseline"):
        compare.summarize({compare.ZERO: res[compare.ZERO]})


def test_rollout_metrics_against_a_manual_loop():
    cfg = _cfg(max_torque=0.5)

    class Const:
        def reset(self):
            pass

        def act_batch(self, obs):
            a = np.zeros(obs.shape[:2] + (3,))
            a[..., 0] = 2.0  # saturates (clipped by the simulator)
            a[..., 1] = 0.5
            return a

    out = compare.rollout(Const(), cfg, 2, seed=3)
    # effort: (1/N) sum_i int |tau|^2 dt with tau = 0.5 * clip(a) = (0.5, 0.25, 0)
    assert out["effort"] == pytest.approx(np.full(2, cfg.horizon * cfg.dt * (0.25 + 0.0625)))
    assert out["saturation"] == pytest.approx(np.full(2, 1.0 / 3.0))
    from quatsync_env.core import Simulator

    sim = Simulator(cfg, n_envs=2)
    obs = sim.reset(seed=3)
    ret = np.zeros(2)
    for _ in range(cfg.horizon):
        obs, r, _, info = sim.step(Const().act_batch(obs))
        ret += r.mean(axis=-1)
    np.testing.assert_allclose(out["return"], ret)
    np.testing.assert_allclose(out["final_max_edge_deg"], info["max_edge_angle_deg"])


def test_settling_time():
    t = np.array([0.1, 0.2, 0.3, 0.4])
    series = np.array(
        [
            [5.0, 0.5, 2.0, 0.5],  # last above at index 2 -> settles at t[3]
            [0.5, 0.5, 0.5, 0.5],  # never above -> t[0]
            [0.5, 0.5, 0.5, 3.0],  # above at the end -> never
        ]
    )
    np.testing.assert_array_equal(compare.settling_time(series, t, 1.0), [0.4, 0.1, np.inf])


def test_rate_reference_sees_the_same_initial_conditions():
    cfg = paper_leader_follower(n_agents=4, max_steps=3, init_quat=None, init_omega=None, quat_d=None)
    rate_cfg = cfg.replace(include_angular_velocity=True)
    from quatsync_env.core import Simulator

    a, b = Simulator(cfg, 3), Simulator(rate_cfg, 3)
    a.reset(seed=21)
    b.reset(seed=21)
    np.testing.assert_array_equal(a.quat, b.quat)
    np.testing.assert_array_equal(a.omega, b.omega)
    np.testing.assert_array_equal(a.quat_d, b.quat_d)
    out = compare.rollout(_quiet(lambda: RateFeedbackController(rate_cfg, n_envs=3)), rate_cfg, 3, seed=21)
    assert "final_max_angle_to_ref_deg" in out and out["max_edge_deg"].shape == (3, 3)


def test_markdown_table_has_one_line_per_policy():
    cfg = _cfg()
    res = {
        compare.BASELINE: compare.rollout(_quiet(lambda: VelocityFreeController(cfg, n_envs=2)), cfg, 2, seed=1),
        compare.ZERO: compare.rollout(ZeroTorquePolicy(cfg, n_envs=2), cfg, 2, seed=1),
    }
    table = compare.markdown_table(compare.summarize(res))
    lines = table.splitlines()
    assert len(lines) == 4 and lines[2].startswith(f"| {compare.BASELINE} |") and "| 1.000 |" in lines[2]
