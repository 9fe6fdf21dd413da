"""Registered ids (one per named scenario), JSON env specs of envs made with ``config=``, and TorchRL's
``GymEnv`` (its ``frameskip`` keyword)."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.envs.registration import EnvSpec

import quatsync_env as qs
from quatsync_env.gym_env import scenario_env_id
from quatsync_env.scenarios import SCENARIOS, make_scenario


def test_an_id_per_scenario():
    assert scenario_env_id("default") == "QuatSync-v0"
    assert scenario_env_id("paper_leader_follower") == "QuatSync-PaperLeaderFollower-v0"
    for name in SCENARIOS:
        spec = gymnasium.spec(scenario_env_id(name))
        assert spec.max_episode_steps == make_scenario(name).horizon
    env = gymnasium.make("QuatSync-Ring-v0", max_steps=7)
    assert env.unwrapped.config.to_dict() == make_scenario("ring", max_steps=7).to_dict()
    assert gymnasium.make("QuatSync-CoarseSampling-v0").spec.max_episode_steps == 800  # dt = 0.05 s: 40 s
    vec = gymnasium.make_vec("QuatSync-DelayedLinks-v0", num_envs=2)
    assert vec.unwrapped.config.to_dict() == make_scenario("delayed_links").to_dict()
    with pytest.raises(ValueError, match="unknown scenario 'nope'"):
        qs.QuatSyncEnv(scenario="nope")
    with pytest.raises(ValueError, match="either config or scenario"):
        gymnasium.make("QuatSync-Ring-v0", config=qs.SyncConfig())


def test_spec_to_json_with_config_round_trips():
    config = qs.SyncConfig(n_agents=3, dt=0.02, max_steps=50)
    env = gymnasium.make("QuatSync-v0", config=config)
    text = env.spec.to_json()
    assert env.spec.kwargs["config"] == config.to_dict()
    again = gymnasium.make(EnvSpec.from_json(text))
    assert again.unwrapped.config.to_dict() == config.to_dict()
    o1, _ = env.reset(seed=4)
    o2, _ = again.reset(seed=4)
    np.testing.assert_array_equal(o1, o2)
    vec = gymnasium.make_vec("QuatSync-v0", num_envs=2, config=config)
    assert EnvSpec.from_json(vec.spec.to_json()).kwargs["config"] == config.to_dict()


def test_frameskip_refused_as_python_does():
    """TorchRL's GymEnv passes frameskip=...; the env refuses it with Python's own wording, which TorchRL
    reads as "skip frames in the wrapper"."""
    with pytest.raises(TypeError, match="unexpected keyword argument 'frameskip'"):
        gymnasium.make("QuatSync-v0", frameskip=2)
    pytest.importorskip("torchrl")
    from torchrl.envs import GymEnv

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = GymEnv("QuatSync-v0", n_agents=3, max_steps=6)
        td = env.rollout(10)
        assert td.shape == (6,) and bool(td["next", "truncated"][-1])
        skipped = GymEnv("QuatSync-v0", frame_skip=2, n_agents=3, max_steps=6)
        assert skipped.rollout(10).shape == (3,)  # 2 control periods per step: 6 in 3 steps


def test_record_video_writes_an_mp4(tmp_path):
    """Gymnasium's RecordVideo on QuatSync-v0 (it needs moviepy: the ``video`` extra, which scripts/setup.sh
    installs)."""
    pytest.importorskip("moviepy", reason="the video extra (moviepy) is not installed")
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(
        gymnasium.make("QuatSync-v0", render_mode="rgb_array", n_agents=3, max_steps=20),
        str(tmp_path),
        episode_trigger=lambda e: True,
    )
    env.reset(seed=0)
    for _ in range(20):
        env.step(np.zeros(9, np.float32))
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000
