"""README.md is a short front page whose every link works: each file it links exists, each docs
page it links is in the mkdocs nav (so the strict build renders it), and its test command is the
one CI runs."""

from __future__ import annotations

import pathlib
import re

import yaml

ROOT = pathlib.Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def nav_pages(nav: list) -> set[str]:
    pages: set[str] = set()
    for entry in nav:
        for value in entry.values() if isinstance(entry, dict) else [entry]:
            pages |= nav_pages(value) if isinstance(value, list) else {value}
    return pages


def test_readme_is_a_front_page() -> None:
    assert len(README.splitlines()) <= 150
    assert "```bash\nbash scripts/setup.sh && .venv/bin/sb3-incrl reproduce maze\n```" in README


def test_every_relative_link_of_the_readme_exists_and_its_docs_pages_are_in_the_nav() -> None:
    links = [link for link in LINK.findall(README) if "://" not in link]
    assert len(links) >= 15
    missing = [link for link in links if not (ROOT / link).exists()]
    assert missing == []
    config = yaml.load((ROOT / "mkdocs.yml").read_text(), Loader=yaml.BaseLoader)
    in_nav = nav_pages(config["nav"])
    outside = [link for link in links if link.startswith("docs/") and link.endswith(".md") and link[5:] not in in_nav]
    assert outside == []


def test_the_readme_test_command_is_the_one_ci_runs() -> None:
    ci = (ROOT / ".ci" / "run").read_text()
    command = ci.split("# --- README \"Tests\" command, verbatim ---\n")[1].splitlines()[0]
    assert f"```bash\n{command}\n```" in README
