"""The benchmark script (``python -m benchmarks.benchmark``): every row is measured; no timing is asserted."""

from __future__ import annotations

import pytest

from benchmarks import benchmark


def test_scale_case_that_fails_is_reported_as_skipped() -> None:
    """A size the simulator refuses comes back as ``skipped`` with the child's error, not as a crash."""
    out = benchmark.run_scale_case(0, budget=0.01, repeats=1, timeout=120)
    assert out["N"] == 0 and "n_agents" in out["skipped"]


def test_scale_case_over_its_time_limit_is_skipped() -> None:
    out = benchmark.run_scale_case(10, budget=0.01, repeats=1, timeout=0.01)
    assert out == {"N": 10, "skipped": "over the 0.01 s time limit"}


def test_scale_sizes_follow_the_flags() -> None:
    assert benchmark.scale_sizes(10**5, huge=False) == (10, 10_000, 100_000)
    assert benchmark.scale_sizes(10**6, huge=True) == (10, 10_000, 100_000, 1_000_000)
    assert benchmark.scale_sizes(10**4, huge=True) == (10, 10_000)


def test_bad_flags_are_usage_errors(capsys) -> None:
    with pytest.raises(SystemExit) as e:
        benchmark.main(["--budget", "0"])
    assert e.value.code == 2 and "--budget" in capsys.readouterr().err


@pytest.mark.slow
def test_benchmark_runs_and_reports_every_row() -> None:
    """A tiny-budget run of the benchmark: every row is measured (no timing is asserted)."""
    res = benchmark.run(budget=0.005, repeats=1, with_compile=False, record_seconds=0.4, scale=(10, 100))
    assert res["parallel_env_steps_per_s"] > 0 and res["gym_env_steps_per_s"] > 0
    assert res["vector_env_b64_agent_steps_per_s"] > 0 and res["ratios"]["vector_env_vs_core_b64"] > 0
    assert res["record_episode"]["frames"] == 10 and res["record_episode"]["cpu_s"] > 0  # 0.4 s at 25 fps
    for key in ("B1_N10", "B64_N10", "B1024_N10", "B100_N100", "B10_N1000"):
        assert res["core"][key]["agent_steps_per_s"] > 0
    assert res["memory_b4096_mb_tracemalloc"] > 0
    assert res["ratios"]["controller_vs_sim_step_b1024"] > 0
    assert [c["N"] for c in res["scale"]] == [10, 100]
    for c in res["scale"]:
        assert c["setup_s"] > 0 and c["memory_mb"] > 0 and c["ns_per_agent_step"] > 0
    assert res["ratios"]["scale_ns_vs_n10"]["10"] == 1.0
    md = benchmark.to_markdown(res)
    assert "| core Simulator" in md and "nproc" in md and "parallel_env env-steps/s / MPE2" in md
    assert "native Gymnasium vector env / bare core" in md and "record a 0.4 s episode at 25 fps" in md
    assert "act_batch / simulator step" in md and "| 100 | " in md
    assert "plain numpy" not in md
