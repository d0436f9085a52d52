"""The documentation site builds with ``mkdocs build --strict``: a broken link, a page missing
from the nav or a docstring mkdocstrings cannot read fails the build (and so CI)."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import pytest

pytest.importorskip("mkdocstrings", reason="the 'docs' extra (mkdocs, mkdocstrings[python]) is not installed")

ROOT = pathlib.Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_mkdocs_build_strict(tmp_path: pathlib.Path) -> None:
    site = tmp_path / "site"
    result = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(site)],
                            cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    # the API reference is generated from the docstrings, with the public classes of each package
    pages = {name: (site / "api" / name / "index.html").read_text() for name in ("sb3_incrl", "core", "envs", "experiments")}
    assert 'id="sb3_incrl.TabularQ"' in pages["sb3_incrl"] and 'id="sb3_incrl.callbacks.IncrementalAdapt"' in pages["sb3_incrl"]
    assert 'id="sb3_incrl.envs.GridMaze"' in pages["envs"] and 'id="sb3_incrl.envs.drift.DriftSchedule"' in pages["envs"]
    assert 'id="sb3_incrl.core.neighbourhood.m_degree_neighbourhood"' in pages["core"]
    assert 'id="sb3_incrl.experiments.engine"' in pages["experiments"]
    assert (site / "configs" / "index.html").is_file() and (site / "index.html").is_file()


def test_strict_build_fails_on_a_broken_link(tmp_path: pathlib.Path) -> None:
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "index.md").write_text("# Home\n\nSee [the missing page](missing.md).\n")
    (tmp_path / "mkdocs.yml").write_text("site_name: t\nnav:\n  - Home: index.md\n")
    result = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
                            cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "missing.md" in result.stderr
