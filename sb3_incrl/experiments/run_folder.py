"""What ``sb3-incrl reproduce`` and ``sb3-incrl benchmark`` share: argument types and the results folder.

Both write one JSON file per finished run under ``--out`` with a ``config.json`` beside them, so
that the same command resumes and a different one is refused before anything is overwritten.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from sb3_incrl.experiments import results


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be >= 1")
    return value


def jobs(text: str) -> int:
    """argparse type: a number of processes >= 1, or -1 for all cores."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value == 0 or value < -1:
        raise argparse.ArgumentTypeError(
            f"{value} is not allowed: give a number of processes >= 1, or -1 for all cores"
        )
    return value


def out_dir(text: str) -> Path:
    """argparse type: a folder that is new or exists (not a file)."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} exists and is not a directory; give a new or an existing folder")
    return path


def check_resumable(out: Path, config: dict[str, Any], command: str) -> str | None:
    """Why ``out`` cannot hold this run of ``command`` (e.g. ``"sb3-incrl benchmark"``), or None (a new
    folder, or one holding the same configuration: it resumes)."""
    path = out / "config.json"
    if not path.is_file():
        present = sorted(out.iterdir()) if out.is_dir() else []
        if present:
            return (
                f"{out} is not empty (it holds {present[0].name}) and has no config.json of {command}: "
                "its files were not written by this project and would be overwritten; use another --out"
            )
        return None
    try:
        with open(path) as handle:
            saved = json.load(handle)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        return f"{path} is unreadable ({err}); use another --out"
    if not isinstance(saved, dict) or "format" not in saved:
        return f"{path} was not written by {command} (no 'format' key); use another --out"
    if saved != config:
        changed = sorted(k for k in config if saved.get(k) != config[k])
        return (
            f"{out} holds a different experiment (differs in: {', '.join(changed)}); "
            "run with the same arguments to resume, or use another --out"
        )
    return None


def finished(out: Path, exploration: str, run_index: int, problem: str | None, check: bool) -> bool:
    """Whether a run is done: its file exists (and, with ``check`` (``--resume``), reads back)."""
    if check:
        return results.run_is_readable(out, exploration, run_index, problem)
    return results.run_path(out, exploration, run_index, problem).is_file()
