"""train.tb_metrics: the synchronisation metrics of training and evaluation episodes in TensorBoard."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from quatsync_env import SyncConfig, scenarios
from quatsync_env.core import Simulator
from train import evaluate as ev
from train.tb_metrics import SyncEpisodeTracker, attach_tracker, summarize_episodes, sync_metric_callbacks
from train.vec_env import QuatSyncVecEnv


@pytest.mark.parametrize("scenario", ["paper_leaderless", "paper_leader_follower"])
def test_tracker_matches_the_evaluation_metrics(scenario):
    """Per-episode final error, time to 1 deg, success and saturation as train.evaluate computes them."""
    from baselines import VelocityFreeController

    # the paper's gains on a 4-agent star from within 4 deg, torque bound 0.3 N m: after 10 s some
    # leaderless episodes are within 1 deg and some not, and a few torque components saturate
    # (leader-follower: Q_d is random, so no episode is within 1 deg of it yet)
    cfg = scenarios.make_scenario(
        scenario,
        **dict(n_agents=4, graph="star", init_quat=None, init_omega=None),
        **dict(init_attitude="near", init_max_angle_deg=4.0, max_torque=0.3),
        max_steps=1000 if scenario == "paper_leaderless" else 1500,
        **({"quat_d": None} if scenario == "paper_leader_follower" else {}),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = ev.rollout(VelocityFreeController(cfg, n_envs=6), cfg, 6, seed=3)
        policy = VelocityFreeController(cfg, n_envs=6)
    sim = Simulator(cfg, n_envs=6)
    obs = sim.reset(seed=3)
    tracker = SyncEpisodeTracker(6, 4, cfg.dt)
    tracker.on_reset(sim)
    for _ in range(cfg.horizon):
        act = policy.act_batch(obs)
        obs, _, trunc, info = sim.step(act)
        tracker.on_step(act, info, trunc)
    eps = tracker.pop_finished()
    assert len(eps) == 6 and tracker.pop_finished() == []
    got = {k: np.array([e[k] for e in eps]) for k in eps[0]}
    np.testing.assert_array_equal(got["final_error_deg"], ref["final_error_deg"])
    np.testing.assert_array_equal(got["final_max_edge_deg"], info["max_edge_angle_deg"])
    np.testing.assert_allclose(got["time_to_1deg_s"], ref["time_to_1deg_s"], rtol=1e-12)
    np.testing.assert_allclose(got["saturation"], ref["saturation"], rtol=1e-12)
    np.testing.assert_array_equal(got["success_1deg"], ref["success_1deg"])
    if cfg.leader_follower:
        np.testing.assert_array_equal(got["final_max_angle_to_ref_deg"], info["max_angle_to_ref_deg"])
        assert got["success_1deg"].sum() == 0
        return
    assert 0 < got["success_1deg"].sum() < 6 and got["saturation"].max() > 0  # both outcomes, some saturation
    s = summarize_episodes(eps)
    assert s["time_to_1deg_s"] == pytest.approx(ref["time_to_1deg_s"][np.isfinite(ref["time_to_1deg_s"])].mean())


def test_tracker_needs_a_quatsync_vec_env():
    import gymnasium
    from stable_baselines3.common.vec_env import DummyVecEnv

    with pytest.raises(TypeError, match="does not wrap a train.vec_env.QuatSyncVecEnv"):
        attach_tracker(DummyVecEnv([lambda: gymnasium.make("QuatSync-v0", n_agents=2)]))
    with pytest.raises(ValueError, match="threshold_deg must be positive"):
        SyncEpisodeTracker(1, 2, 0.01, threshold_deg=0)


def _scalars(logdir) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = sorted(logdir.rglob("events.out.tfevents.*"))
    assert files, f"no event file under {logdir}"
    out: dict[str, list[tuple[int, float]]] = {}
    for f in files:
        ea = EventAccumulator(str(f))
        ea.Reload()
        for tag in ea.Tags()["scalars"]:
            out.setdefault(tag, []).extend((e.step, e.value) for e in ea.Scalars(tag))
    return out


def test_callbacks_write_sync_scalars_during_ppo_training_and_evaluation(tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    # tiny torques from near-synchronised starts: every episode succeeds, so time_to_1deg is logged too
    cfg = SyncConfig(
        n_agents=3,
        graph="path",
        init_attitude="near",
        init_max_angle_deg=0.3,
        init_max_rate=0.0,
        max_torque=1e-4,
        max_steps=8,
    )
    env = VecNormalize(VecMonitor(QuatSyncVecEnv(cfg, 2, seed=0)))  # wrappers do not hide the simulator
    eval_env = VecNormalize(VecMonitor(QuatSyncVecEnv(cfg, 2, seed=100)), training=False, norm_reward=False)
    evaluate = EvalCallback(eval_env, n_eval_episodes=eval_env.num_envs, eval_freq=16, verbose=0)
    cbs = sync_metric_callbacks(env, eval_env)
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=16,
        batch_size=48,
        n_epochs=1,
        seed=0,
        policy_kwargs={"net_arch": [8]},
        tensorboard_log=str(tmp_path),
        device="cpu",
    )
    model.learn(total_timesteps=3 * 96, callback=[evaluate, *cbs])  # 3 rollouts of 16 steps x 6 slots
    tags = _scalars(tmp_path)
    for prefix in ("sync_train", "sync_eval"):
        for key in ("final_max_edge_deg", "success_1deg", "time_to_1deg_s", "saturation"):
            assert f"{prefix}/{key}" in tags, (prefix, key, sorted(tags))
    train_steps = [s for s, _ in tags["sync_train/success_1deg"]]
    # written by the next dump of the logger: PPO's after each rollout, or the evaluation's before it
    assert sorted(set(train_steps)) == [96, 192, 288]
    evals = tags["sync_eval/episodes"]
    assert [s for s, _ in evals] == [96, 192, 288] and all(v == 2 for _, v in evals)  # 2 copies per evaluation
    assert all(v == 1.0 for _, v in tags["sync_eval/success_1deg"] + tags["sync_train/success_1deg"])
    assert all(0.0 < v < 0.61 for _, v in tags["sync_train/final_max_edge_deg"])  # two offsets of <= 0.3 deg
    assert all(v == 0.0 for _, v in tags["sync_eval/time_to_1deg_s"])  # below 1 deg from the initial state on
    assert all(0.0 < v < 1.0 for _, v in tags["sync_train/saturation"])  # random actions, some at the bound
    assert not any(c.tracker for c in cbs)  # listeners removed after learn()
    assert eval_env.venv.venv.listeners == [] and env.venv.venv.listeners == []


def test_tracker_closes_terminated_episodes():
    """A copy that terminates (a body above max_rate) ends its episode in the tracker too, and the
    auto-reset copy starts a new one (sample 0 = its reset state)."""
    venv = QuatSyncVecEnv(SyncConfig(n_agents=2, graph="path", max_rate=3.0, max_steps=500), n_copies=2, seed=0)
    tracker = attach_tracker(venv)
    venv.reset()
    act = np.zeros((4, 3), dtype=np.float32)
    act[:2] = 1.0  # copy 0 spins up, copy 1 rests
    done, steps = np.zeros(4, dtype=bool), 0
    while not done.any() and steps < 500:
        _, _, done, infos = venv.step(act)
        steps += 1
    assert done.tolist() == [True, True, False, False] and infos[0]["termination_reason"] == "max_rate"
    eps = tracker.pop_finished()
    assert len(eps) == 1 and eps[0]["saturation"] == 1.0  # every torque component of copy 0 at the bound
    assert np.isfinite(eps[0]["final_error_deg"])
    assert tracker._steps.tolist() == [0, steps]  # copy 0 starts over, copy 1 runs on


def test_tracker_counts_saturation_at_the_envs_action_scale():
    """With action_scale 0.5 the simulator gets |a| <= 0.5; full-scale policy actions are saturated."""
    venv = QuatSyncVecEnv(SyncConfig(n_agents=2, graph="path", max_steps=4), n_copies=1, seed=0, action_scale=0.5)
    tracker = attach_tracker(venv)
    assert tracker.action_bound == 0.5
    venv.reset()
    act = np.ones((2, 3), dtype=np.float32)
    act[1] = 0.25  # agent 1 below the bound
    for _ in range(4):
        venv.step(act)
    (ep,) = tracker.pop_finished()
    assert ep["saturation"] == 0.5
