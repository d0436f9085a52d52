"""Type-check ``sb3_incrl/`` and ``envs/`` with mypy, as the installed package lays them out.

``envs/`` is installed as ``sb3_incrl.envs`` (pyproject's ``package-dir``), a mapping mypy cannot
read: it would not find ``sb3_incrl.envs``. So mypy checks a temporary tree of links in that
layout, and its messages are given back with the repository's paths. Settings: pyproject.toml's
``[tool.mypy]``. Usage: ``python scripts/typecheck.py`` (exit status: mypy's).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def link_tree(target: Path) -> Path:
    """``target/sb3_incrl``: a link to each entry of ``sb3_incrl/``, and ``envs`` linked as ``sb3_incrl/envs``."""
    package = target / "sb3_incrl"
    package.mkdir()
    for entry in (ROOT / "sb3_incrl").iterdir():
        if entry.name != "__pycache__":
            (package / entry.name).symlink_to(entry)
    (package / "envs").symlink_to(ROOT / "envs")
    return package


def repository_paths(text: str) -> str:
    """mypy's messages (paths relative to the link tree's folder) with the repository's paths."""
    return re.sub(r"^sb3_incrl/envs/", "envs/", text, flags=re.MULTILINE)


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="sb3-incrl-typecheck-") as tmp:
        package = link_tree(Path(tmp))
        command = [
            sys.executable,
            "-m",
            "mypy",
            "--config-file",
            str(ROOT / "pyproject.toml"),
            "--cache-dir",
            str(ROOT / ".mypy_cache"),
            package.name,
        ]
        result = subprocess.run(command, cwd=tmp, capture_output=True, text=True, env={**os.environ})
    sys.stdout.write(repository_paths(result.stdout))
    sys.stderr.write(repository_paths(result.stderr))
    return result.returncode


if __name__ == "__main__":
    sys.exit(main())
