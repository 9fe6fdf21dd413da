"""The analytic laws, and learned policies, on the named hard scenarios: ``python -m train.hard_scenarios``.

Runs :mod:`train.compare` on every scenario of :data:`quatsync_env.hard_scenarios.HARD_SCENARIOS`
(plus ``default`` as the reference point) with the same held-out initial conditions, the same
evaluation convention and the same rivals (the paper's law, eqs. (12), (16), (17), (40), the
differentiated laws, zero torque and the rate-feedback reference that observes omega). With
``--models RUN ...`` each trained run is compared on its own training scenario beside them (those
scenarios are not run a second time without it). Writes the compare results folder(s) and
``summary.md`` (in the first): one row per scenario, success at 1 deg and at 0.1 deg and the
median time to 1 deg per policy (the plant limit: its median lower bound on the time).

``--scenarios a b`` restricts the set; ``--episodes`` (default 100) sets the held-out episodes.
"""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path
from typing import Any

from quatsync_env.hard_scenarios import HARD_SCENARIOS

from . import atomic, cli, common, compare

ANALYTIC = (compare.BASELINE, compare.DIFF_RAW, compare.DIFF_LP, compare.RATE, compare.ZERO)
"""The analytic rows of a comparison, in the summary's column order."""


def column(policy: str) -> str:
    """The summary's column of a comparison row: analytic rows by name; a learned run's row (labelled by
    its recipe, ``#n`` when recipes repeat across scenarios) as ``learned: ALGO`` or ``learned: clone``."""
    if policy.startswith(ANALYTIC) or policy.startswith(compare.SLEW) or policy == compare.LIMIT:
        return policy
    name = re.sub(r" #\d+$", "", policy)
    return "learned: clone (pretrained)" if "[pretrained]" in name else "learned: " + name.split(" (")[0]


def cell(r: dict[str, Any]) -> str:
    """``success at 1 deg / success at 0.1 deg / median time to 1 deg`` of a comparison row."""
    if not math.isfinite(r["median_steady_error_deg"]):
        return "diverged"
    t = r["median_time_to_1deg_s"]
    return f"{100 * r['success_1deg']:.0f}% / {100 * r['success_0.1deg']:.0f}% / " + (
        f"{t:.1f} s" if math.isfinite(t) else "-"
    )


def summary(tables: dict[str, list[dict[str, Any]]]) -> str:
    """A cross-scenario table: per scenario, each policy's :func:`cell` (the plant limit: its median time)."""
    policies: list[str] = []
    for rows in tables.values():
        for r in rows:
            name = column(r["policy"])
            if name not in policies:
                policies.append(name)
    order = (compare.LIMIT, *ANALYTIC, compare.SLEW, "learned: clone")
    policies.sort(key=lambda p: next((k for k, o in enumerate(order) if p.startswith(o)), len(order)))
    head = "| scenario | " + " | ".join(policies) + " |"
    lines = [head, "|" + "---|" * (len(policies) + 1)]
    for title, rows in tables.items():
        cells = dict.fromkeys(policies, "-")
        for r in rows:
            name = column(r["policy"])
            if r.get("kind") == "bound":
                cells[name] = f"{r['median_time_to_1deg_s']:.2f} s"
                continue
            cells[name] = cell(r)
        lines.append(f"| {title} | " + " | ".join(cells[p] for p in policies) + " |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser(__name__, __doc__.splitlines()[0])
    p.add_argument("--scenarios", nargs="+", default=["default", *HARD_SCENARIOS], help="scenario names")
    p.add_argument("--models", nargs="*", default=[], help="run folders (RUN or RUN::best|final|pretrained)")
    p.add_argument("--episodes", type=int, default=100, help="held-out episodes per policy and scenario")
    p.add_argument("--out-root", default="results", help="parent of the results folder")
    p.add_argument(
        "--rate-reference",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="evaluate the rate-feedback reference (it measures omega)",
    )
    return p


def main(argv: list[str] | None = None) -> Path:
    p = build_parser()
    a = cli.parse(p, argv)
    known = set(HARD_SCENARIOS) | {"default"}
    bad = [s for s in a.scenarios if s not in known]
    if bad:
        p.error(f"unknown scenario(s) {bad}; expected some of {sorted(known)}")
    if a.episodes < 1:
        p.error(f"--episodes must be >= 1, got {a.episodes}")
    common_flags = ["--episodes", str(a.episodes), "--out-root", a.out_root]
    if not a.rate_reference:
        common_flags += ["--no-include-rate-reference"]
    tables: dict[str, list[dict[str, Any]]] = {}
    out: Path | None = None
    # runs on their own training scenarios, with the analytic rivals there (same held-out seeds)
    covered = set()
    if a.models:
        for m in a.models:
            covered.add(compare.evaluation_config(common.read_config_json(common.model_spec(m)[0]))[0])
        args = compare.cli.parse_args(compare.Args, ["--models", *a.models, *common_flags], compare.__doc__)
        out, t = compare.run(args)
        for title, rows in t.items():
            tables[title.split()[0]] = rows
    rest = [s for s in a.scenarios if s not in covered]
    if rest:  # the analytic laws alone on the other scenarios
        args = compare.cli.parse_args(compare.Args, ["--scenario", *rest, *common_flags], compare.__doc__)
        out_rest, t = compare.run(args)
        out = out or out_rest
        tables.update(t)
    order = [s for s in a.scenarios if s in tables] + [s for s in tables if s not in a.scenarios]
    tables = {s: tables[s] for s in order}
    assert out is not None
    text = summary(tables)
    head = f"success at 1 deg / at 0.1 deg / median time to 1 deg, {a.episodes} held-out episodes of 40 s\n\n"
    atomic.write_atomic(Path(out) / "summary.md", lambda fh: fh.write(head + text + "\n"))
    print("\n" + text)
    print(f"\nsummary written to {out}/summary.md")
    return Path(out)


if __name__ == "__main__":
    cli.run(main)
