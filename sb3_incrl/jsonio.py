"""Plain files for everything the project writes (JSON histories, drifts, results): no pickle, no half files."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

#: what marks a temporary file of :func:`atomic_path` (``.<stem>.tmp<pid><suffix>``)
TEMPORARY_MARK = ".tmp"


def jsonable(value: Any) -> Any:
    """Nested mappings/sequences with numpy arrays and scalars turned into JSON types."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _sync(path: Path) -> None:
    """Flush a file's content to the disk, so that after a crash its new name never shows an empty file."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path to write to; on success it replaces ``path`` in one step.

    ``path`` then holds either its old content or the whole new file, never a part, even if the
    process is killed (``kill -9``) or the machine stops: the temporary file is flushed to the
    disk before the rename. If the writing fails or is interrupted (Ctrl-C) the temporary file
    is removed; a failure of the file system (a full disk, ENOSPC) is raised as an ``OSError``
    naming ``path``. The temporary name keeps the suffix (writers such as matplotlib choose the
    format by it).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.stem}{TEMPORARY_MARK}{os.getpid()}{path.suffix}")
    try:
        yield tmp
        _sync(tmp)
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise OSError(err.errno, f"cannot write {path}: {err.strerror or err}") from err
    except BaseException:  # KeyboardInterrupt included: no stray temporary file
        tmp.unlink(missing_ok=True)
        raise


def write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` (a new temporary file of :func:`atomic_path`): the one place where the
    project's JSON and CSV reach the file system."""
    with open(path, "wb") as handle:
        handle.write(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write text (UTF-8) atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        write_bytes(tmp, text.encode())


def write_json_atomic(path: str | os.PathLike, data: Any, indent: int | None = 1) -> None:
    """Write JSON atomically (see :func:`atomic_path`); ``indent=None`` writes it compact."""
    separators = (",", ":") if indent is None else None
    write_text_atomic(path, json.dumps(data, indent=indent, separators=separators))


def remove_temporaries(folder: Path) -> list[Path]:
    """Delete the temporary files that writers killed before their rename left under ``folder`` (call it
    only while no one else writes there); returns them."""
    stale = [p for p in folder.rglob(f".*{TEMPORARY_MARK}*") if p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale
