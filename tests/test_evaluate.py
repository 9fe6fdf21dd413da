"""The evaluation convention (train/evaluate.py): settling, success, ranking, intervals, held-out seeds."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from train import evaluate as ev

T = np.arange(6) * 1.0


def test_dip_below_and_leave_is_not_a_success():
    s = np.array([[5.0, 0.5, 0.5, 2.0, 3.0, 4.0]])
    assert ev.settle_time(s, T, 1.0)[0] == np.inf
    m = ev.episode_metrics(s, T, np.zeros(1), np.zeros(1), np.zeros(1), np.zeros_like(s))
    assert m["success_1deg"][0] == 0.0


def test_stays_below_from_t_counts_with_time_t():
    s = np.array([[5.0, 0.5, 2.0, 0.9, 0.2, 0.05]])
    assert ev.settle_time(s, T, 1.0)[0] == 3.0
    assert ev.settle_time(s, T, 0.1)[0] == 5.0
    m = ev.episode_metrics(s, T, np.zeros(1), np.zeros(1), np.zeros(1), np.zeros_like(s))
    assert m["success_1deg"][0] == 1.0 and m["time_to_1deg_s"][0] == 3.0
    # a 5 s series: its final window is the last quarter (the samples at 4 and 5 s), and 0.2 deg is outside
    assert m["success_0.1deg"][0] == 0.0 and m["final_error_deg"][0] == 0.05


def test_threshold_is_strict_and_nan_is_not_below():
    # exactly at the threshold is not below it (the sample at t = 4 s equals 1.0)
    s = np.array([[2.0, 0.5, 0.5, 0.5, 1.0, 0.5], [0.5] * 6, [0.5, 0.5, np.nan, 0.5, 0.5, 0.5]])
    out = ev.settle_time(s, T, 1.0)
    assert out.tolist() == [5.0, 0.0, 3.0]


def test_settle_time_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="series must be"):
        ev.settle_time(np.zeros((2, 3)), T, 1.0)


def _row(success1, success01, t1, ret):
    return {"success_1deg": success1, "success_0.1deg": success01, "median_time_to_1deg_s": t1, "mean_return": ret}


def test_ranking_puts_a_never_synchronising_policy_below_whatever_its_return():
    never = dict(_row(0.0, 0.0, np.inf, -1.0), policy="stalls at 9 deg, better return")
    sync = dict(_row(1.0, 0.9, 19.0, -4.3), policy="synchronises")
    ranked = ev.rank([never, sync])
    assert [r["policy"] for r in ranked] == ["synchronises", "stalls at 9 deg, better return"]
    assert ranked[0]["rank"] == 1 and ranked[1]["rank"] == 2


def test_ranking_order_of_criteria():
    a = dict(_row(0.9, 0.0, 5.0, 0.0), policy="a")
    b = dict(_row(1.0, 0.0, 30.0, -9.0), policy="b")  # more successes beats faster
    c = dict(_row(1.0, 0.5, 30.0, -9.0), policy="c")  # then 0.1 deg successes
    d = dict(_row(1.0, 0.5, 10.0, -9.0), policy="d")  # then time to 1 deg
    e = dict(_row(1.0, 0.5, 10.0, -1.0), policy="e")  # then return
    assert [r["policy"] for r in ev.rank([a, b, c, d, e])] == ["e", "d", "c", "b", "a"]


def test_aggregate_intervals_bracket_the_point_estimate():
    rng = np.random.default_rng(0)
    n = 40
    pooled = {
        "success_1deg": (rng.random(n) < 0.7).astype(float),
        "success_0.1deg": (rng.random(n) < 0.3).astype(float),
        "time_to_1deg_s": np.where(rng.random(n) < 0.7, rng.uniform(5, 20, n), np.inf),
        "final_error_deg": rng.lognormal(0, 2, n),
        "steady_error_deg": rng.lognormal(0, 2, n),
        "steady_rate_deg_s": rng.lognormal(0, 2, n),
        "time_to_0.1deg_s": np.where(rng.random(n) < 0.3, rng.uniform(5, 30, n), np.inf),
        "return": rng.normal(-4, 1, n),
        "effort": np.ones(n),
        "saturation": np.zeros(n),
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        agg = ev.aggregate(pooled, reps=300)
    for name in ev.AGGREGATES:
        lo, hi = agg[name + "_ci"]
        assert lo <= agg[name] <= hi, name
    assert agg["success_1deg"] == pytest.approx(pooled["success_1deg"].mean())
    assert agg["episodes"] == n
    # the same seed gives the same intervals
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert ev.aggregate(pooled, reps=300)["iqm_steady_error_deg_ci"] == agg["iqm_steady_error_deg_ci"]


def test_median_time_is_inf_when_most_episodes_never_settle():
    n = 10
    pooled = {k: np.zeros(n) for k in ev.PER_EPISODE}
    pooled["time_to_1deg_s"] = np.array([1.0, 2.0, 3.0] + [np.inf] * 7)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        agg = ev.aggregate(pooled, reps=200)
    assert agg["median_time_to_1deg_s"] == np.inf and agg["median_time_to_1deg_s_ci"][1] == np.inf


def test_training_seeds_cannot_reach_the_evaluation_streams():
    assert ev.check_training_seed(ev.TRAIN_SEED_LIMIT - 1) == ev.TRAIN_SEED_LIMIT - 1
    for bad in (-5, ev.TRAIN_SEED_LIMIT, 1.5, "7", True):
        with pytest.raises(ValueError, match="--seed"):
            ev.check_training_seed(bad)
    r = ev.training_seed_range(ev.TRAIN_SEED_LIMIT - 1, n_copies=4096, eval_copies=4096)
    assert r.stop <= ev.EVAL_SEED


def test_rollout_matches_the_simulator_metrics():
    from baselines import ZeroTorquePolicy
    from quatsync_env import SyncConfig

    cfg = SyncConfig(n_agents=4, graph="path", max_steps=30, mode="leader_follower", w_precision=1.0)
    res = ev.rollout(ZeroTorquePolicy(cfg, n_envs=3), cfg, 3, seed=7)
    assert res["error_deg"].shape == (3, 31) and res["t"][0] == 0.0 and res["t"][-1] == pytest.approx(0.3)
    # the recorded error is the max of edge and reference angles; the return is the quadratic one
    from quatsync_env.core import Simulator

    sim = Simulator(cfg.replace(w_precision=0.0), 3)
    sim.reset(seed=7)
    np.testing.assert_allclose(res["error_deg"][:, 0], ev.sync_error_deg(sim))
    ret = np.zeros(3)
    for _ in range(30):
        _, r, _, info = sim.step(np.zeros((3, 4, 3)))
        ret += r.mean(axis=-1)
    np.testing.assert_allclose(res["return"], ret)
    np.testing.assert_allclose(
        res["error_deg"][:, -1], np.maximum(info["max_edge_angle_deg"], info["max_angle_to_ref_deg"])
    )
    assert res["saturation"].tolist() == [0.0, 0.0, 0.0]


class _Constant:
    """A policy with a fixed action, optionally declaring its own bound (a learned policy's action_scale)."""

    def __init__(self, value: float, bound: float | None = None):
        self.value = value
        if bound is not None:
            self.action_bound = bound

    def reset(self, env_indices=None):
        pass

    def act_batch(self, obs):
        return np.full(obs.shape[:2] + (3,), self.value)


def test_saturation_counts_at_the_policys_own_bound():
    """A policy trained with action_scale 0.5 saturates at |a| = 0.5 (not 1: it never gets there)."""
    from quatsync_env import SyncConfig

    cfg = SyncConfig(n_agents=3, graph="path", max_steps=5)
    assert ev.rollout(_Constant(0.5, bound=0.5), cfg, 2)["saturation"].tolist() == [1.0, 1.0]
    assert ev.rollout(_Constant(0.5), cfg, 2)["saturation"].tolist() == [0.0, 0.0]
    assert ev.rollout(_Constant(-1.0), cfg, 2)["saturation"].tolist() == [1.0, 1.0]
    with pytest.raises(ValueError, match="action_bound"):
        ev.rollout(_Constant(0.5, bound=0.0), cfg, 2)


def test_settle_from_last_is_the_settling_rule():
    """The one settling rule, given the last sample not below (-1: none): the next sample's time, inf if none."""
    t = np.array([0.0, 0.5, 1.0, 1.5])
    np.testing.assert_array_equal(ev.settle_from_last(np.array([-1, 0, 2, 3]), 4, t), [0.0, 0.5, 1.5, np.inf])
    assert float(ev.settle_from_last(2, 4, 0.5)) == 1.5 and float(ev.settle_from_last(3, 4, 0.5)) == np.inf
    series = np.array([[2.0, 0.5, 2.0, 0.5], [0.5, 0.5, 0.5, 0.5], [0.5, np.nan, 0.5, 0.5], [0.5, 0.5, 0.5, 1.0]])
    np.testing.assert_array_equal(ev.settle_time(series, t, 1.0), [1.5, 0.0, 1.0, np.inf])


# ----------------------------------------------------------------------------------------------
# the desired set: attitudes and rates, over a final window


def _dense(n=501, dt=0.1):
    return np.arange(n) * dt  # 50 s at 0.1 s: the final 5 s window holds 51 samples, 2 may lie outside


def test_a_synchronised_formation_spinning_at_1_deg_per_s_is_never_a_success():
    """Every edge at 0 deg, every body turning at 1 deg/s (or faster) about a common axis: in no desired set."""
    from quatsync_env import SyncConfig
    from quatsync_env.core import Simulator

    cfg = SyncConfig(n_agents=3, graph="path", max_steps=300)
    for rate_deg_s in (1.0, 1.5, 5.1):
        w = np.deg2rad(rate_deg_s) * np.array([0.0, 0.0, 1.0])
        sim = Simulator(cfg, 1)
        sim.reset(seed=0, options={"quat": np.tile([0.0, 0.0, 0.0, 1.0], (3, 1)), "omega": np.tile(w, (3, 1))})
        res = ev.rollout(_Constant(0.0), cfg.replace(init_quat=sim.quat[0], init_omega=sim.omega[0]), 1)
        assert res["error_deg"].max() < 1e-9  # synchronised all along
        assert res["rate_deg_s"].min() >= rate_deg_s * (1 - 1e-9)
        assert res["success_1deg"][0] == 0.0 and res["success_0.1deg"][0] == 0.0
        assert res["time_to_1deg_s"][0] == np.inf
    # the same formation at rest is a success from the start
    res = ev.rollout(
        _Constant(0.0), cfg.replace(init_quat=np.tile([0.0, 0.0, 0.0, 1.0], (3, 1)), init_omega=np.zeros((3, 3))), 1
    )
    assert res["success_0.1deg"][0] == 1.0 and res["time_to_0.1deg_s"][0] == 0.0


def test_rates_must_settle_too():
    t = _dense()
    err = np.full((1, t.size), 0.05)
    rate = np.where(t < 20.0, 3.0, 0.05)[None]  # attitudes within 0.1 deg from t = 0, rates only from 20 s
    m = ev.episode_metrics(err, t, np.zeros(1), np.zeros(1), np.zeros(1), rate)
    assert m["time_to_1deg_s"][0] == pytest.approx(20.0) and m["time_to_0.1deg_s"][0] == pytest.approx(20.0)
    rate = np.where(t < 20.0, 3.0, 0.5)[None]  # rates below 1 deg/s but not below 0.1 deg/s
    m = ev.episode_metrics(err, t, np.zeros(1), np.zeros(1), np.zeros(1), rate)
    assert m["success_1deg"][0] == 1.0 and m["success_0.1deg"][0] == 0.0 and m["time_to_0.1deg_s"][0] == np.inf
    assert m["steady_rate_deg_s"][0] == pytest.approx(0.5)


def test_a_few_noisy_samples_do_not_decide_success():
    """Two stray samples in the final window (5% of 51) are allowed; a third is not; the steady error is the
    95th percentile over the window, the final error the last sample."""
    t = _dense()
    err = np.where(t < 10.0, 30.0, 0.5)
    rate = np.zeros_like(err)
    two = err.copy()
    two[[-1, -20]] = 1.5  # the very last sample too
    m = ev.episode_metrics(two[None], t, np.zeros(1), np.zeros(1), np.zeros(1), rate[None])
    assert m["success_1deg"][0] == 1.0 and m["time_to_1deg_s"][0] == pytest.approx(10.0)
    assert m["final_error_deg"][0] == 1.5 and m["steady_error_deg"][0] == pytest.approx(0.5)
    three = two.copy()
    three[-30] = 1.5
    m = ev.episode_metrics(three[None], t, np.zeros(1), np.zeros(1), np.zeros(1), rate[None])
    assert m["success_1deg"][0] == 0.0 and m["time_to_1deg_s"][0] == np.inf
    # excursions after the settling time count against the same allowance: one at 30 s moves the time past it
    late = err.copy()
    late[[300, 301, -5]] = 2.0
    assert ev.desired_set_time(late[None], rate[None], t, 1.0)[0] == pytest.approx(30.2)


def test_leader_follower_rate_error_is_relative_to_the_reference_rate():
    """With a turning reference, bodies that turn with it are at rest in the desired set's sense."""
    from quatsync_env import SyncConfig
    from quatsync_env.core import Simulator

    wd = np.array([0.0, 0.0, 0.05])
    cfg = SyncConfig(n_agents=2, graph="path", mode="leader_follower", quat_d_rate=tuple(wd), max_steps=5)
    sim = Simulator(cfg, 1)
    sim.reset(seed=0, options={"omega": np.tile(wd, (2, 1))})
    assert ev.rate_error_deg_s(sim)[0] == pytest.approx(0.0, abs=1e-12)
    sim.reset(seed=0, options={"omega": np.zeros((2, 3))})
    assert ev.rate_error_deg_s(sim)[0] == pytest.approx(np.rad2deg(0.05))


def test_ranking_uses_time_to_0_1_deg_before_return():
    a = dict(_row(1.0, 1.0, 3.0, -1.0), policy="a")
    a["median_time_to_0.1deg_s"] = 9.0
    b = dict(_row(1.0, 1.0, 3.0, -5.0), policy="b")
    b["median_time_to_0.1deg_s"] = 4.0
    assert [r["policy"] for r in ev.rank([a, b])] == ["b", "a"]
