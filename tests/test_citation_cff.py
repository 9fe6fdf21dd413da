"""CITATION.cff: valid Citation File Format 1.2.0 (the fields the schema requires, checked here; the file was
also validated with ``cffconvert --validate``), the version of pyproject.toml, the paper as its reference."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent


def _cff() -> dict:
    return yaml.safe_load((ROOT / "CITATION.cff").read_text())


def test_citation_file_parses_with_the_schema_required_fields():
    cff = _cff()
    assert cff["cff-version"] == "1.2.0"
    for key in ("message", "title", "authors"):  # required by the 1.2.0 schema
        assert cff.get(key), key
    assert cff["type"] == "software"
    assert cff["authors"] == [{"name": "quatsync developers"}]
    for ref in cff["references"]:  # a reference needs type, title and authors, each author a name
        assert ref["type"] in ("unpublished", "article", "report", "generic") and ref["title"]
        assert all(a.get("family-names") or a.get("name") for a in ref["authors"])


def test_citation_version_is_the_packages():
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert str(_cff()["version"]) == version


def test_citation_cites_the_paper_as_the_readme_does():
    paper = _cff()["references"][0]
    readme = (ROOT / "README.md").read_text()
    title = re.search(r"title\s*=\s*\{(.*?)\},", readme).group(1)
    assert paper["title"] == title
    assert [a["family-names"] for a in paper["authors"]] == ["Afshari", "Boughellaba", "Tayebi"]
