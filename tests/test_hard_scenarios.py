"""The named hard scenarios and the cross-scenario summary of ``python -m train.hard_scenarios``."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quatsync_env import scenarios
from quatsync_env.core import Simulator
from quatsync_env.hard_scenarios import HARD_SCENARIOS


def test_each_hard_scenario_changes_the_default_as_documented() -> None:
    base = scenarios.default_training()
    got = {name: scenarios.make_scenario(name) for name in HARD_SCENARIOS}
    assert got["coarse_sampling"].dt == 0.05 and got["coarse_sampling"].dt / got["coarse_sampling"].substeps == 0.01
    assert got["delayed_links"].link_delay == 10
    assert got["lossy_links"].link_loss == 0.5 and got["lossy_links"].observe_link_age
    assert got["ring"].graph_obj.n_edges == 10 and not got["ring"].graph_obj.is_tree
    assert got["rotating_reference"].leader_follower and got["rotating_reference"].quat_d_rate[2] == 0.05
    assert got["disturbed_weak_actuators"].max_torque == 0.02
    assert np.linalg.norm(got["disturbed_weak_actuators"].disturbance_torque) == pytest.approx(2.69e-3, rel=1e-2)
    assert got["noisy_biased_sensors"].measurement_bias_std == 0.003
    for name, cfg in got.items():
        assert cfg.n_agents == base.n_agents and cfg.horizon * cfg.dt == pytest.approx(40.0), name
        sim = Simulator(cfg, 2)
        sim.reset(seed=0)
        sim.step(np.zeros((2, 10, 3)))  # every scenario steps
    assert scenarios.make_scenario("delayed_links", link_delay=3).link_delay == 3  # overrides apply


def test_summary_table_has_a_row_per_scenario_and_a_column_per_policy() -> None:
    from train.hard_scenarios import summary

    law = "velocity-free, paper (eqs. 16/40)"

    def row(policy, s1, s01, t1, steady):
        return {
            "policy": policy,
            "success_1deg": s1,
            "success_0.1deg": s01,
            "median_time_to_1deg_s": t1,
            "median_steady_error_deg": steady,
        }

    rows = lambda s, t, f: [row(law, s, s, t, f)]  # noqa: E731
    learned = row("ppo (w_precision=1, pretrain=diff) #2", 0.5, 0.25, 3.0, 1.0)
    clone = dict(learned, policy="ppo (w_precision=1) [pretrained] #3")
    limit = {
        "policy": "plant limit (lower bound on the time, not a policy)",
        "kind": "bound",
        "median_time_to_1deg_s": 0.26,
    }
    ring = [limit, *rows(0.6, math.inf, 36.0), learned, clone]
    text = summary({"default": rows(1.0, 19.0, 0.01), "ring": ring, "delayed_links": rows(0.0, math.inf, math.inf)})
    lines = text.splitlines()
    assert lines[0] == f"| scenario | {limit['policy']} | {law} | learned: clone (pretrained) | learned: ppo |"
    assert lines[2] == "| default | - | 100% / 100% / 19.0 s | - | - |"
    assert lines[3] == "| ring | 0.26 s | 60% / 60% / - | 50% / 25% / 3.0 s | 50% / 25% / 3.0 s |"
    assert lines[4] == "| delayed_links | - | diverged | - | - |"


def test_cli_refuses_unknown_scenarios() -> None:
    from train import hard_scenarios

    with pytest.raises(SystemExit) as e:
        hard_scenarios.main(["--scenarios", "ring", "moon"])
    assert e.value.code == 2
