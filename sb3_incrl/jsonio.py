"""Plain files for everything the project writes (JSON histories, drifts, results): no pickle, no half files."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np


def jsonable(value: Any) -> Any:
    """Nested mappings/sequences with numpy arrays and scalars turned into JSON types."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path to write to; on success it replaces ``path`` in one step.

    ``path`` then holds either its old content or the whole new file, never a part; if the
    writing fails or is interrupted (Ctrl-C), the temporary file is removed. The temporary
    name keeps the suffix (writers such as matplotlib choose the format by it).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:  # KeyboardInterrupt included: no stray temporary file
        tmp.unlink(missing_ok=True)
        raise


def write_json_atomic(path: str | os.PathLike, data: Any, indent: int | None = 1) -> None:
    """Write JSON atomically (see :func:`atomic_path`); ``indent=None`` writes it compact."""
    separators = (",", ":") if indent is None else None
    with atomic_path(path) as tmp, open(tmp, "w") as handle:
        json.dump(data, handle, indent=indent, separators=separators)
