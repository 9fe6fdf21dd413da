"""Every equation the code and docs cite is one of the paper's, under its LaTeX ``\\label``, and a number
written beside a label is that label's number.

The paper's labels are listed here (not read from the paper's source, which is not part of the project),
with the number each equation gets in the compiled paper by our count of the source: one per
``equation``, one per row of an ``align`` without ``\\nonumber``, ``subequations`` as 21a, 21b, ...
``elf_lyapunov`` is on a row with ``\\nonumber`` (its number is uncertain: cite it by label only).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# equation label -> its number in the paper (None: unnumbered or uncertain)
PAPER_EQUATIONS: dict[str, str | None] = {
    "incidence1": "1",
    "eq:followersa": "2",
    "eq:followersb": "3",
    "vector": "4",
    "leaderless_objective": "5",
    "l2": "6",
    "rel_quat_component": "7",
    "eq:omega_relation": "8",
    "eq:H_definition2": "9",
    "s0": "10",
    "general_lem": "11",
    "eq:auxiliary_system_agent": "12",
    "eq:agent_auxiliary_vector_part": "13",
    "eq:Omega_agent_compact": "14",
    "vecme": "15",
    "eq:distributed_torque2": "16",
    "eq:auxiliary": "17",
    "qpho": "18",
    "qgama": "19",
    "sig": "20",
    "eq:si_compact0": "21a",
    "eq:si_compact1": "21b",
    "eq:si_compact2": "21c",
    "eq:si_compact3": "21d",
    "eq:stacked_omega": "22",
    "Lyap2": "23",
    "v2": "24",
    "eq:psi": "25",
    "tor": "26",
    "beta_comp": "27",
    "v2_compact": "28",
    "v3": "29",
    "li1": "30",
    "leadeles_at": "31",
    "eq:omega_lin_C2": "32",
    "eq:jacobian_undesired2": "33",
    "eq1": "34a",
    "eq2": "34b",
    "eq3": "34c",
    "eq:eig_first": "35a",
    "eig_secondp": "35b",
    "eq:eig": "35c",
    "ss3": "36",
    "s6": "37",
    "s8": "38",
    "s10": "39",
    "lt": "40",
    "l3": "41",
    "qd": "42",
    "lf_torque_compact": "43",
    "elf_lyapunov": None,
    "v2l": "45",
    "v3l": "46",
    "v4l": "47",
    "eq:lf_limit_first": "48",
    "eq:lf_limit_second": "49",
    "eq:reference_perturbation_linearized": "50",
    "eq:omega_lin_C3": "51",
    "jacobian_d": "52",
    "LF1": "53a",
    "LF2": "53b",
    "LF3": "53c",
    "LF4": "53d",
    "non1": "54a",
    "non2": "54b",
    "eq:relative_and_leader": "55",
    "eq:augmented_w": "56",
    "lf_ev1": "57",
    "lf_ev2": "58",
    "lf_ev3": "59",
    "Pdeigenvalue": "60",
}
# the paper's other labels (sections, assumptions, lemmas, theorem items, figures)
PAPER_OTHER_LABELS = (
    "se1",
    "se2",
    "as1",
    "as2",
    "se3",
    "lm1",
    "lem2",
    "lm3",
    "se5",
    "leaderless_uss",
    "leaderless_ss",
    "se6",
    "ittem1",
    "ittem2",
    "ittem3",
    "no_zero_LF",
    "eq:partitioned_zero_relation",
    "se7",
    "fig:interaction_graph",
    "LS_WQ",
    "LF_DW",
    "se8",
)
PAPER_LABELS = set(PAPER_EQUATIONS) | set(PAPER_OTHER_LABELS)

NAME = r"[A-Za-z][A-Za-z0-9_:]*"
TICK = r"`{1,2}"
# "``label`` (12)" and "`label` (12)"; "eq. (12) ``label``"; "``a``-``b`` (eqs. (2)-(3))"
AFTER = re.compile(rf"{TICK}({NAME}){TICK} \((\d+[a-d]?)\)")
BEFORE = re.compile(rf"\beqs?\. \((\d+[a-d]?)\),? {TICK}({NAME}){TICK}")
RANGE = re.compile(rf"{TICK}({NAME}){TICK}-{TICK}({NAME}){TICK} \(eqs\. \((\d+)\)-\((\d+)\)\)")


def _sources() -> list[Path]:
    """The project's code and docs: the packages, tests, scripts and every Markdown page."""
    files = sorted(ROOT.glob("*.md"))
    for folder in ("quatsync_env", "baselines", "train", "tests", "scripts", "benchmarks", "docs"):
        files += sorted(p for p in (ROOT / folder).rglob("*") if p.suffix in (".py", ".md", ".sh"))
    return [p for p in files if p.resolve() != Path(__file__).resolve()]


SOURCES = _sources()


def _cited(pattern: str) -> list[tuple[str, str]]:
    return [(p.relative_to(ROOT).as_posix(), m.group(1)) for p in SOURCES for m in re.finditer(pattern, p.read_text())]


def test_the_sources_are_found():
    names = {p.relative_to(ROOT).as_posix() for p in SOURCES}
    assert {"README.md", "docs/theory.md", "baselines/laws.py", "quatsync_env/dynamics.py"} <= names


def test_every_eq_label_cited_is_the_papers():
    cited = _cited(r"\b(eq:[A-Za-z0-9_]+)")
    assert len(cited) > 10  # the check sees the citations
    unknown = sorted({c for c in cited if c[1] not in PAPER_LABELS})
    assert not unknown, f"labels that are not the paper's: {unknown}"


def test_every_latex_label_written_out_is_the_papers():
    unknown = sorted({c for c in _cited(r"\\label\{([^}]*)\}") if c[1] not in PAPER_LABELS})
    assert not unknown, f"\\label{{...}} that are not the paper's: {unknown}"


def _pairs(text: str) -> list[tuple[str, str]]:
    """(label, number) written beside each other, for the paper's equation labels."""
    out = [(m.group(1), m.group(2)) for m in AFTER.finditer(text)]
    out += [(m.group(2), m.group(1)) for m in BEFORE.finditer(text)]
    for m in RANGE.finditer(text):
        out += [(m.group(1), m.group(3)), (m.group(2), m.group(4))]
    return [(lab, n) for lab, n in out if lab in PAPER_EQUATIONS]


def test_numbers_beside_labels_are_the_labels_numbers():
    pairs = [(p.relative_to(ROOT).as_posix(), lab, n) for p in SOURCES for lab, n in _pairs(p.read_text())]
    assert len(pairs) > 10  # the check sees the numbered citations
    wrong = sorted({(f, lab, n, PAPER_EQUATIONS[lab]) for f, lab, n in pairs if PAPER_EQUATIONS[lab] != n})
    assert not wrong, f"(file, label, number written, the label's number): {wrong}"


@pytest.mark.parametrize(
    "text, pairs",
    [
        ("``eq:auxiliary_system_agent`` (12)", [("eq:auxiliary_system_agent", "12")]),
        ("eq. (40) `lt`", [("lt", "40")]),
        ("`eq:followersa`-`eq:followersb` (eqs. (2)-(3))", [("eq:followersa", "2"), ("eq:followersb", "3")]),
        ("``lt`` (30)", [("lt", "30")]),  # found, so the test above would refuse it
        ("``not_a_label`` (3)", []),
    ],
)
def test_the_pair_patterns(text, pairs):
    assert sorted(_pairs(text)) == sorted(pairs)
