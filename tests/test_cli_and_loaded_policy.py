"""A trained policy called like a baseline, one model spec for every tool, and one command-line style: usage
lines that name the module, ``--x/--no-x`` flags, user mistakes and Ctrl-C as one line (no traceback),
resumes that say what they resumed and train to the run's budget, progress lines in logs, ``train.main
--scenario``. Tiny budgets throughout."""

from __future__ import annotations

import contextlib
import importlib
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

import quatsync_env
from train import cli, common, compare, ppo, recipe
from train import evaluate as ev
from train.policy import LoadedPolicy

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "--override",
    "n_agents=3",
    "max_steps=20",
    "--n-copies",
    "2",
    "--n-steps",
    "16",
    "--batch-size",
    "48",
    "--n-epochs",
    "1",
    "--eval-freq",
    "96",
    "--eval-copies",
    "1",
    "--checkpoint-freq",
    "96",
    "--net-arch",
    "8",
    "--progress-every",
    "96",
]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 192-agent-step PPO run (its output, not a terminal, holds the progress lines)."""
    root = tmp_path_factory.mktemp("runs")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        run = ppo.main([*TINY, "--total-timesteps", "192", "--run-dir", str(root / "run")])
    return run, buf.getvalue()


def _cli(main, argv, capsys) -> tuple[int, str, str]:
    """``cli.run(main, argv)`` as ``python -m`` runs it: (exit status, stdout, stderr)."""
    with pytest.raises(SystemExit) as e:
        cli.run(main, argv)
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


def _copy_run(run: Path, dst: Path, drop: tuple[str, ...] = ()) -> Path:
    shutil.copytree(run, dst)
    for name in drop:
        (dst / name).unlink()
    return dst


# ----------------------------------------------------------------------------------------------
# 1. a trained policy is called like a baseline


def test_loaded_policy_runs_in_the_pettingzoo_loop_like_a_baseline(tiny):
    run, _ = tiny
    policy = LoadedPolicy(f"{run}::final")
    twin = LoadedPolicy(run, which="final")  # the batched form, fed the same observations
    assert policy.model_path == run / "final_model.zip" and policy.which == "final"
    assert policy.spec == f"{run}::final -> {run / 'final_model.zip'}"
    env = quatsync_env.parallel_env(policy.config)
    obs, _ = env.reset(seed=3)
    policy.reset()
    twin.reset()
    steps = 0
    while env.agents:
        actions = policy(obs)
        assert sorted(actions) == sorted(obs) and all(
            a.shape == (3,) and a.dtype == np.float64 for a in actions.values()
        )
        batch = twin.act_batch(np.stack([obs[a] for a in twin.agent_names])[None])
        np.testing.assert_allclose(np.stack([actions[a] for a in twin.agent_names]), batch[0], rtol=0, atol=1e-12)
        obs, _, _, _, _ = env.step(actions)
        steps += 1
    assert steps == policy.config.horizon
    # the dict form's mistakes, each named
    obs, _ = env.reset(seed=4)
    with pytest.raises(ValueError, match=r"missing \['agent_2'\]"):
        policy({k: v for k, v in obs.items() if k != "agent_2"})
    with pytest.raises(ValueError, match="unknown agent"):
        policy({**obs, "agent_9": obs["agent_0"]})
    with pytest.raises(ValueError, match="must be finite"):
        policy({**obs, "agent_0": np.full_like(obs["agent_0"], np.nan)})
    with pytest.raises(ValueError, match="the dict form drives one environment"):
        LoadedPolicy(run, n_envs=2)(obs)


def _subnormals_kept() -> bool:
    tiny = np.finfo(np.float64).tiny
    return bool(np.float64(tiny) / np.float64(2.0) != 0.0)


def test_training_and_a_loaded_policy_leave_the_callers_subnormals_alone(tiny, tmp_path):
    """Torch flushes subnormals while it learns and acts (fast near synchronisation), but the setting is the
    thread's: numpy and the compiled physics of the caller's process must round as before afterwards."""
    run, _ = tiny
    assert _subnormals_kept()  # the module's PPO run (the fixture) left it alone
    policy = LoadedPolicy(f"{run}::final")
    assert _subnormals_kept()
    env = quatsync_env.parallel_env(policy.config)
    obs, _ = env.reset(seed=5)
    policy(obs)
    assert _subnormals_kept()
    with common.subnormals_flushed():
        assert not _subnormals_kept()
        with common.subnormals_flushed():  # nested: the inner block does not switch it back on the way out
            pass
        assert not _subnormals_kept()
    assert _subnormals_kept()


def test_a_named_model_is_that_file_or_an_error_naming_it(tiny, tmp_path):
    run, _ = tiny
    assert LoadedPolicy(run).model_path.name == "best_model.zip"  # RUN alone: the best model
    no_final = _copy_run(run, tmp_path / "no_final", drop=("final_model.zip",))
    with pytest.raises(ValueError, match="has no final_model.zip"):
        LoadedPolicy(f"{no_final}::final")
    with pytest.raises(ValueError, match="has no final_model.zip"):
        compare.check_args(compare.Args(models=[f"{no_final}::final"]))
    only_final = _copy_run(run, tmp_path / "only_final", drop=("best_model.zip",))
    assert common.resolve_model(only_final) == (str(only_final), "final", only_final / "final_model.zip")
    with pytest.raises(ValueError, match="has no best_model.zip"):
        common.resolve_model(f"{only_final}::best")
    with pytest.raises(ValueError, match="has no pretrained_model.zip .trained without --pretrain"):
        common.resolve_model(f"{run}::pretrained")
    with pytest.raises(ValueError, match="names 'best', which='final'"):
        LoadedPolicy(f"{run}::best", which="final")
    with pytest.raises(ValueError, match="must be one of"):
        common.model_spec(f"{run}::worst")


def test_every_model_tool_takes_the_spec_and_says_which_file(tiny, tmp_path, capsys):
    from train import video

    run, _ = tiny
    video.main(["--policy", f"{run}::final", "--seconds", "0.04", "--size", "64", "--out", str(tmp_path / "v.gif")])
    assert f"model {run}::final: {run / 'final_model.zip'}" in capsys.readouterr().out
    args = ["--episodes", "1", "--reps", "10", "--no-plots", "--no-include-differentiation"]
    args += ["--scenario", "default", "--override", "n_agents=3", "max_steps=20"]  # 0.2 s episodes
    compare.main([*args, "--models", f"{run}::final", "--out-dir", str(tmp_path / "res")])
    assert f"[compare] model {run}::final: {run / 'final_model.zip'}" in capsys.readouterr().out
    resumed = ppo.main(["--resume", f"{run}::best", "--total-timesteps", "288", "--run-dir", str(tmp_path / "r")])
    out = capsys.readouterr().out
    best_steps = common.checkpoint_timesteps(run / "best_model.zip")
    assert f"resuming {run} from {run / 'best_model.zip'} at {best_steps:,} agent-steps; training to 288" in out
    assert common.read_config_json(resumed)["resumed_from"]["model"] == "best"


# ----------------------------------------------------------------------------------------------
# 2. one command-line style


MODULES = [
    "train.ppo",
    "train.sac",
    "train.compare",
    "train.video",
    "train.main",
    "train.hard_scenarios",
    "train.crossover",
    "train.tune_gains",
    "train.reproduce_paper",
    "train.verify_theory",
]


@pytest.mark.parametrize("module", MODULES)
def test_usage_line_names_the_module(module, capsys):
    mod = importlib.import_module(module)
    with pytest.raises(SystemExit) as e:
        mod.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: python -m {module} ")
    # the docstrings' Sphinx roles are plain text in the description and the epilog
    assert not re.search(r":(func|class|meth|mod|data|attr):`", out), out


def test_every_script_runs_through_the_one_entry_point():
    """Every ``python -m train.*`` module's ``__main__`` is :func:`train.cli.run` (one error style), and every
    hand-written parser comes from :func:`train.cli.parser` (one usage line)."""
    for path in sorted((ROOT / "train").glob("*.py")):
        text = path.read_text()
        if '__name__ == "__main__"' in text:
            tail = text.split('if __name__ == "__main__":', 1)[1]
            assert "cli.run(main)" in tail, path.name
        assert "argparse.ArgumentParser(" not in text or path.name == "cli.py", path.name


def test_boolean_flags_are_x_and_no_x_and_the_old_spelling_still_reads():
    parse = lambda argv: cli.parse_args(ppo.Args, argv, "x")  # noqa: E731
    assert parse([]).frame_diff is True and parse(["--no-frame-diff"]).frame_diff is False
    assert parse(["--normalize-obs"]).normalize_obs is True
    assert parse(["--progress-bar", "false"]).progress_bar is False  # the older spelling
    assert parse(["--progress-bar=no", "--recurrent", "true"]).recurrent is True
    a = cli.parse_args(compare.Args, ["--include-rate-reference", "False", "--no-plots"], "x")
    assert a.include_rate_reference is False and a.plots is False
    from train import hard_scenarios, main

    assert cli.parse(hard_scenarios.build_parser(), ["--no-rate-reference"]).rate_reference is False
    assert cli.parse(main.build_parser(), ["--no-progress-bar"]).progress_bar is False
    with pytest.raises(SystemExit):
        parse(["--no-frame-diff", "true"])  # --no-x takes no value


def test_user_mistakes_are_one_line_without_a_traceback(tiny, tmp_path, capsys, monkeypatch):
    from train import video

    run, _ = tiny
    code, _, err = _cli(ppo.main, ["--resume", str(tmp_path / "nope")], capsys)
    assert code == 2 and err.startswith("python -m train.ppo: error: ") and "is not a run folder" in err
    code, _, err = _cli(video.main, ["--policy", str(tmp_path / "nope")], capsys)
    assert code == 2 and err.startswith("python -m train.video: error: --policy ") and "not a run folder" in err
    # a truncated best_model.zip: refused before any baseline runs
    bad = _copy_run(run, tmp_path / "truncated")
    data = (bad / "best_model.zip").read_bytes()
    (bad / "best_model.zip").write_bytes(data[: len(data) // 2])
    monkeypatch.setattr(ev, "rollout", lambda *a, **k: pytest.fail("a rollout ran before the model was checked"))
    code, _, err = _cli(compare.main, ["--models", str(bad), "--out-root", str(tmp_path / "res")], capsys)
    assert code == 2 and f"model file {str(bad / 'best_model.zip')!r} cannot be loaded" in err
    assert "Traceback" not in err and not (tmp_path / "res").exists()
    # and a model that is no run folder at all
    code, _, err = _cli(compare.main, ["--models", str(tmp_path / "nope::final")], capsys)
    assert code == 2 and "is not a run folder" in err


def test_a_usage_error_from_the_shell_has_no_traceback(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "train.ppo", "--resume", str(tmp_path / "nope")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env={k: v for k, v in os.environ.items() if k != "QUATSYNC_TRACEBACK"},
    )
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines() == [
        f"python -m train.ppo: error: {str(tmp_path / 'nope')!r} is not a run folder (no config.json)"
    ]


def test_compare_refuses_an_unwritable_out_root_before_any_rollout(tmp_path, capsys, monkeypatch):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    monkeypatch.setattr(ev, "rollout", lambda *a, **k: pytest.fail("a rollout ran before the folder was made"))
    code, _, err = _cli(compare.main, ["--episodes", "1", "--out-root", str(blocker / "results")], capsys)
    assert code == 2 and "cannot create the results folder under" in err and str(blocker) in err


def test_progress_lines_when_the_output_is_not_a_terminal(tiny):
    _, out = tiny
    lines = [line for line in out.splitlines() if "agent-steps/s" in line]
    assert [line.split()[1] for line in lines] == ["96/192", "192/192"]
    assert "(50%)" in lines[0] and "eval at 96: return " in lines[0] and "success 1 deg " in lines[0]


class _CtrlC:
    """A callback that raises KeyboardInterrupt (as Ctrl-C does) once training passes ``at`` agent-steps."""

    def __init__(self, at: int):
        self.at = at

    def __call__(self, args, run_dir, env, eval_env, n_agents):
        from stable_baselines3.common.callbacks import BaseCallback

        at = self.at

        class Raise(BaseCallback):
            def _on_step(self) -> bool:
                if self.num_timesteps >= at:
                    raise KeyboardInterrupt
                return True

        return [*self.orig(args, run_dir, env, eval_env, n_agents), Raise()]


def test_ctrl_c_saves_a_checkpoint_and_the_resume_trains_to_the_runs_budget(tmp_path, capsys, monkeypatch):
    ctrl_c = _CtrlC(at=100)
    ctrl_c.orig = recipe.callbacks
    monkeypatch.setattr("train.ppo.callbacks", ctrl_c)
    run = tmp_path / "run"
    code, _, err = _cli(
        ppo.main, [*TINY, "--eval-freq", "0", "--total-timesteps", "384", "--run-dir", str(run)], capsys
    )
    # one rollout is 16 steps x 6 slots = 96 agent-steps; the callback raises at the first step past 100: 102
    ckpt = run / "checkpoints" / "ckpt_102_steps.zip"
    assert code == 130 and "Traceback" not in err
    assert err == (
        f"python -m train.ppo: interrupted: stopped at 102 agent-steps; checkpoint saved to {ckpt}; "
        f"resume with: python -m train.ppo --resume {run}\n"
    )
    n = 102
    assert common.checkpoint_problem(ckpt) is None and not (run / "final_model.zip").exists()
    monkeypatch.undo()
    # the resume: no --total-timesteps, so the budget the run recorded (384), not the 2 M default
    resumed = ppo.main(["--resume", str(run), "--run-dir", str(tmp_path / "r2"), "--progress-every", "0"])
    out = capsys.readouterr().out
    assert f"[ppo] resuming {run} from {ckpt} at {n:,} agent-steps; training to 384 agent-steps" in out
    from stable_baselines3 import PPO

    done = PPO.load(str(resumed / "final_model.zip"), device="cpu").num_timesteps
    assert 384 <= done < 384 + 96  # PPO stops after the rollout that reaches the budget
    assert common.read_config_json(resumed)["args"]["total_timesteps"] == 384
    # a finished run: resuming it without a larger budget is an error saying so
    code, _, err = _cli(ppo.main, ["--resume", str(resumed)], capsys)
    assert (
        code == 2 and f"is at {done} agent-steps, the budget is 384" in err and f"--total-timesteps above {done}" in err
    )


@pytest.mark.slow
def test_a_real_sigint_leaves_a_resumable_checkpoint(tmp_path):
    """SIGINT to ``python -m train.ppo`` (the default SIGINT handler, as in a terminal): one line, exit 130."""
    code = (
        "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler)\n"
        "from train import cli, ppo\ncli.run(ppo.main, sys.argv[1:])\n"
    )
    run = tmp_path / "run"
    argv = [*TINY, "--eval-freq", "0", "--total-timesteps", "1000000", "--run-dir", str(run)]
    proc = subprocess.Popen(
        [sys.executable, "-c", code, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT
    )
    assert proc.stdout is not None
    for line in proc.stdout:
        if "agent-steps/s" in line:
            break
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert "checkpoint saved to" in err and f"resume with: python -m train.ppo --resume {run}" in err
    assert common.latest_checkpoint(run)[2] > 0


def test_a_checkpoint_with_garbage_inside_falls_back_to_the_previous_one(tiny, tmp_path):
    run = _copy_run(tiny[0], tmp_path / "run")
    ck = run / "checkpoints"
    for name, members in (
        ("ckpt_999_steps.zip", {"data": b"{not json", "policy.pth": b"x"}),
        ("ckpt_998_steps.zip", {"data": json.dumps({"num_timesteps": 998}).encode(), "policy.pth": b"garbage"}),
    ):
        with zipfile.ZipFile(ck / name, "w") as zf:  # valid zips, CRCs and all
            for member, data in members.items():
                zf.writestr(member, data)
        assert common.checkpoint_problem(ck / name) is not None
    with pytest.warns(UserWarning) as rec:
        model, _, n = recipe.resume_point(str(run), None)
    assert model == ck / "ckpt_192_steps.zip" and n == 192
    msgs = [str(w.message) for w in rec]
    assert any("ckpt_999_steps" in m and "not JSON" in m for m in msgs)
    assert any("ckpt_998_steps" in m and "policy.pth" in m for m in msgs)


def test_the_resume_command_warns_in_one_line_and_resumes_the_older_checkpoint(tiny, tmp_path, capsys):
    run = _copy_run(tiny[0], tmp_path / "run")
    with zipfile.ZipFile(run / "checkpoints" / "ckpt_999_steps.zip", "w") as zf:
        zf.writestr("data", "garbage")
        zf.writestr("policy.pth", "garbage")
    resumed = cli.run(ppo.main, ["--resume", str(run), "--total-timesteps", "288", "--run-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert "python -m train.ppo: UserWarning: skipping corrupt checkpoint" in err and "ckpt_999_steps" in err
    assert common.read_config_json(resumed)["resumed_from"]["timesteps"] == 192


# ----------------------------------------------------------------------------------------------
# train.main --scenario


def test_main_trains_and_compares_on_the_named_scenario(monkeypatch, capsys, tmp_path):
    from train import main

    calls = {}
    monkeypatch.setattr(ppo, "main", lambda argv: calls.setdefault("ppo", argv) and tmp_path / "run")
    monkeypatch.setattr(compare, "main", lambda argv: calls.setdefault("compare", argv) and tmp_path / "res")
    main.main(["--scenario", "ring", "--total-timesteps", "64", "--episodes", "1", "--no-progress-bar"])
    a = calls["ppo"]
    assert a[a.index("--scenario") + 1] == "ring" and "--residual" in a and "--no-progress-bar" in a
    assert calls["compare"][calls["compare"].index("--models") + 1] == str(tmp_path / "run")
    assert "[main] training on the ring scenario" in capsys.readouterr().out
    code, _, err = _cli(main.main, ["--scenario", "paper_leaderless"], capsys)
    assert code == 2 and "--scenario 'paper_leaderless'" in err and "ring" in err
    main.main(["--list-scenarios"])
    listed = capsys.readouterr().out
    names = [line.split(":")[0].strip() for line in listed.splitlines()]
    assert "ring" in names and "default" in names and "paper_leaderless" not in names


@pytest.mark.slow
def test_main_scenario_end_to_end(tmp_path):
    from train import main

    run, out = main.main(
        [
            "--scenario",
            "ring",
            "--total-timesteps",
            "64",
            "--episodes",
            "1",
            "--runs-root",
            str(tmp_path / "runs"),
            "--results-root",
            str(tmp_path / "results"),
            "--no-progress-bar",
        ]
    )
    meta = common.read_config_json(run)
    assert meta["args"]["scenario"] == "ring" and meta["args"]["residual"] == "slew_tuned"
    (title,) = json.loads((out / "results.json").read_text())["tables"]
    assert title == "ring"
