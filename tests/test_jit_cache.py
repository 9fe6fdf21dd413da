"""The compile cache of the step follows the source of every module the kernel calls.

numba's own ``cache=True`` checks only the file that defines a function, so an edit to a stage in
another module (a ``git pull``, a revert) would keep running the previously compiled physics.
:mod:`quatsync_env._jit` folds a hash of the defining module and every package module it imports into
the cache's source stamp. The test runs a copy of the package in a subprocess (its own in-tree cache),
edits the kinetic energy in ``dynamics.py`` of the copy and checks that the next run sees the edit.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import quatsync_env
from quatsync_env import _jit

pytestmark = pytest.mark.skipif(not _jit.COMPILED, reason="the compile cache exists only with numba enabled")

PROBE = """
import json, sys
import numpy as np
import quatsync_env
from quatsync_env import SyncConfig, pipeline
from quatsync_env.core import Simulator

sim = Simulator(SyncConfig(n_agents=3, graph="path"), n_envs=1)
sim.reset(seed=0)
_, _, _, info = sim.step(np.full((1, 3, 3), 0.5))
stats = pipeline._step.stats
print(json.dumps({
    "file": quatsync_env.__file__,
    "kinetic": float(info["reward_kinetic"].sum()),
    "hits": sum(stats.cache_hits.values()),
    "misses": sum(stats.cache_misses.values()),
}))
"""


def _run(root: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}  # the copy's in-tree cache
    env["PYTHONPATH"] = str(root)
    out = subprocess.run(
        [sys.executable, "-c", PROBE], cwd=root, env=env, capture_output=True, text=True, timeout=600, check=False
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_edit_of_a_stage_in_another_module_is_compiled(tmp_path: Path) -> None:
    src = Path(quatsync_env.__file__).parent
    pkg = tmp_path / "quatsync_env"
    shutil.copytree(src, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    first = _run(tmp_path)
    assert Path(first["file"]).parent == pkg, first["file"]  # the copy, not the installed package
    assert first["misses"] == 1 and first["kinetic"] != 0.0
    again = _run(tmp_path)
    assert again["hits"] == 1 and again["misses"] == 0, again  # unchanged source: loaded, not compiled
    assert again["kinetic"] == first["kinetic"]

    dyn = pkg / "dynamics.py"
    text = dyn.read_text()
    old = "return 0.5 * (w0 * j0 + w1 * j1 + w2 * j2)"
    assert text.count(old) == 1
    dyn.write_text(text.replace(old, "return 2.0 * 0.5 * (w0 * j0 + w1 * j1 + w2 * j2)"))
    edited = _run(tmp_path)
    assert edited["misses"] == 1, edited  # recompiled, not loaded from the stale cache
    assert edited["kinetic"] == pytest.approx(2.0 * first["kinetic"], rel=1e-12)

    dyn.write_text(text)  # a revert: the physics of the original source again
    reverted = _run(tmp_path)
    assert reverted["kinetic"] == first["kinetic"]


def test_every_compiled_function_carries_the_source_closure_stamp() -> None:
    """The kernels' caches are the closure-stamped ones (a numba upgrade that stops honouring the
    replaced cache would fail here before any stale physics could run)."""
    from quatsync_env import channel, dynamics, pipeline, rewards

    files = {p.name for p in _jit.source_closure(pipeline.__file__)}
    assert {"pipeline.py", "dynamics.py", "channel.py", "rewards.py", "measurements.py", "layout.py", "so3.py"} <= files
    assert "config.py" not in files  # layout imports it only under TYPE_CHECKING
    kernels = (pipeline._step, pipeline._observe, dynamics.transition, channel.channel)
    for f in (*kernels, rewards.reward_stage):
        stamp = f._cache._impl.locator.get_source_stamp()
        assert stamp[-1] == _jit.source_hash(f.py_func.__code__.co_filename)
    # the hash moves with any module of the closure
    before = _jit.source_hash(pipeline.__file__)
    assert before == _jit.source_hash(pipeline.__file__)
    assert _jit.source_hash(dynamics.__file__) != before


def test_source_closure_follows_imports(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from . import a\n")
    (pkg / "a.py").write_text("from .b import f\nfrom . import c\nimport numpy\n")
    (pkg / "b.py").write_text("def f():\n    from .d import g\n    return g\n")
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .e import h\n")
    for name in ("d", "e"):
        (pkg / f"{name}.py").write_text("")
    assert [p.name for p in _jit.source_closure(pkg / "a.py")] == ["a.py", "b.py", "c.py", "d.py"]
    before = _jit.source_hash(pkg / "a.py")
    (pkg / "d.py").write_text("X = 1\n")
    after = _jit.source_hash(pkg / "a.py")
    assert after != before
    (pkg / "e.py").write_text("Y = 2\n")  # imported only under TYPE_CHECKING: no effect
    assert _jit.source_hash(pkg / "a.py") == after
