"""train.compare: rows, ranking, identical initial conditions across policies, scenario choice."""

from __future__ import annotations

import json

import numpy as np
import pytest

from quatsync_env.scenarios import paper_leader_follower
from train import compare
from train import evaluate as ev


def _args(**kw):
    base = dict(episodes=3, reps=50, plots=False)
    base.update(kw)
    return compare.Args(**base)


def test_scenario_rows_score_rank_and_labels():
    from quatsync_env.scenarios import default_training

    cfg = default_training(n_agents=4, max_steps=60)
    rows, series = compare.evaluate_scenario(cfg, {}, {}, _args())
    by = {r["policy"]: r for r in rows}
    assert set(by) == {compare.BASELINE, compare.DIFF_RAW, compare.DIFF_LP, compare.RATE, compare.ZERO}
    assert by[compare.BASELINE]["score"] == 1.0 and by[compare.ZERO]["score"] == 0.0
    assert by[compare.ZERO]["mean_effort"] == 0.0 and by[compare.ZERO]["mean_saturation"] == 0.0
    assert [r["rank"] for r in rows] == [1, 2, 3, 4, 5]
    assert rows == ev.rank(list(rows))  # already in ranking order
    assert series[compare.BASELINE]["error_deg"].shape == (3, 61)
    table = compare.markdown_table(rows)
    assert len(table.splitlines()) == 2 + 5 and "| rank | policy |" in table


def test_every_policy_sees_the_same_initial_conditions():
    cfg = paper_leader_follower(n_agents=4, max_steps=3, init_quat=None, init_omega=None, quat_d=None)
    _, series = compare.evaluate_scenario(cfg, {}, {}, _args())
    first = {name: s["error_deg"][:, 0] for name, s in series.items()}
    ref = first[compare.BASELINE]
    for name, e0 in first.items():
        np.testing.assert_array_equal(e0, ref, err_msg=name)  # the rate reference's copy included


def test_evaluation_config_drops_training_only_keys():
    meta = {"args": {"scenario": "default", "override": ["max_steps=1000", "w_precision=1", "n_agents=5"]}}
    assert compare.evaluation_config(meta) == ("default", ["n_agents=5"])


def test_recipe_key_pools_seeds_only():
    a = {"algo": "ppo", "args": {"seed": 1, "run_dir": "x", "gamma": 0.99}}
    b = {"algo": "ppo", "args": {"seed": 2, "run_dir": "y", "gamma": 0.99}}
    c = {"algo": "ppo", "args": {"seed": 1, "run_dir": "z", "gamma": 0.995}}
    assert compare.recipe_key(a) == compare.recipe_key(b) != compare.recipe_key(c)
    assert compare.recipe_label(c) == "ppo (gamma=0.995)"


def test_comparison_seed_must_not_overlap_training_streams():
    meta = {"args": {"seed": 1, "n_copies": 16, "eval_copies": 4}}
    compare.check_held_out(meta, ev.EVAL_SEED, 100, "run")
    with pytest.raises(ValueError, match="overlaps the generator seeds"):
        compare.check_held_out(meta, 10, 100, "run")
    with pytest.raises(ValueError, match="overlaps"):
        compare.check_held_out(meta, 1_000_003 + 1, 1, "run")  # the run's periodic evaluation streams


def test_end_to_end_without_models(tmp_path):
    out = compare.main(
        [
            "--override",
            "n_agents=3",
            "max_steps=20",
            "--episodes",
            "2",
            "--reps",
            "20",
            "--out-dir",
            str(tmp_path / "r"),
        ]
    )
    for name in ("results.md", "results.csv", "results.json", "trajectories.png", "success.png"):
        assert (out / name).stat().st_size > 0, name
    tables = json.loads((out / "results.json").read_text())["tables"]
    assert list(tables) == ["default n_agents=3 max_steps=20"]
    with pytest.raises(FileExistsError):
        compare.main(["--episodes", "2", "--out-dir", str(out)])
