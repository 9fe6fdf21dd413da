"""The comparison's figures: short distinct labels (a legend of the learned recipes under the axes), learning
curves on a linear axis that name the reward they plot."""

from __future__ import annotations

import json

import numpy as np
import pytest

from train import compare_report as cr

LEARNED = "ppo (w_precision=1, total_timesteps=1000000, error_scaling, residual=slew_tuned, log_std_init=-2.0)"


def test_short_labels_are_distinct_and_name_the_analytic_rows():
    rows = [
        "velocity-free slew law (saturation-aware), tuned",
        LEARNED,
        LEARNED + " #2",
        "velocity-free, paper (eqs. 16/40)",
        "zero torque (floor)",
    ]
    labels = cr.short_labels(rows)
    assert labels == {
        rows[0]: "slew, tuned",
        rows[1]: "learned 1",
        rows[2]: "learned 2",
        rows[3]: "paper",
        rows[4]: "zero torque",
    }
    assert len(set(labels.values())) == len(rows)


def test_learning_curves_are_linear_and_name_the_reward(tmp_path, monkeypatch):
    run = tmp_path / "ppo__default+w_precision=1__3__20261218-120000"
    (run / "eval").mkdir(parents=True)
    cfg = {"dt": 0.01, "max_steps": 1000, "w_precision": 1.0}
    (run / "config.json").write_text(json.dumps({"algo": "ppo", "args": {}, "sync_config": cfg}))
    np.savez(
        run / "eval" / "evaluations.npz", timesteps=np.array([1e5, 2e5]), results=np.array([[-150.0, -90], [-3, -2]])
    )
    curves = cr.learning_curves([str(run)])
    assert curves[0]["reward"] == "the paper's quadratic reward + precision term (w_precision=1), 10 s episodes"
    tables = {"default": [{"policy": LEARNED, "note": f"1 seed(s): {run.name}"}]}
    seen = {}
    import matplotlib.figure

    save = matplotlib.figure.Figure.savefig

    def spy(fig, *a, **k):
        ax = fig.axes[0]
        seen.update(
            yscale=ax.get_yscale(),
            title=ax.get_title(),
            legend=[t.get_text() for t in ax.get_legend().get_texts()],
            recipes=[t.get_text() for t in fig.texts],
        )
        return save(fig, *a, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    cr.plot_learning_curves(curves, tmp_path / "learning_curves.png", tables)
    assert (tmp_path / "learning_curves.png").is_file()
    assert seen["yscale"] == "linear" and "precision term (w_precision=1)" in seen["title"]
    assert seen["legend"] == ["learned 1, seed 3"]
    assert any(t.startswith("learned 1: ppo (w_precision=1") for t in seen["recipes"])
    with pytest.raises(FileExistsError):  # never overwritten
        cr.plot_learning_curves(curves, tmp_path / "learning_curves.png", tables)


def test_row_labels_carry_the_recipe_not_the_wall_time_cap():
    from train.compare import recipe_key, recipe_label

    meta = {"algo": "ppo", "args": {"max_minutes": 10.0, "error_scaling": True, "override": ["w_precision=1"]}}
    assert recipe_label(meta) == "ppo (error_scaling, w_precision=1)"
    other = {"algo": "ppo", "args": {**meta["args"], "max_minutes": 3.0}}
    assert recipe_key(meta) != recipe_key(other)  # a cap that may have cut the run still keeps two rows apart
