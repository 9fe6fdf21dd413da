"""Compact Markdown tables of ``train.compare`` results folders, as the README shows them.

    python scripts/results_tables.py RESULTS_DIR [RESULTS_DIR ...]            # one ranked table per scenario
    python scripts/results_tables.py --summary RESULTS_DIR [RESULTS_DIR ...]  # the cross-scenario summary

Reads each folder's ``results.json`` (written by ``python -m train.compare``); prints, for each scenario,
the rows in their ranked order with success at 1 and 0.1 deg (95% intervals), the median times to 1 and
0.1 deg, the median steady error, the return and the saturation; with ``--summary`` one table with a row
per scenario (:func:`train.hard_scenarios.summary`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _pct(r: dict[str, Any], key: str) -> str:
    lo, hi = r[key + "_ci"]
    return f"{100 * r[key]:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def _t(x: float) -> str:
    return f"{x:.2f}" if math.isfinite(x) else "never"


def compact(rows: list[dict[str, Any]]) -> str:
    head = (
        "| rank | policy | success 1 deg | success 0.1 deg | median time to 1 deg [s] | median time to 0.1 deg [s] "
        "| median steady error [deg] | return | saturation |"
    )
    out = [head, "|" + "---|" * 9]
    for r in rows:
        if r.get("kind") == "bound":
            lo, hi = r["median_time_to_1deg_s_ci"]
            t1 = f"{_t(r['median_time_to_1deg_s'])} (episodes: {lo:.2f}-{hi:.2f})"
            out.append(f"| - | {r['policy']} | - | - | {t1} | {_t(r['median_time_to_0.1deg_s'])} | - | - | - |")
            continue
        cells = [
            str(r["rank"]),
            r["policy"],
            _pct(r, "success_1deg"),
            _pct(r, "success_0.1deg"),
            _t(r["median_time_to_1deg_s"]),
            _t(r["median_time_to_0.1deg_s"]),
            f"{r['median_steady_error_deg']:.2g}",
            f"{r['mean_return']:.2f}",
            f"{r['mean_saturation']:.3f}",
        ]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python scripts/results_tables.py", description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="+", help="results folders of python -m train.compare")
    p.add_argument("--summary", action="store_true", help="one cross-scenario summary table")
    a = p.parse_args(argv)
    tables: dict[str, list[dict[str, Any]]] = {}
    for f in a.folders:
        path = Path(f) / "results.json"
        if not path.is_file():
            p.error(f"{str(path)!r} does not exist: give results folders of python -m train.compare")
        tables.update(json.loads(path.read_text())["tables"])
    if a.summary:
        from train.hard_scenarios import summary

        print(summary(tables))
        return
    for title, rows in tables.items():
        print(f"### {title}\n\n{compact(rows)}\n")


if __name__ == "__main__":
    main()
