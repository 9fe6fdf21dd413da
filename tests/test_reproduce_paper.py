"""train.reproduce_paper at another control period: RK4 substeps of at most 0.01 s."""

from __future__ import annotations

import pytest

from train import common, reproduce_paper


@pytest.mark.parametrize(("dt", "n"), [(0.01, 1), (0.005, 1), (0.02, 2), (0.025, 3), (0.03, 3), (0.07, 7), (0.1, 10)])
def test_substeps_keep_each_rk4_step_at_most_10_ms(dt, n):
    assert common.substeps_for(dt) == n and dt / n <= 0.01 + 1e-15


def test_substeps_refuse_a_bad_period():
    with pytest.raises(ValueError, match="dt and max_substep must be positive"):
        common.substeps_for(0.0)


def test_reproduce_paper_at_dt_0025_uses_three_substeps(tmp_path):
    """dt = 0.025 s: 3 substeps of 0.0083 s (rounding dt / 0.01 half to even gave 2 of 0.0125 s)."""
    s = reproduce_paper.main(["--duration", "0.1", "--dt", "0.025", "--no-plots", "--out", str(tmp_path)])
    assert s["leaderless"]["rk4_substeps"] == 3 and s["leader_follower"]["rk4_substeps"] == 3
    assert s["leaderless"]["dt_s"] == 0.025
