"""The results tables of README.md and docs/*.md, generated from the results files in docs/results/.

    python scripts/results_tables.py --write                       # regenerate every marked table in place
    python scripts/results_tables.py --check                       # exit 1 naming each table that differs
    python scripts/results_tables.py RESULTS_DIR [RESULTS_DIR ...]  # one ranked table per scenario of a folder
    python scripts/results_tables.py --summary RESULTS_DIR [...]   # the cross-scenario summary of folders

A table in the Markdown sits between ``<!-- results:NAME -->`` and ``<!-- /results -->``; NAME is a key of
:data:`TABLES`, which says which results files (``results.json`` as ``python -m train.compare``,
``python -m train.hard_scenarios`` and ``python -m train.main`` write it, copied into docs/results/) and
which form it takes: ``compact`` (the ranked rows with success at 1 and 0.1 deg and their 95% intervals,
the median times to 1 and 0.1 deg, the median steady error, the return and the saturation), ``summary``
(one row per scenario, :func:`train.hard_scenarios.summary`) or ``regulation`` (the file of
``scripts/independent_regulation.py``: the regulator that reads no neighbour beside the tuned slew law, per
scenario). Under each table a line names its source: the file, the command, the commit, the machine and the
date the command recorded. ``tests/test_results_tables.py`` fails when a table in the Markdown differs from
what this script generates.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "docs" / "results"
PAGES = (ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")))
BLOCK = re.compile(r"(<!-- results:([\w-]+) -->\n)(.*?)(<!-- /results -->)", re.S)

from train.compare_report import SHORT  # noqa: E402 - after the sys.path line: this checkout's train

# the summary's columns as the README shows them (the comparison's column -> its short name); a tuple of
# columns is one column of the table: per scenario, the first of them that has a cell there
SUMMARY_COLUMNS: dict[str | tuple[str, ...], str] = {
    name: SHORT[name] if isinstance(name, str) else "slew + observer / feed-forward, tuned"
    for name in (
        "plant limit (lower bound on the time, not a policy)",
        "velocity-free slew law (saturation-aware), tuned",
        ("velocity-free slew law + disturbance observer, tuned", "velocity-free slew law + rate feed-forward, tuned"),
        "velocity-free by differentiation (raw), tuned",
        "velocity-free by differentiation (low-pass), tuned",
        "rate feedback (REFERENCE: measures omega), tuned",
        "velocity-free, paper (eqs. 16/40), tuned",
        "velocity-free, paper (eqs. 16/40)",
        "velocity-free by differentiation (raw)",
        "rate feedback (REFERENCE: measures omega)",
    )
}
SUMMARY_COLUMNS["learned: apg"] = "learned: APG (3 seeds pooled)"


@dataclass(frozen=True)
class Table:
    """One generated table: its results files (in docs/results/; a later file's scenario replaces an
    earlier one's), its form, and for ``summary`` the columns (comparison column -> header)."""

    files: tuple[str, ...]
    form: str = "compact"
    columns: dict[str | tuple[str, ...], str] = field(default_factory=dict)
    policies: tuple[str, ...] = ()
    """``compact`` only: keep the rows whose label starts with one of these (all rows when empty)."""
    labels: dict[str, str] = field(default_factory=dict)
    """``compact`` only: a row whose label starts with a key is shown under the value."""
    roles: tuple[str, ...] = ()
    """What each file gives the table, one per file (named in the source line)."""
    rows: tuple[tuple[str, str, str], ...] = ()
    """``runs`` only: ``(file, row label, shown as)`` for each row, in order."""


_SLEW_TUNED = "velocity-free slew law (saturation-aware), tuned"
_RESIDUAL = (
    "ppo (w_precision=1, total_timesteps=3000000, error_scaling, residual=slew_tuned, log_std_init=-2.0, "
    "max_minutes=40.0)"
)
_GAMMA = (
    "ppo (w_precision=1, total_timesteps=1500000, error_scaling, residual=slew_tuned, gamma=0.999, "
    "log_std_init=-2.0, max_minutes=25.0)"
)

TABLES: dict[str, Table] = {
    "default": Table(
        ("default.json",),
        labels={"apg": "learned: analytic policy gradients through the JAX twin, reward only (3 seeds pooled)"},
    ),
    "default_leader_follower": Table(("default_leader_follower.json",)),
    # the default row from default.json: it was measured after the slew law's 120-trial tuning
    "hard_scenarios": Table(
        (
            "hard_scenarios.json",
            "default.json",
            "rotating_reference.json",
            "disturbed_weak_actuators.json",
            "lossy_links.json",
            "delayed_links.json",
            "ring.json",
            "coarse_sampling.json",
        ),
        form="summary",
        columns=SUMMARY_COLUMNS,
        roles=(
            "every scenario but default",
            "the default row",
            "rotating_reference, with the feed-forward law",
            "disturbed_weak_actuators, with the observer law and the analytic-gradient policy",
            "lossy_links, with the analytic-gradient policy",
            "delayed_links, with the analytic-gradient policy",
            "ring, with the analytic-gradient policy",
            "coarse_sampling, with the analytic-gradient policy",
        ),
    ),
    "independent_regulation": Table(("independent_regulation.json",), form="regulation"),
    "main_job": Table(
        ("main_job.json",),
        policies=("plant limit", "velocity-free slew law (saturation-aware), tuned", "ppo"),
        labels={"ppo": "the main job's policy: PPO residual of the tuned slew law, best model"},
    ),
    "residual_ablation": Table(
        (
            "residual_default.json",
            "residual_error_gain_1.json",
            "residual_gamma_0999.json",
            "residual_leader_follower.json",
            "main_job.json",
        ),
        form="runs",
        rows=(
            (
                "residual_default.json",
                _RESIDUAL,
                "`--residual slew_tuned --error-scaling --log-std-init -2` (gain 0.2), best",
            ),
            ("residual_default.json", _RESIDUAL + " #2", "the same, final"),
            ("residual_error_gain_1.json", "ppo (", "the first recipe with `--error-gain 1`, best"),
            ("residual_gamma_0999.json", _GAMMA, "the first recipe with `--gamma 0.999`, best"),
            ("residual_gamma_0999.json", _GAMMA + " #2", "the same, final"),
            ("residual_default.json", _SLEW_TUNED, "the base of the five rows above: the slew law, tuned (40 trials)"),
            (
                "residual_leader_follower.json",
                "ppo (",
                "leader-follower, random `Q_d`: the first recipe, 1 M agent-steps, best",
            ),
            ("residual_leader_follower.json", _SLEW_TUNED, "its base: the slew law, tuned (120 trials)"),
            ("main_job.json", "ppo (", "the main job (default scenario, 1 M agent-steps), best"),
            ("main_job.json", _SLEW_TUNED, "its base: the slew law, tuned (120 trials)"),
        ),
    ),
}
"""Every generated table, by the NAME of its markers."""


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


def runs_table(spec: Table) -> str:
    """Chosen rows of several comparisons: the recipe, its training budget (agent-steps and wall time from the
    file's ``provenance.training``), success at 1 / 0.1 deg, the median time to 1 deg and the return."""
    out = [
        "| recipe | agent-steps (wall) | success 1 / 0.1 deg | median time to 1 deg [s] | return |",
        "|---|---|---|---|---|",
    ]
    for name, label, shown in spec.rows:
        data = load(name)
        rows = [
            r
            for rs in data["tables"].values()
            for r in rs
            if r["policy"] == label or (label.endswith("(") and r["policy"].startswith(label))
        ]
        if len(rows) != 1:
            raise ValueError(f"{name}: {len(rows)} rows match {label!r} (need exactly one)")
        r = rows[0]
        run = str(r.get("note", "")).split(": ", 1)[-1]
        t = data["provenance"].get("training", {}).get(run)
        budget = f"{t['agent_steps'] / 1e6:.1f} M ({t['wall_s']:.0f} s)" if t else "-"
        ok = f"{100 * r['success_1deg']:.0f}% / {100 * r['success_0.1deg']:.0f}%"
        out.append(f"| {shown} | {budget} | {ok} | {_t(r['median_time_to_1deg_s'])} | {r['mean_return']:.3f} |")
    return "\n".join(out)


def regulation_table(spec: Table) -> str:
    """``scripts/independent_regulation.py``'s results file as :func:`regulation_markdown` shows it."""
    (name,) = spec.files
    return regulation_markdown(load(name)["rows"])


def regulation_markdown(rows: list[dict[str, Any]]) -> str:
    """Per scenario the regulator's grid-tuned gains and its success at 1 / 0.1 deg and median time to 1 deg
    beside the tuned slew law's, with 95% intervals (the ``rows`` of ``scripts/independent_regulation.py``)."""
    out = [
        "| scenario | regulator's gains k_q [N m], k_w [1/s] | independent regulation (reads no neighbour) "
        "| slew law, tuned |",
        "|---|---|---|---|",
    ]

    def cell(r: dict[str, Any]) -> str:
        lo, hi = r["median_time_to_1deg_s_ci"]
        t = (
            "-"
            if not math.isfinite(r["median_time_to_1deg_s"])
            else f"{r['median_time_to_1deg_s']:.2f} s [{lo:.2f}, {_t(hi)}]"
        )
        return f"{_pct(r, 'success_1deg')} / {_pct(r, 'success_0.1deg')} / {t}"

    for row in rows:
        g = row["gains"]
        cells = [row["scenario"], f"{g['k_q']:g}, {g['k_w']:g}", cell(row["regulation"]), cell(row["slew_tuned"])]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def _summary(tables: dict[str, list[dict[str, Any]]], columns: dict[str, str]) -> str:
    from train.hard_scenarios import summary

    text = summary(tables).splitlines()
    if not columns:
        return "\n".join(text)
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in (text[0], *text[2:])]
    head = cells[0]
    groups = [(c,) if isinstance(c, str) else c for c in columns]
    missing = [c for g in groups if not any(c in head for c in g) for c in g]
    if missing:
        raise ValueError(f"summary columns {missing} are not in the results (columns: {head[1:]})")

    def pick(row: list[str], group: tuple[str, ...]) -> str:
        found = [row[head.index(c)] for c in group if c in head and row[head.index(c)] != "-"]
        return found[0] if found else "-"

    out = ["| scenario | " + " | ".join(columns.values()) + " |", "|" + "---|" * (len(groups) + 1)]
    out += ["| " + " | ".join([row[0], *(pick(row, g) for g in groups)]) + " |" for row in cells[1:]]
    return "\n".join(out)


def load(name: str) -> dict[str, Any]:
    """A results file of docs/results/, with its ``provenance`` (commit, machine, date, command) checked."""
    path = RESULTS / name
    if not path.is_file():
        raise FileNotFoundError(f"{str(path)!r} does not exist (a results file the tables need)")
    data = json.loads(path.read_text())
    prov = data.get("provenance")
    missing = [k for k in ("commit", "machine", "date", "command") if not (prov or {}).get(k)]
    if missing:
        raise ValueError(f"{path.name}: its provenance lacks {missing} (the commit, machine, date and command)")
    return data


def _source_line(spec: Table, page: Path) -> str:
    """Which files a table comes from: each with its commit and date (and its command when there is one
    file); the machine once when all files share it. The files hold the full provenance."""
    provs = [load(name)["provenance"] for name in spec.files]
    machines = {p["machine"] for p in provs}
    parts = []
    for k, (name, prov) in enumerate(zip(spec.files, provs, strict=True)):
        link = os.path.relpath(RESULTS / name, page.parent)
        what = [f"`{prov['command']}`"] if len(spec.files) == 1 else []
        what += [f"commit {prov['commit']}", prov["date"]] + ([prov["machine"]] if len(machines) > 1 else [])
        role = f"{spec.roles[k]}: " if spec.roles else ""
        parts.append(f"[{name}]({link}) ({role}{', '.join(what)})")
    tail = f"; {machines.pop()}" if len(machines) == 1 else ""
    return "Generated by `python scripts/results_tables.py --write` from " + "; ".join(parts) + tail + "."


def render(key: str, page: Path) -> str:
    """The generated block of table ``key`` for Markdown page ``page`` (links relative to it)."""
    if key not in TABLES:
        raise KeyError(f"{page.name}: unknown results table {key!r}; known: {sorted(TABLES)}")
    spec = TABLES[key]
    tables: dict[str, list[dict[str, Any]]] = {}
    for name in spec.files:
        if spec.form not in ("runs", "regulation"):
            tables.update(load(name)["tables"])
    if spec.form == "regulation":
        body = regulation_table(spec)
    elif spec.form == "summary":
        body = _summary(tables, spec.columns)
    elif spec.form == "runs":
        body = runs_table(spec)
    else:
        if len(tables) != 1:
            raise ValueError(f"table {key!r}: a compact table takes one scenario, got {sorted(tables)}")
        (rows,) = tables.values()
        if spec.policies:
            rows = [r for r in rows if r["policy"].startswith(spec.policies)]
        if spec.labels:
            rows = [
                {**r, "policy": next((v for k, v in spec.labels.items() if r["policy"].startswith(k)), r["policy"])}
                for r in rows
            ]
        body = compact(rows)
    return f"{body}\n\n{_source_line(spec, page)}\n"


def blocks(page: Path, text: str | None = None) -> list[tuple[str, str, str]]:
    """``(name, in the page, generated)`` for every marked table of ``page`` (its text: ``text`` if given)."""
    text = page.read_text() if text is None else text
    return [(m.group(2), m.group(3), render(m.group(2), page)) for m in BLOCK.finditer(text)]


def write(page: Path) -> bool:
    """Regenerate the marked tables of ``page``; True when it changed."""
    text = page.read_text()
    new = BLOCK.sub(lambda m: m.group(1) + render(m.group(2), page) + m.group(4), text)
    if new != text:
        tmp = page.with_name(page.name + ".tmp")
        tmp.write_text(new)
        os.replace(tmp, page)  # the page is replaced whole or not at all
    return new != text


def stale() -> list[str]:
    """``page: name`` of every marked table that differs from its generated source."""
    return [f"{p.relative_to(ROOT)}: {n}" for p in PAGES for n, old, new in blocks(p) if old != new]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python scripts/results_tables.py", description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="*", help="results folders of python -m train.compare (print their tables)")
    p.add_argument("--summary", action="store_true", help="with folders: one cross-scenario summary table")
    p.add_argument("--write", action="store_true", help="regenerate every marked table of README.md and docs/")
    p.add_argument("--check", action="store_true", help="exit 1 when a marked table differs from its source")
    a = p.parse_args(argv)
    if a.write or a.check:
        if a.folders or a.summary:
            p.error("--write and --check take no folders (they read docs/results/)")
        if a.write:
            changed = [str(page.relative_to(ROOT)) for page in PAGES if write(page)]
            print("rewrote " + ", ".join(changed) if changed else "every table is up to date")
            return
        bad = stale()
        if bad:
            sys.exit("stale results tables (run python scripts/results_tables.py --write): " + "; ".join(bad))
        print("every table is up to date")
        return
    if not a.folders:
        p.error("give results folders, or --write / --check")
    tables: dict[str, list[dict[str, Any]]] = {}
    for f in a.folders:
        path = Path(f) / "results.json"
        if not path.is_file():
            p.error(f"{str(path)!r} does not exist: give results folders of python -m train.compare")
        tables.update(json.loads(path.read_text())["tables"])
    if a.summary:
        print(_summary(tables, {}))
        return
    for title, rows in tables.items():
        print(f"### {title}\n\n{compact(rows)}\n")


if __name__ == "__main__":
    main()
