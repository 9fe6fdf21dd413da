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
    untuned_slew = compare.SLEW + " (untuned)"  # a config with overrides has no tuned gains
    untuned_reg = compare.REGULATION + " (untuned)"
    laws = {compare.BASELINE, compare.DIFF_RAW, compare.DIFF_LP, compare.RATE, untuned_slew, untuned_reg, compare.ZERO}
    assert set(by) == laws | {compare.LIMIT}
    assert by[compare.BASELINE]["score"] == 1.0 and by[compare.ZERO]["score"] == 0.0
    assert by[compare.ZERO]["mean_effort"] == 0.0 and by[compare.ZERO]["mean_saturation"] == 0.0
    assert rows[0]["policy"] == compare.LIMIT and rows[0]["rank"] == "-"  # the bound first, unranked
    assert [r["rank"] for r in rows[1:]] == [1, 2, 3, 4, 5, 6, 7]
    assert rows[1:] == ev.rank(list(rows[1:]))  # already in ranking order
    assert series[compare.BASELINE]["error_deg"].shape == (3, 61)
    table = compare.markdown_table(rows)
    assert len(table.splitlines()) == 2 + 8 and "| rank | policy |" in table


def test_tuned_rows_appear_on_a_named_scenario_beside_the_untuned_ones(monkeypatch):
    from baselines import tuned

    entry = {"params": {"k_q": 1.0, "k_w": 0.3}, "budget": {"trials": 2, "episodes": 3}}
    monkeypatch.setattr(tuned, "tuned_entry", lambda law, scen: entry if (law, scen) == ("diff_raw", "x") else None)
    from quatsync_env.scenarios import default_training

    cfg = default_training(n_agents=3, max_steps=20)
    pols = compare._analytic_policies(cfg, 2, _args(), "x")
    assert compare.DIFF_RAW in pols and compare.DIFF_RAW + compare.TUNED in pols
    pol = pols[compare.DIFF_RAW + compare.TUNED][0]
    assert pol.gains.k_q == 1.0 and pol.k_w == 0.3
    assert "tuned: k_q 1, k_w 0.3" in pols[compare.DIFF_RAW + compare.TUNED][2]
    assert compare.DIFF_RAW + compare.TUNED not in compare._analytic_policies(cfg, 2, _args(include_tuned=False), "x")


def test_the_plant_limit_is_below_every_policys_time_on_every_held_out_episode():
    """The lower bound of baselines.plant_limit against the fastest laws, episode by episode (held-out seeds)."""
    from baselines.tuned import make_law
    from quatsync_env.scenarios import make_scenario

    for scen, laws in (("default", ("diff_raw", "slew")), ("default_leader_follower", ("diff_raw",))):
        cfg = make_scenario(scen, max_steps=1600)
        row, per = compare.limit_row(cfg, 6, ev.EVAL_SEED, 10)
        assert 0.1 < row["median_time_to_1deg_s"] < 1.0  # the plant allows well under a second
        for law in laws:
            fast = {"k_q": 4.0, "k_w": 0.5} if law == "diff_raw" else {"k_e": 15.0, "a_c": 5.0, "k_w": 40.0}
            if cfg.leader_follower and law == "diff_raw":
                fast["k_1"] = 4.0
            res = ev.rollout(make_law(law, cfg, fast, n_envs=6), cfg, 6, ev.EVAL_SEED)
            for thr in ("1deg", "0.1deg"):
                t, lim = res[f"time_to_{thr}_s"], per[f"time_to_{thr}_s"]
                assert np.all(t >= lim), (scen, law, thr, t, lim)
            assert np.isfinite(res["time_to_1deg_s"]).sum() >= 4  # the comparison is not vacuous


def test_every_policy_sees_the_same_initial_conditions():
    cfg = paper_leader_follower(n_agents=4, max_steps=3, init_quat=None, init_omega=None, quat_d=None)
    _, series = compare.evaluate_scenario(cfg, {}, {}, _args())
    first = {name: s["error_deg"][:, 0] for name, s in series.items() if name != compare.LIMIT}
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


def test_model_specs():
    assert compare.model_spec("runs/a", "best") == ("runs/a", "best")
    assert compare.model_spec("runs/a::pretrained", "best") == ("runs/a", "pretrained")
    with pytest.raises(ValueError, match="must be one of"):
        compare.model_spec("runs/a::worst", "best")


def test_runs_saved_before_an_option_existed_pool_with_runs_at_its_default():
    old = {"algo": "ppo", "args": {"seed": 1, "gamma": 0.99}}  # no "pretrain" key: saved before it existed
    new = {"algo": "ppo", "args": {"seed": 2, "gamma": 0.99, "pretrain": None}}
    assert compare.recipe_key(old) == compare.recipe_key(new)


def test_two_recipes_with_one_label_stay_two_rows(tmp_path):
    import json as js

    for name, extra in (("a", {}), ("b", {"eval_override": ["x=1"]})):  # eval_override is not in the label
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(js.dumps({"algo": "ppo", "args": {"seed": 1, **extra}, "sync_config": {}}))
    _, per, labels = compare.plan(compare.Args(models=[str(tmp_path / "a"), str(tmp_path / "b")], scenario=["default"]))
    assert len(set(labels.values())) == 2
