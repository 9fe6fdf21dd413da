"""train.crossover: the bracket logic and a tiny end-to-end run."""

from __future__ import annotations

import json

import pytest

from train import crossover as xo


def _row(std, lo, hi):
    return {"measurement_noise_std": std, f"paper_vs_{xo.RAW}": {"median_log10_ratio": (lo + hi) / 2, "ci": (lo, hi)}}


def test_crossover_brackets_the_first_significant_win():
    rows = [_row(0.0, 2.0, 3.0), _row(0.01, 0.5, 1.0), _row(0.02, -0.2, 0.3), _row(0.04, -1.0, -0.1)]
    assert xo.crossover(rows, xo.RAW) == {"paper_wins_from": 0.04, "other_wins_up_to": 0.01}
    never = [_row(0.0, 1.0, 2.0), _row(0.1, 0.1, 0.5)]
    assert xo.crossover(never, xo.RAW) == {"paper_wins_from": None, "other_wins_up_to": 0.1}


def test_bad_values_are_refused_before_any_rollout(tmp_path):
    with pytest.raises(ValueError, match="--noise values must be numbers"):
        xo.main(["--noise", "abc", "--out-dir", str(tmp_path / "x")])
    with pytest.raises(ValueError, match="--dts values must be finite and > 0"):
        xo.main(["--dts", "0", "--out-dir", str(tmp_path / "x")])
    assert not (tmp_path / "x").exists()


def test_tiny_end_to_end(tmp_path):
    out = xo.main(
        [
            "--scenario", "default", "--override", "n_agents=3", "max_steps=50",
            "--noise", "0", "0.05", "--dts", "0.01", "0.02", "--episodes", "3", "--reps", "50",
            "--out-dir", str(tmp_path / "x"),
        ]
    )  # fmt: skip
    data = json.loads((out / "crossover.json").read_text())["results"]["default"]
    assert [r["measurement_noise_std"] for r in data["noise"]] == [0.0, 0.05]
    assert set(data["noise"][0]["policies"]) == {xo.PAPER, xo.RAW, xo.LOWPASS}
    assert set(data["crossover"]) == {xo.RAW, xo.LOWPASS}
    assert (out / "crossover.png").stat().st_size > 0 and "### `default`" in (out / "crossover.md").read_text()
