"""End to end with tiny budgets: train.ppo, train.sac, resume, reload, then train.compare."""

from __future__ import annotations

import json

import numpy as np
import pytest
from stable_baselines3 import PPO

from train import cli, common, compare, ppo, sac
from train.policy import LoadedPolicy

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
    c = common.new_run_dir(tmp_path, "ppo", "default", 1, overrides=["max_steps=10", "n_agents=5", 'graph="star"'])
    assert c.name == "ppo__default+n_agents=5,graph=_star___1__20000101-000000"
    assert a != b and b.name.endswith("_2") and (a / "keep.txt").read_text() == "user file"


def test_saved_model_reloads_and_acts_identically(ppo_run):
    """LoadedPolicy (raw simulator obs, own frame stack and normalisation) == SB3's wrappers + PPO.load."""
    meta = common.read_config_json(ppo_run)
    cfg = common.SyncConfig.from_dict(meta["sync_config"])
    env = common.build_env(
        cfg, 2, 99, 3, True, True, 0.99, training=False, vecnormalize_path=ppo_run / "vecnormalize.pkl", frame_diff=True
    )
    model = PPO.load(str(ppo_run / "final_model.zip"), device="cpu")
    pol = LoadedPolicy(ppo_run, which="final", n_envs=2)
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
    pol = LoadedPolicy(run, n_envs=2)
    assert pol.recurrent
    obs = np.zeros((2, 4, pol.obs_dim))
    a1 = pol.act_batch(obs)
    assert a1.shape == (2, 4, 3) and np.all(np.abs(a1) <= 1)
    pol.reset()
    np.testing.assert_array_equal(pol.act_batch(obs), a1)  # reset restores the initial LSTM state


@pytest.fixture(scope="module")
def es_run(tmp_path_factory):
    """The synchronising recipe's options: error scaling and the precision reward term."""
    root = tmp_path_factory.mktemp("runs_es")
    return ppo.main(
        [
            "--override",
            "n_agents=4",
            "max_steps=30",
            "w_precision=1",
            *TINY_PPO,
            "--total-timesteps",
            "768",
            "--error-scaling",
            "--error-gain",
            "0.3",
            "--log-std-init",
            "-2",
            "--gamma",
            "0.995",
            "--seed",
            "3",
            "--run-dir",
            str(root / "es_run"),
        ]
    )


def test_error_scaled_model_reloads_and_applies_the_same_torques(es_run):
    """LoadedPolicy's error-scaled features and actions == VecErrorScaling's, step by step."""
    meta = common.read_config_json(es_run)
    assert meta["args"]["error_scaling"] and meta["sync_config"]["w_precision"] == 1.0
    cfg = common.SyncConfig.from_dict(meta["sync_config"])
    es = common.error_scaling_of(meta["args"])
    assert es.gain == 0.3
    env = common.build_env(cfg, 2, 99, 1, False, False, 0.99, training=False, frame_diff=True, error_scaling=es)
    model = PPO.load(str(es_run / "final_model.zip"), device="cpu")
    pol = LoadedPolicy(es_run, which="final", n_envs=2)
    base = env.unwrapped
    obs = env.reset()
    pol.reset()
    from train.features import scaled_action

    for _ in range(cfg.horizon + 3):  # crosses an episode boundary
        a_net, _ = model.predict(obs, deterministic=True)
        applied = scaled_action(a_net, env._scale, es)  # what VecErrorScaling hands to the simulator
        a = pol.act_batch(base.sim.obs)
        np.testing.assert_allclose(a.reshape(-1, 3), applied, atol=1e-6)
        obs, rew, done, infos = env.step(a_net)
        if done[0]:
            pol.reset()
    assert np.all(np.abs(obs) <= 1.0)


@pytest.mark.parametrize("base", ["paper", "slew_tuned"])
def test_residual_model_drives_the_same_trajectory_as_its_training_stack(tmp_path, base, monkeypatch):
    """A residual (analytic law + learned correction) model: the training stack and LoadedPolicy on a separate
    Simulator, from the same seed, give the same states step by step (base law state reset included); the
    slew law with the default scenario's tuned gains as well as the paper's law."""
    from quatsync_env.core import Simulator

    run = ppo.main(
        [
            *OV,
            *TINY_PPO,
            "--total-timesteps",
            "256",
            "--eval-freq",
            "0",
            "--residual",
            base,
            "--error-scaling",
            "--run-dir",
            str(tmp_path / "res"),
        ]
    )
    meta = common.read_config_json(run)
    cfg = common.SyncConfig.from_dict(meta["sync_config"])
    env = common.build_env(
        cfg,
        2,
        5,
        1,
        False,
        False,
        0.99,
        training=False,
        frame_diff=True,
        error_scaling=common.error_scaling_of(meta["args"]),
        residual=base,
        scenario="default",
        residual_recorded=meta.get("residual_params"),
    )
    assert meta["args"]["residual"] == base
    if base == "slew_tuned":  # the run records its base's gains and keeps them when the tuned file changes
        from baselines.tuned import tuned_params

        assert meta["residual_params"] == {"law": "slew", "params": tuned_params("slew", "default")}
        monkeypatch.setattr("baselines.tuned.tuned_params", lambda law, scenario: {"k_e": 1.0, "a_c": 1.0, "k_w": 1.0})
    else:
        assert meta["residual_params"] is None
    model = PPO.load(str(run / "final_model.zip"), device="cpu")
    pol = LoadedPolicy(run, which="final", n_envs=2)
    sim = Simulator(cfg, 2)
    obs_ref = env.reset()
    obs = sim.reset(seed=5)
    pol.reset()
    for _ in range(cfg.horizon + 5):  # crosses an episode boundary
        a_net, _ = model.predict(obs_ref, deterministic=True)
        obs_ref, _, done, _ = env.step(a_net)
        obs, _, trunc, _ = sim.step(pol.act_batch(obs))
        if trunc.any():
            idx = np.flatnonzero(trunc)
            obs = sim.reset(env_indices=idx)
            pol.reset(idx)
        np.testing.assert_allclose(sim.quat, env.unwrapped.sim.quat, atol=1e-9)
    with pytest.raises(ValueError, match="residual must be one of"):
        common.residual_base("nope", cfg, 1)


def test_pretrain_clones_the_expert_and_keeps_the_clone(tmp_path, capsys):
    run = ppo.main(
        [
            *OV,
            *TINY_PPO,
            "--total-timesteps",
            "128",
            "--eval-freq",
            "0",
            "--error-scaling",
            "--pretrain",
            "diff",
            "--pretrain-rounds",
            "2",
            "--pretrain-steps",
            "40",
            "--pretrain-epochs",
            "2",
            "--run-dir",
            str(tmp_path / "bc"),
        ]
    )
    pol = LoadedPolicy(run, which="pretrained", n_envs=2)
    assert pol.model_path.name == "pretrained_model.zip"
    assert np.all(np.abs(pol.act_batch(np.zeros((2, 4, pol.obs_dim)))) <= 1)
    with pytest.raises(ValueError, match="no pretrained_model.zip"):
        LoadedPolicy(_no_pretrain_run(tmp_path), which="pretrained")
    for bad, msg in (
        (["--pretrain", "diff"], "needs --error-scaling"),
        (["--error-scaling", "--pretrain", "expert"], "--pretrain 'expert': must be one of"),
        (["--residual", "lqr"], "--residual 'lqr': must be one of"),
        (["--total-timesteps", "2.5"], "expected an integer, got '2.5'"),
    ):
        with pytest.raises(SystemExit) as e:  # a usage error: the usage line and the message, exit status 2
            ppo.main([*OV, *TINY_PPO, *bad, "--run-dir", str(tmp_path / "bad")])
        assert e.value.code == 2 and msg in capsys.readouterr().err
        assert not (tmp_path / "bad").exists()
    args = ppo.Args(pretrain="diff")
    with pytest.raises(ValueError, match="needs --error-scaling"):  # the same check for a programmatic train()
        ppo.train(args)


def _no_pretrain_run(tmp_path):
    return ppo.main(
        [*OV, *TINY_PPO, "--total-timesteps", "64", "--eval-freq", "0", "--run-dir", str(tmp_path / "plain")]
    )


def test_compare_end_to_end(ppo_run, sac_run, es_run, tmp_path):
    out = compare.main(
        [
            "--scenario",
            "default",
            "--override",
            "n_agents=4",
            "max_steps=30",
            "--episodes",
            "2",
            "--reps",
            "20",
            "--models",
            str(ppo_run),
            str(sac_run),
            str(es_run),
            "--out-dir",
            str(tmp_path / "res"),
        ]
    )
    for name in ("results.md", "results.csv", "results.json", "learning_curves.png", "trajectories.png", "success.png"):
        assert (out / name).stat().st_size > 0, name
    data = json.loads((out / "results.json").read_text())
    (rows,) = data["tables"].values()
    rows = {r["policy"]: r for r in rows}
    # the plant limit, 5 analytic laws, the slew law and the regulator (untuned: an overridden scenario has no
    # tuned gains), 3 models
    assert len(rows) == 11 and compare.LIMIT in rows and f"{compare.SLEW} (untuned)" in rows
    assert f"{compare.REGULATION} (untuned)" in rows
    assert not any(compare.TUNED in name for name in rows)
    rows.pop(compare.LIMIT)
    assert rows[compare.BASELINE]["score"] == 1.0 and rows[compare.ZERO]["score"] == 0.0
    assert all(r["episodes"] == 2 for r in rows.values())
    assert any("error_scaling" in name for name in rows)
    assert [c["timesteps"] for c in data["learning_curves"]] == [[384, 768], [200, 400], [384, 768]]
    assert "| rank | policy |" in (out / "results.md").read_text()


def test_compare_defaults_to_each_models_training_scenario(ppo_run, es_run):
    configs, per_scenario, labels = compare.plan(compare.Args(models=[str(ppo_run), str(es_run)]))
    # both trained on default n_agents=4 (max_steps and w_precision are training-only): one scenario, 40 s
    (title,) = configs
    assert title == "default n_agents=4" and configs[title].n_agents == 4 and configs[title].max_steps is None
    assert configs[title].w_precision == 0.0 and len(per_scenario[title]) == 2


def test_compare_refuses_a_model_with_another_observation_layout(ppo_run, tmp_path):
    with pytest.raises(ValueError, match="compare it on its own scenario"):
        compare.main(
            [
                "--scenario",
                "default",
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


def test_integer_flags_take_scientific_notation_and_scenarios_are_listed(capsys):
    args = cli.parse_args(ppo.Args, ["--total-timesteps", "2e6", "--n-copies", "1_6"], "x")
    assert args.total_timesteps == 2_000_000 and args.n_copies == 16
    with pytest.raises(SystemExit) as e:
        cli.parse_args(ppo.Args, ["--list-scenarios"], "x")
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name in common.SCENARIOS:
        assert f"  {name}: " in out
    with pytest.raises(SystemExit):
        cli.parse_args(ppo.Args, ["--help"], "x")
    assert "default_leader_follower" in capsys.readouterr().out


@pytest.mark.parametrize("run_name", ["ppo_run", "es_run"])
def test_loaded_policy_features_are_the_training_stacks(run_name, request):
    """Per step, LoadedPolicy's policy input equals (bit for bit) what the training wrapper stack
    (frame difference, error scaling, frame stack, frozen VecNormalize) makes of the same observations,
    across an episode boundary (a per-copy reset for one run, a full reset for the other)."""
    run = request.getfixturevalue(run_name)
    meta = common.read_config_json(run)
    args = meta["args"]
    cfg = common.SyncConfig.from_dict(meta["sync_config"])
    vn = run / "vecnormalize.pkl"
    env = common.build_env(
        cfg,
        2,
        99,
        args["frame_stack"],
        False,
        False,
        0.99,
        training=False,
        vecnormalize_path=vn if vn.is_file() else None,
        frame_diff=args["frame_diff"],
        error_scaling=common.error_scaling_of(args),
    )
    pol = LoadedPolicy(run, which="final", n_envs=2)
    sim = env.unwrapped.sim if hasattr(env.unwrapped, "sim") else env.venv.unwrapped.sim
    rng = np.random.default_rng(0)
    obs = env.reset()
    pol.reset()
    for _ in range(cfg.horizon + 3):
        pol.act_batch(sim.obs)
        assert pol.last_features.dtype == obs.dtype and np.array_equal(pol.last_features, obs)
        obs, _, done, _ = env.step(rng.uniform(-1, 1, (env.num_envs, 3)).astype(np.float32))
        if done[0]:
            pol.reset(np.arange(2)) if run_name == "ppo_run" else pol.reset()


def test_loaded_policy_action_bound_is_the_runs_action_scale(ppo_run, tmp_path):
    """A run trained with action_scale 0.5 outputs at most 0.5, and that is the bound its saturation counts at."""
    import shutil

    run = tmp_path / "scaled"
    shutil.copytree(ppo_run, run)
    meta = json.loads((run / "config.json").read_text())
    meta["args"]["action_scale"] = 0.5
    (run / "config.json").write_text(json.dumps(meta))
    pol = LoadedPolicy(run, which="final", n_envs=2)
    full = LoadedPolicy(ppo_run, which="final", n_envs=2)
    assert pol.action_bound == 0.5 and full.action_bound == 1.0
    obs = np.random.default_rng(1).normal(size=(2, 4, pol.obs_dim))
    np.testing.assert_array_equal(pol.act_batch(obs), 0.5 * full.act_batch(obs))


@pytest.mark.slow
def test_main_job_trains_compares_and_shows_the_residual_beside_its_law(tmp_path, capsys):
    """``python -m train.main`` on a tiny budget: a residual run of the tuned slew law, then the comparison
    whose table holds the run's best model, the slew law it corrects and the plant limit."""
    from train import main as main_job

    run, out = main_job.main(
        [
            "--total-timesteps",
            "256",
            "--episodes",
            "2",
            "--runs-root",
            str(tmp_path / "runs"),
            "--results-root",
            str(tmp_path / "results"),
            "--no-progress-bar",
        ]
    )
    meta = common.read_config_json(run)
    assert meta["args"]["residual"] == "slew_tuned" and meta["args"]["error_scaling"]
    (rows,) = json.loads((out / "results.json").read_text())["tables"].values()
    names = [r["policy"] for r in rows]
    assert sum("residual=slew_tuned" in n for n in names) == 1  # the best model
    assert f"{compare.SLEW}{compare.TUNED}" in names and compare.LIMIT in names
    assert (out / "trajectories.png").stat().st_size > 0
    assert "[main] results folder" in capsys.readouterr().out
