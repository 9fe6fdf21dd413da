"""Every stage the step runs has a reference test: a stage added to ``pipeline._step`` or
``pipeline._observe`` without an entry here (and the test it names) fails this test."""

from __future__ import annotations

import ast
import inspect
import re
from pathlib import Path

from quatsync_env import pipeline
from quatsync_env._jit import rows

TESTS = Path(__file__).parent

REFERENCES = {
    "command": ["test_dynamics.py::test_simulator_applies_max_torque_times_clipped_action",
                "test_pipeline.py::test_step_matches_the_numpy_oracle_over_many_steps"],
    "actuator": ["test_pipeline.py::test_step_matches_the_numpy_oracle_over_many_steps"],
    "actuator_lag": ["test_actuator_lag.py::test_lagged_torque_and_rate_follow_the_closed_form"],
    "disturbance": ["test_channel.py::test_disturbance_torques_enter_the_dynamics_but_not_the_effort_term",
                    "test_physics_reliability.py::test_terminated_copy_coasts_without_its_disturbance"],
    "transition": ["test_pipeline.py::test_adaptive_substeps_match_the_oracle_from_fast_spinning_states"],
    "measure": ["test_pipeline.py::test_step_matches_the_numpy_oracle_over_many_steps"],
    "reference_stage": ["test_pipeline.py::test_step_matches_the_numpy_oracle_over_many_steps"],
    "channel": ["test_channel.py::test_delayed_neighbours_match_a_queue",
                "test_channel.py::test_lossy_and_jittered_slots_hold_past_reports_as_old_as_observed"],
    "channel_reset": ["test_channel.py::test_delayed_neighbours_match_a_queue"],
    "observe_stage": ["test_pipeline.py::test_step_matches_the_numpy_oracle_over_many_steps"],
    "reward_stage": ["test_pipeline.py::test_step_matches_the_numpy_oracle_over_many_steps"],
    "metrics_stage": ["test_pipeline.py::test_step_matches_the_numpy_oracle_over_many_steps"],
}  # fmt: skip
"""Each stage the compiled step calls -> the tests that check it against an independent reference."""


def _stages() -> set[str]:
    """The module-level functions that ``pipeline._step`` and ``pipeline._observe`` call, except the
    containers' constructors (and ``rows``, which builds a container from an array's rows)."""
    names: set[str] = set()
    for kernel in (pipeline._step, pipeline._observe):
        tree = ast.parse(inspect.getsource(kernel.py_func if hasattr(kernel, "py_func") else kernel))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
                obj = getattr(pipeline, node.func.id, None)
                if obj is None or isinstance(obj, type) or obj is rows:
                    continue
                if node.func.id not in ("range", "max", "min"):
                    names.add(node.func.id)
    return names


def test_every_stage_of_the_step_has_a_reference_test() -> None:
    stages = _stages()
    assert {"command", "actuator", "actuator_lag", "transition", "observe_stage"} <= stages  # the parser works
    missing = sorted(stages - set(REFERENCES))
    assert not missing, f"stages without a reference test (add one and list it in REFERENCES): {missing}"
    assert not sorted(set(REFERENCES) - stages), "REFERENCES names a stage the step no longer runs"
    for stage, refs in REFERENCES.items():
        for ref in refs:
            file, name = ref.split("::")
            text = (TESTS / file).read_text()
            assert re.search(rf"^def {name}\(", text, re.M), f"{stage}: {ref} does not exist"
