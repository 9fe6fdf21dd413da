"""Every results table of README.md and docs/*.md is generated from a results file in docs/results/
(``python scripts/results_tables.py --write``) and says where that file came from."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("results_tables", ROOT / "scripts" / "results_tables.py")
rt = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = rt  # its dataclasses look their module up
spec.loader.exec_module(rt)


def test_every_marked_table_equals_its_generated_source():
    assert rt.stale() == [], "run: python scripts/results_tables.py --write"


def test_the_readme_holds_the_tables_and_a_changed_cell_is_caught():
    readme = ROOT / "README.md"
    text = readme.read_text()
    names = [n for n, _, _ in rt.blocks(readme)]
    assert {"default", "default_leader_follower", "hard_scenarios", "main_job"} <= set(names)
    # one number edited by hand (the first-ranked law's median time to 1 deg on the default scenario) is stale
    row = next(line for line in text.splitlines() if line.startswith("| 1 | independent regulation"))
    cells = row.split(" | ")  # rank, policy, success 1 deg, success 0.1 deg, median time to 1 deg, ...
    cells[4] = f"{float(cells[4]) + 0.01:.2f}"
    edited = text.replace(row, " | ".join(cells), 1)
    assert edited != text
    assert [n for n, old, new in rt.blocks(readme, edited) if old != new] == ["default"]


def test_results_files_record_their_provenance_and_are_used():
    used = {f for t in rt.TABLES.values() for f in t.files}
    files = {p.name for p in rt.RESULTS.glob("*.json")}
    assert files == used, f"results files no table reads: {sorted(files - used)}; missing: {sorted(used - files)}"
    for name in files:
        prov = rt.load(name)["provenance"]
        assert prov["commit"] and prov["machine"] and prov["date"].startswith("20") and prov["command"], name


def test_unknown_table_name_and_missing_provenance_are_clear_errors(tmp_path, monkeypatch):
    with pytest.raises(KeyError, match="unknown results table 'nope'"):
        rt.render("nope", ROOT / "README.md")
    (tmp_path / "bare.json").write_text(json.dumps({"tables": {}}))
    monkeypatch.setattr(rt, "RESULTS", tmp_path)
    with pytest.raises(ValueError, match=r"bare.json: its provenance lacks \['commit', 'machine', 'date', 'command'\]"):
        rt.load("bare.json")


def test_compare_records_commit_machine_date_and_command():
    from train.compare_report import provenance

    prov = provenance()
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    if head.returncode == 0:
        assert prov["commit"].split("-")[0] == head.stdout.strip()
    assert set(prov) == {"commit", "machine", "date", "command"}
    assert "cores" in prov["machine"] and prov["date"].endswith("UTC")


def test_every_results_json_the_comparison_writes_holds_its_provenance(tmp_path):
    import dataclasses

    from train.compare_report import write_outputs

    @dataclasses.dataclass
    class Args:
        episodes: int = 1
        seed: int = 10**9

    write_outputs(tmp_path, Args(), {}, {}, [])
    prov = json.loads((tmp_path / "results.json").read_text())["provenance"]
    assert set(prov) == {"commit", "machine", "date", "command"}
