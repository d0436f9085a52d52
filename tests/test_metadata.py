"""The release metadata agree: pyproject's version, ``sb3_incrl.__version__``, CITATION.cff and the
newest CHANGELOG entry name one version, and CITATION.cff has what the Citation File Format requires."""

from __future__ import annotations

import pathlib
import re

import yaml

import sb3_incrl

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_one_version_everywhere() -> None:
    project = re.search(r'^\[project\]\n(?:.*\n)*?version = "([^"]+)"', (ROOT / "pyproject.toml").read_text(), re.M)
    assert project is not None, "pyproject.toml's [project] has no version"
    version = project[1]
    citation = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    newest = re.search(r"^## \[?(\d+\.\d+\.\d+)\]?", (ROOT / "CHANGELOG.md").read_text(), re.M)
    assert newest is not None, "CHANGELOG.md has no '## <version>' entry"
    assert version == sb3_incrl.__version__ == str(citation["version"]) == newest[1] == "0.2.0"


def test_citation_file_has_the_required_keys_and_cites_the_paper() -> None:
    citation = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert citation["cff-version"] == "1.2.0"
    assert {"message", "title", "authors", "version", "license"} <= citation.keys()
    assert all("name" in a or "family-names" in a for a in citation["authors"])
    dois = {ref["doi"] for ref in citation["references"]}
    assert dois == {"10.1109/WCICA.2016.7578530", "10.1109/TMECH.2019.2899365"}
