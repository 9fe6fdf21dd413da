"""Runs that never lose work: arguments checked before any folder exists, atomic saves, resume past a
checkpoint a killed save left behind, and conflicting flags on --resume refused."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from train import atomic, cli, common, ppo, sac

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
    "0",
    "--checkpoint-freq",
    "96",
    "--progress-bar",
    "false",
    "--net-arch",
    "8",
]

BAD_PPO = [
    (["--frame-stack", "0"], "--frame-stack 0"),
    (["--n-copies", "0"], "--n-copies 0"),
    (["--learning-rate", "nan"], "--learning-rate nan"),
    (["--seed", "-5"], "--seed -5"),
    (["--net-arch", "0"], "--net-arch \\['0'\\]"),
    (["--net-arch", "64", "x"], "--net-arch"),
    (["--net-arch"], "--net-arch \\[\\]"),
    (["--total-timesteps", "0"], "--total-timesteps 0"),
    (["--gamma", "1.5"], "--gamma 1.5"),
    (["--action-scale", "0"], "--action-scale 0.0"),
    (["--batch-size", "1"], "--batch-size 1"),
    (["--eval-copies", "0"], "--eval-copies 0"),
    (["--checkpoint-freq", "0"], "--checkpoint-freq 0"),
    (["--max-minutes", "-1"], "--max-minutes -1.0"),
    (["--clip-range", "inf"], "--clip-range inf"),
    (["--override", "dt=-1"], "dt must be"),
    (["--override", "nonsense=1"], "unknown SyncConfig key"),
    (["--scenario", "nope"], "unknown scenario"),
    (["--seed", "100000000"], "--seed 100000000: .*held-out"),
    (["--error-scaling", "--error-gain", "0"], "--error-gain 0.0"),
    (["--error-scaling", "--error-rate-time", "-1"], "--error-rate-time -1.0"),
    (["--error-scaling", "--error-scale-cap", "0"], "--error-scale-cap 0.0"),
    (["--error-scaling", "--error-level-low", "0.5"], "--error-level-low 0.5"),
    (["--error-scaling", "--pretrain", "diff", "--pretrain-steps", "0"], "--pretrain-steps 0"),
    (["--error-scaling", "--pretrain", "diff", "--pretrain-rounds", "0"], "--pretrain-rounds 0"),
    (["--error-scaling", "--pretrain", "diff", "--pretrain-epochs", "0"], "--pretrain-epochs 0"),
    (["--pretrain", "diff"], "needs --error-scaling"),
    (["--residual", "lqr"], "--residual 'lqr': must be one of"),
    (["--scenario", "paper_leaderless", "--residual", "slew_tuned"], "--residual 'slew_tuned' needs the gains"),
    (["--error-scaling", "--pretrain", "diff", "--residual", "paper"], "the clone learns the expert's action"),
    (["--anchor-coef", "-1"], "--anchor-coef -1.0"),
    (["--anchor-coef", "nan"], "--anchor-coef nan"),
    (["--recurrent", "--anchor-coef", "1"], "the anchor is for the MLP policy, not --recurrent"),
]


@pytest.mark.parametrize("flags,match", BAD_PPO)
def test_bad_ppo_arguments_fail_before_any_folder(tmp_path: Path, flags, match, capsys) -> None:
    # on the command line: a usage error naming the flag (exit status 2), no traceback
    with pytest.raises(SystemExit) as e:
        ppo.main([*TINY, *flags, "--runs-root", str(tmp_path / "runs")])
    assert e.value.code == 2 and re.search(match, capsys.readouterr().err), match
    assert not (tmp_path / "runs").exists()
    # from Python: the same check raises
    args = cli.parse_args(ppo.Args, [*TINY, *flags, "--runs-root", str(tmp_path / "runs")], "x")
    with pytest.raises((ValueError, TypeError), match=match):
        ppo.train(args)
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize(
    "flags,match",
    [
        (["--tau", "0"], "--tau 0.0"),
        (["--buffer-size", "0"], "--buffer-size 0"),
        (["--gradient-steps", "0"], "--gradient-steps 0"),
    ],
)
def test_bad_sac_arguments_fail_before_any_folder(tmp_path: Path, flags, match, capsys) -> None:
    with pytest.raises(SystemExit) as e:
        sac.main(["--progress-bar", "false", *flags, "--runs-root", str(tmp_path / "runs")])
    assert e.value.code == 2 and re.search(match, capsys.readouterr().err), match
    assert not (tmp_path / "runs").exists()


def test_every_bad_flag_is_listed_at_once(tmp_path: Path, capsys) -> None:
    args = cli.parse_args(
        ppo.Args, ["--n-copies", "0", "--seed", "-1", "--gamma", "0", "--runs-root", str(tmp_path)], "x"
    )
    with pytest.raises(ValueError) as e:
        ppo.train(args)
    msg = str(e.value)
    assert "--n-copies 0" in msg and "--seed -1" in msg and "--gamma 0.0" in msg
    with pytest.raises(SystemExit):  # the command line: one usage error listing them all
        ppo.main(["--error-gain", "-1", "--pretrain", "bc", "--runs-root", str(tmp_path)])
    msg = capsys.readouterr().err
    assert "--error-gain -1.0" in msg and "--pretrain 'bc': must be one of" in msg and "--error-scaling" in msg
    assert not any(tmp_path.iterdir())


def test_atomic_write_replaces_whole_files_or_nothing(tmp_path: Path) -> None:
    target = tmp_path / "a.json"
    atomic.write_atomic(target, lambda fh: fh.write("old"))
    with pytest.raises(RuntimeError):
        atomic.write_atomic(target, lambda fh: (fh.write("half"), (_ for _ in ()).throw(RuntimeError("boom"))))
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]
    with pytest.raises(FileExistsError):
        atomic.write_atomic(target, lambda fh: fh.write("new"), overwrite=False)
    atomic.write_atomic(target, lambda fh: fh.write("new"))
    assert target.read_text() == "new"


_SLOW_SAVE = """
import sys, time
from train.atomic import save_atomic
src, dst = sys.argv[1], sys.argv[2]
data = open(src, "rb").read()
def slow(path):
    with open(path, "wb") as fh:
        fh.write(data[: len(data) // 2]); fh.flush()
        print("half", flush=True)
        time.sleep(60)
        fh.write(data[len(data) // 2 :])
save_atomic(dst, slow)
"""


@pytest.mark.slow
def test_kill_during_checkpoint_save_then_resume(tmp_path: Path) -> None:
    """A tiny run; a checkpoint save killed half-way (SIGKILL) leaves no ckpt file; a truncated zip (what
    a plain, non-atomic save leaves) is skipped with a warning and resume uses the newest valid one."""
    run = ppo.main([*TINY, "--total-timesteps", "192", "--run-dir", str(tmp_path / "run")])
    ck = run / "checkpoints"
    good = ck / "ckpt_192_steps.zip"
    assert good.is_file() and common.checkpoint_problem(good) is None
    # 1) killed mid-save through train.atomic: the checkpoint never appears
    proc = subprocess.Popen(
        [sys.executable, "-c", _SLOW_SAVE, str(good), str(ck / "ckpt_288_steps.zip")],
        stdout=subprocess.PIPE,
        cwd=Path(__file__).resolve().parents[1],
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])},
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == b"half"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert not (ck / "ckpt_288_steps.zip").exists()
    assert common.latest_checkpoint(run)[0] == good  # the leftover temp file is ignored
    # 2) a truncated newest checkpoint: skipped with a warning
    data = good.read_bytes()
    (ck / "ckpt_384_steps.zip").write_bytes(data[: len(data) // 2])
    with pytest.warns(UserWarning, match="skipping corrupt checkpoint .*ckpt_384_steps"):
        run2 = ppo.main(
            [
                "--resume",
                str(run),
                "--total-timesteps",
                "288",
                "--progress-bar",
                "false",
                "--run-dir",
                str(tmp_path / "r2"),
            ]
        )
    assert common.read_config_json(run2)["resumed_from"]["timesteps"] == 192
    assert (run2 / "final_model.zip").is_file()
    t0 = time.time()
    assert common.checkpoint_problem(ck / "ckpt_384_steps.zip") is not None and time.time() - t0 < 5


def test_resume_with_conflicting_flags_is_an_error_listing_them(tmp_path: Path) -> None:
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    import json

    saved = {**{k: v for k, v in vars(ppo.Args()).items()}, "seed": 3, "n_copies": 2}
    (run / "config.json").write_text(json.dumps({"algo": "ppo", "args": saved, "sync_config": {}}))
    with pytest.raises(ValueError) as e:
        ppo.main(["--resume", str(run), "--seed", "4", "--learning-rate", "0.001", "--runs-root", str(tmp_path / "x")])
    msg = str(e.value)
    assert "--seed 4 (run: 3)" in msg and "--learning-rate 0.001" in msg
    assert not (tmp_path / "x").exists()
