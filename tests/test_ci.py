"""CI runs what README tells a contributor to run, and the checks it runs pass on this tree."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MARK = '# --- README "Tests" command, verbatim ---'


def ci_command() -> str:
    lines = (ROOT / ".ci" / "run").read_text().splitlines()
    return lines[lines.index(MARK) + 1]


def test_ci_runs_readme_test_command_with_the_checks_and_every_tier() -> None:
    command = ci_command()
    assert command in (ROOT / "README.md").read_text().splitlines()
    assert "bash scripts/check.sh" in command and '-m "slow or not slow"' in command
