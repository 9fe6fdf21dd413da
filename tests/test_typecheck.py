"""mypy finds no errors in the packages of ``[tool.mypy]`` (pyproject.toml): the type check that
``scripts/typecheck.sh`` runs, kept at zero by the test run (mypy comes with the dev extra)."""

from __future__ import annotations

import hashlib
import importlib.util
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _cache_dir() -> Path:
    """mypy's incremental cache, outside the tree: one per checkout and interpreter (their stubs differ), kept
    between runs (a cold check takes about 40 s on two cores, a warm one a few seconds)."""
    key = hashlib.sha1(f"{ROOT}\0{sys.prefix}".encode()).hexdigest()[:12]
    return Path(tempfile.gettempdir()) / f"quatsync-mypy-cache-{key}"


def test_mypy_finds_no_errors():
    if importlib.util.find_spec("mypy") is None:
        pytest.skip("mypy is not installed in this environment (it comes with the dev extra: pip install -e '.[dev]')")
    files = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["mypy"]["files"]
    assert files, "[tool.mypy] files names the packages to check"
    # no file arguments: mypy checks [tool.mypy] files, with its settings and overrides
    proc = subprocess.run(
        [sys.executable, "-m", "mypy", "--config-file", "pyproject.toml", "--cache-dir", str(_cache_dir())],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    errors = [line for line in proc.stdout.splitlines() if ": error:" in line]
    report = "\n".join(errors or [proc.stdout, proc.stderr])  # the errors, or all mypy said if it failed otherwise
    assert proc.returncode == 0 and not errors, f"mypy (exit {proc.returncode}) on {', '.join(files)}:\n{report}"
