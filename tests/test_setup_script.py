"""scripts/setup.sh installs what each command needs: the main job the train extra only, the tests every
extra but rllib (which needs its own venv), .venv-rllib the rllib extra with train and dev."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _extras() -> dict[str, set[str]]:
    text = (ROOT / "scripts" / "setup.sh").read_text()
    return {
        m[0]: set(m[2].split(",")) for m in re.findall(r"^\s+(\w+)\) venv=([.\w-]+); extras=\"([\w,]+)\"", text, re.M)
    }


def test_each_setup_installs_what_its_command_needs():
    declared = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"])
    extras = _extras()
    assert extras["main"] == {"train"}  # python -m train.main: SB3, torch, rliable
    assert extras["test"] == declared - {"rllib"}  # every test's extra (rllib: tests/test_rllib.py in .venv-rllib)
    assert extras["rllib"] == {"rllib", "train", "dev"}
    assert "setup.sh test" in (ROOT / "scripts" / "test.sh").read_text()
    assert re.search(r"^bash scripts/setup.sh$", (ROOT / "scripts" / "main.sh").read_text(), re.M)


def test_warm_kernels_runs_every_law_that_applies(capsys):
    """The set-up's last step (scripts/warm_kernels.py): one action of every tuned law in both modes, skipping
    the laws a mode does not define (the rate feed-forward is leader-follower only), so the set-up finishes."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("warm_kernels", ROOT / "scripts" / "warm_kernels.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main()
    assert "numba kernels compiled and cached" in capsys.readouterr().err
