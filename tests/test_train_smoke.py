"""End to end with tiny budgets: train.ppo, train.sac, resume, reload, then train.compare."""

from __future__ import annotations

import json

import numpy as np
import pytest
from stable_baselines3 import PPO

from train import common, compare, ppo, sac

OV = ["--override", "n_agents=4", "max_steps=30"]
TINY_PPO = [
    "--n-copies",
    "2",
    "--n-steps",
    "16",
    "--batch-size",
    "64",
    "--n-epochs",
    "2",
    "--eval-freq",
    "384",
    "--eval-copies",
    "1",
    "--checkpoint-freq",
    "384",
    "--progress-bar",
    "false",
    "--net-arch",
    "16",
    "16",
]


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    run = ppo.main(
        [
            *OV,
            *TINY_PPO,
            "--total-timesteps",
            "768",
            "--frame-stack",
            "3",
            "--normalize-obs",
            "--frame-diff",
            "--seed",
            "7",
            "--run-dir",
            str(root / "ppo_run"),
        ]
    )
    return run


def test_ppo_run_folder(ppo_run):
    for name in ("config.json", "final_model.zip", "vecnormalize.pkl", "best_model.zip", "eval/evaluations.npz"):
        assert (ppo_run / name).is_file(), name
    assert sorted(p.name for p in (ppo_run / "checkpoints").glob("ckpt_*_steps.zip")) == [
        "ckpt_384_steps.zip",
        "ckpt_768_steps.zip",
    ]
    assert any((ppo_run / "tb").rglob("events.out.tfevents.*"))
    meta = json.loads((ppo_run / "config.json").read_text())
    assert meta["algo"] == "ppo" and meta["args"]["frame_stack"] == 3 and meta["args"]["seed"] == 7
    assert meta["sync_config"]["n_agents"] == 4 and meta["sync_config"]["max_steps"] == 30
    ev = np.load(ppo_run / "eval" / "evaluations.npz")
    assert list(ev["timesteps"]) == [384, 768] and ev["results"].shape == (2, 4)


def test_existing_run_folder_not_overwritten(ppo_run, tmp_path, monkeypatch):
    before = (ppo_run / "config.json").read_bytes()
    with pytest.raises(FileExistsError):
        ppo.main([*OV, *TINY_PPO, "--total-timesteps", "64", "--run-dir", str(ppo_run)])
    assert (ppo_run / "config.json").read_bytes() == before
    # auto-named folders get a suffix instead of colliding
    monkeypatch.setattr(common, "_now", lambda: "20000101-000000")
    a = common.new_run_dir(tmp_path, "ppo", "default", 1)
    (a / "keep.txt").write_text("user file")
    b = common.new_run_dir(tmp_path, "ppo", "default", 1)
    assert a != b and b.name.endswith("_2") and (a / "keep.txt").read_text() == "user file"


def test_saved_model_reloads_and_acts_identically(ppo_run):
    """LoadedPolicy (raw simulator obs, own frame stack and normalisation) == SB3's wrappers + PPO.load."""
    meta = common.read_config_json(ppo_run)
    cfg = common.SyncConfig.from_dict(meta["sync_config"])
    env = common.build_env(
        cfg, 2, 99, 3, True, True, 0.99, training=False, vecnormalize_path=ppo_run / "vecnormalize.pkl", frame_diff=True
    )
    model = PPO.load(str(ppo_run / "final_model.zip"), device="cpu")
    pol = common.LoadedPolicy(ppo_run, which="final", n_envs=2)
    assert pol.frame_stack == 3 and pol.frame_diff and pol.obs_rms is not None
    base = env.unwrapped if hasattr(env, "unwrapped") else env
    while hasattr(base, "venv"):
        base = base.venv
    obs = env.reset()
    pol.reset()
    for _ in range(cfg.horizon + 3):  # crosses an episode boundary
        a_ref, _ = model.predict(obs, deterministic=True)
        a = pol.act_batch(base.sim.obs)
        np.testing.assert_allclose(a.reshape(-1, 3), np.clip(a_ref, -1, 1), atol=1e-6)
        obs, _, done, _ = env.step(a_ref)
        if done[0]:
            pol.reset()


def test_resume_continues_from_latest_checkpoint(ppo_run, tmp_path):
    run2 = ppo.main(
        [
            "--resume",
            str(ppo_run),
            "--total-timesteps",
            "1152",
            "--progress-bar",
            "false",
            "--run-dir",
            str(tmp_path / "resumed"),
        ]
    )
    meta = common.read_config_json(run2)
    assert meta["resumed_from"]["timesteps"] == 768
    assert meta["args"]["frame_stack"] == 3  # settings come from the original run
    assert PPO.load(str(run2 / "final_model.zip"), device="cpu").num_timesteps == 1152
    assert (run2 / "checkpoints" / "ckpt_1152_steps.zip").is_file()
    assert (ppo_run / "final_model.zip").is_file()  # the original is untouched
    with pytest.raises(ValueError, match="not a run folder"):
        ppo.main(["--resume", str(tmp_path / "resumed" / "tb"), "--progress-bar", "false"])
    empty = tmp_path / "no_ckpt"
    empty.mkdir()
    (empty / "config.json").write_bytes((ppo_run / "config.json").read_bytes())
    with pytest.raises(ValueError, match="no checkpoint"):
        ppo.main(["--resume", str(empty), "--progress-bar", "false"])


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs_sac")
    return sac.main(
        [
            *OV,
            "--n-copies",
            "1",
            "--total-timesteps",
            "400",
            "--learning-starts",
            "100",
            "--batch-size",
            "32",
            "--gradient-steps",
            "1",
            "--eval-freq",
            "200",
            "--eval-copies",
            "1",
            "--checkpoint-freq",
            "200",
            "--frame-stack",
            "2",
            "--progress-bar",
            "false",
            "--net-arch",
            "16",
            "--run-dir",
            str(root / "sac_run"),
        ]
    )


def test_sac_run_folder(sac_run):
    assert (sac_run / "final_model.zip").is_file() and (sac_run / "best_model.zip").is_file()
    assert common.read_config_json(sac_run)["algo"] == "sac"


def test_recurrent_ppo_tiny(tmp_path):
    run = ppo.main(
        [
            *OV,
            "--recurrent",
            "--frame-stack",
            "1",
            "--n-copies",
            "1",
            "--n-steps",
            "16",
            "--batch-size",
            "32",
            "--n-epochs",
            "1",
            "--total-timesteps",
            "128",
            "--eval-freq",
            "0",
            "--checkpoint-freq",
            "64",
            "--progress-bar",
            "false",
            "--net-arch",
            "16",
            "--run-dir",
            str(tmp_path / "lstm"),
        ]
    )
    pol = common.LoadedPolicy(run, n_envs=2)
    assert pol.recurrent
    obs = np.zeros((2, 4, pol.obs_dim))
    a1 = pol.act_batch(obs)
    assert a1.shape == (2, 4, 3) and np.all(np.abs(a1) <= 1)
    pol.reset()
    np.testing.assert_array_equal(pol.act_batch(obs), a1)  # reset restores the initial LSTM state


def test_compare_end_to_end(ppo_run, sac_run, tmp_path):
    out = compare.main(
        [
            "--override",
            "n_agents=4",
            "max_steps=30",
            "--episodes",
            "2",
            "--curve-episodes",
            "1",
            "--models",
            str(ppo_run),
            str(sac_run),
            "--out-dir",
            str(tmp_path / "res"),
        ]
    )
    for name in ("results.md", "results.csv", "results.json", "learning_curves.png", "trajectories.png"):
        assert (out / name).stat().st_size > 0, name
    rows = {r["policy"]: r for r in json.loads((out / "results.json").read_text())["rows"]}
    assert len(rows) == 5
    assert rows[compare.BASELINE]["score"] == 1.0 and rows[compare.ZERO]["score"] == 0.0
    assert all(r["episodes"] == 2 for r in rows.values())
    curves = json.loads((out / "results.json").read_text())["learning_curves"]
    assert [c["timesteps"] for c in curves] == [[384, 768], [200, 400]]
    assert "| policy |" in (out / "results.md").read_text()
    with pytest.raises(FileExistsError):
        compare.main(["--override", "n_agents=4", "max_steps=30", "--episodes", "2", "--out-dir", str(out)])


def test_compare_refuses_a_model_with_another_observation_layout(ppo_run, tmp_path):
    with pytest.raises(ValueError, match="observations of size"):
        compare.main(
            [
                "--episodes",
                "1",
                "--override",
                "max_steps=5",
                "--models",
                str(ppo_run),
                "--out-dir",
                str(tmp_path / "res"),
            ]
        )
    assert not (tmp_path / "res").exists()


def test_video_of_a_trained_policy_on_its_own_scenario(ppo_run, tmp_path, capsys):
    from train import video

    out = video.main(["--policy", str(ppo_run), "--seconds", "0.08", "--size", "96", "--out", str(tmp_path / "v.gif")])
    assert out.is_file() and "3 frames" in capsys.readouterr().out  # the run's 4-agent scenario, t = 0, 0.04, 0.08
    with pytest.raises(ValueError, match="observations of size"):
        video.main(["--policy", str(ppo_run), "--scenario", "default", "--out", str(tmp_path / "w.gif")])
    assert not (tmp_path / "w.gif").exists()
