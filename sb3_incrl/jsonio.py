"""Plain JSON for everything the project writes (histories, drifts, results): no pickle."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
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


def write_json_atomic(path: str | os.PathLike, data: Any, indent: int | None = 1) -> None:
    """Write JSON so that ``path`` holds either its old content or the whole new file, never a part.

    ``indent=None`` writes it compact (no spaces), for large machine-read files.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    separators = (",", ":") if indent is None else None
    with open(tmp, "w") as handle:
        json.dump(data, handle, indent=indent, separators=separators)
    os.replace(tmp, path)
