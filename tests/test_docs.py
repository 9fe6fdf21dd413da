"""The README and docs/ stay true: every Python code block runs, every ``python -m`` module they name has
a working ``--help``, every stated default of SyncConfig they quote matches the code, links resolve."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
BLOCK = re.compile(r"```(\w+)\n(.*?)```", re.S)


def _blocks(lang: str):
    for page in PAGES:
        for k, m in enumerate(BLOCK.finditer(page.read_text())):
            if m.group(1) == lang:
                yield pytest.param(m.group(2), id=f"{page.name}-{k}")


@pytest.mark.parametrize("code", list(_blocks("python")))
def test_python_blocks_run(code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # blocks that write files write them here
    exec(compile(code, "<doc block>", "exec"), {"__name__": "__doc_block__"})


def _modules() -> list[str]:
    mods = set()
    for page in PAGES:
        for m in BLOCK.finditer(page.read_text()):
            if m.group(1) in ("bash", "sh", "console"):
                mods.update(re.findall(r"python -m ([\w.]+)", m.group(2)))
    return sorted(mods)


RAY_MODULES = ("train.rllib", "train.rllib_bench")
"""Need the ``rllib`` extra, which lives in its own venv (Ray pins gymnasium 1.2): tests/test_rllib.py checks
their ``--help`` there."""


@pytest.mark.parametrize("module", [m for m in _modules() if m not in RAY_MODULES])
def test_named_commands_have_help(module):
    out = subprocess.run(
        [sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "usage" in out.stdout.lower()


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_relative_links_resolve():
    for page in PAGES:
        for target, anchor in re.findall(r"\]\(([^)#\s]*)(?:#([^)\s]*))?\)", page.read_text()):
            if "://" in target or target.startswith("mailto:"):
                continue
            path = page.parent / target if target else page
            assert path.exists(), f"{page.name} links to missing {target}"
            if anchor and path.suffix == ".md":
                heads = {_slug(h) for h in re.findall(r"^#+ (.*)$", path.read_text(), re.M)}
                assert anchor in heads, f"{page.name} links to {target or page.name}#{anchor}: no such heading"


def test_docs_never_point_at_internal_notes():
    for page in PAGES:
        assert "FACTS.md" not in page.read_text() and "../shared" not in page.read_text(), page.name


def test_documented_config_defaults_are_the_codes():
    import importlib.util

    spec = importlib.util.spec_from_file_location("config_table", ROOT / "scripts" / "config_table.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    text = (ROOT / "docs" / "environment.md").read_text()
    a, b = text.index(mod.BEGIN) + len(mod.BEGIN), text.index(mod.END)
    assert text[a:b].strip() == mod.table().strip(), "run: python scripts/config_table.py --write"


@pytest.mark.slow
def test_api_reference_builds(tmp_path):
    """``python scripts/api_docs.py DIR``: the API reference of every module (the README links it)."""
    out = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "api_docs.py"), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "Warning" not in out.stderr, out.stderr[-2000:]  # pdoc without warnings (api_docs.py makes them errors)
    hard = (tmp_path / "quatsync_env" / "hard_scenarios.html").read_text()
    docs_only = re.sub(r'<div class="pdoc-code codehilite">.*?</div>', "", hard, flags=re.S)  # not the source
    assert ":func:`" not in docs_only and 'href="scenarios.html#default_training"' in hard  # a role, rendered
    page = (tmp_path / "quatsync_env" / "config.html").read_text()
    assert "SyncConfig" in page and "w_precision" in page
    for mod in ("train/evaluate.html", "baselines/differentiated.html", "quatsync_env/core.html"):
        assert (tmp_path / mod).is_file(), mod


def test_list_scenarios_prints_plain_text():
    from train.cli import scenario_lines

    text = scenario_lines()
    assert "paper_leaderless:" in text and "reference_controller" in text
    assert not re.search(r":(func|class|mod|data|meth):`|``", text), text
