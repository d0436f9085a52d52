"""TabularQ's model zip: SB3's format, with a ``data`` entry of plain JSON only, read without unpickling.

SB3 writes a model's attributes as JSON and cloudpickles what JSON cannot hold (spaces,
schedules, the policy class); loading such a file runs whatever code it carries. A tabular
model needs nothing pickle carries: here every saved attribute becomes JSON (a space or a
schedule as its parameters, tagged), the tables are tensors read with
``torch.load(weights_only=True)``, and a zip whose data needs cloudpickle is refused unless
the caller passes ``trust=True``. Every malformed file gives a :class:`ModelFileError`
naming the file and what is wrong.
"""

from __future__ import annotations

import base64
import io
import json
import math
import os
import warnings
import zipfile
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.save_util import json_to_data
from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule

from sb3_incrl.policy import TabularPolicy

PathLike = str | os.PathLike | io.BufferedIOBase

#: what marks a cloudpickled value in SB3's ``data`` entry
SERIALIZED = ":serialized:"
#: entries every TabularQ zip has (a DQN or PPO zip lacks the tabular ones)
REQUIRED = ("observation_space", "action_space", "gamma", "exploration", "q_init", "policy_class")
#: the tensor files: what TabularQ._get_torch_save_params names
TENSOR_FILES = ("policy", "env_model")
TRUST_HINT = "if you trust the file (e.g. your own model saved by an older sb3-incrl), load it with trust=True"

_TAG = ":tabular:"
#: the array kinds a model file holds: booleans, integers, floats (never objects)
ARRAY_KINDS = "biuf"


class ModelFileError(ValueError):
    """A model file that cannot be loaded; the message names the file and what is wrong."""


def file_name(path: PathLike) -> str:
    return os.fspath(path) if isinstance(path, str | os.PathLike) else "<file object>"


# -- writing: attributes -> JSON ------------------------------------------------------------------


def schedule_parameters(schedule: Any) -> dict[str, Any] | None:
    """A known schedule (SB3's constant and linear ones, rl-zoo3's ``lin_X``) as its parameters, or None."""
    if isinstance(schedule, FloatSchedule):
        return schedule_parameters(schedule.value_schedule)
    if isinstance(schedule, ConstantSchedule):
        return {"kind": "constant", "value": float(schedule.val)}
    if isinstance(schedule, LinearSchedule):
        return {
            "kind": "linear",
            "start": float(schedule.start),
            "end": float(schedule.end),
            "end_fraction": float(schedule.end_fraction),
        }
    if type(schedule).__name__ == "SimpleLinearSchedule" and hasattr(schedule, "initial_value"):  # rl-zoo3's lin_X
        return {"kind": "linear", "start": float(schedule.initial_value), "end": 0.0, "end_fraction": 1.0}
    return None


def schedule_of(parameters: Mapping[str, Any]) -> ConstantSchedule | LinearSchedule:
    """The schedule :func:`schedule_parameters` describes."""
    if parameters["kind"] == "constant":
        return ConstantSchedule(float(parameters["value"]))
    if parameters["kind"] == "linear":
        return LinearSchedule(float(parameters["start"]), float(parameters["end"]), float(parameters["end_fraction"]))
    raise ValueError(f"unknown schedule kind {parameters['kind']!r}")


def _encode(name: str, value: Any, progress_remaining: float) -> Any:
    """One attribute as JSON; raises ``TypeError`` for a value JSON cannot hold."""
    if isinstance(value, spaces.Discrete):
        return {_TAG: "Discrete", "n": int(value.n), "start": int(value.start)}
    if isinstance(value, deque):
        return {_TAG: "deque", "maxlen": value.maxlen, "items": [_plain(name, item) for item in value]}
    if isinstance(value, type) and issubclass(value, TabularPolicy):
        if value is not TabularPolicy:
            raise TypeError(f"policy class {value.__qualname__} (only TabularPolicy is saved by name)")
        return {_TAG: "policy", "name": "TabularPolicy"}
    parameters = schedule_parameters(value) if callable(value) else None
    if parameters is not None:
        return {_TAG: "schedule", **parameters}
    if callable(value) and name == "learning_rate":
        current = float(value(progress_remaining))
        warnings.warn(
            f"TabularQ.save: {name}={value!r} is not a schedule it can write as JSON; saved as its current "
            f"value {current!r} (load with custom_objects={{{name!r}: ...}} to continue with the schedule)",
            stacklevel=4,
        )
        return current
    return _plain(name, value)


def _plain(name: str, value: Any) -> Any:
    """Plain JSON data (numpy scalars turned into Python ones, arrays tagged); ``TypeError`` otherwise."""
    if isinstance(value, np.ndarray):
        return _encode_array(value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): _plain(name, v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(name, v) for v in value]
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise TypeError(f"{type(value).__name__} value {value!r}")


def _encode_array(value: np.ndarray) -> dict[str, Any]:
    """A numeric or boolean array as its dtype, shape and little-endian bytes in base64 (compact, exact)."""
    if value.dtype.kind not in ARRAY_KINDS:
        raise TypeError(f"array of dtype {value.dtype}")
    data = np.ascontiguousarray(value, dtype=value.dtype.newbyteorder("<"))
    return {_TAG: "ndarray", "dtype": data.dtype.str, "shape": list(data.shape), "base64": _b64(data)}


def _b64(data: np.ndarray) -> str:
    return base64.b64encode(data.tobytes()).decode("ascii")


def to_json_data(attributes: Mapping[str, Any], progress_remaining: float) -> dict[str, Any]:
    """Every attribute as JSON; one that JSON cannot hold is left out with a warning naming it."""
    data = {}
    for name, value in attributes.items():
        try:
            data[name] = _encode(name, value, progress_remaining)
        except TypeError as err:
            warnings.warn(f"TabularQ.save: attribute {name!r} is not saved: {err} is not JSON-able", stacklevel=3)
    return data


# -- reading: JSON -> attributes ------------------------------------------------------------------


def _decode(value: Any) -> Any:
    """A saved value as the attribute: tagged values (at any depth of a mapping or list) rebuilt."""
    if isinstance(value, list):
        return [_decode(v) for v in value]
    if not isinstance(value, dict):
        return value
    if _TAG not in value:
        return {k: _decode(v) for k, v in value.items()}
    kind = value[_TAG]
    if kind == "Discrete":
        return spaces.Discrete(int(value["n"]), start=int(value["start"]))
    if kind == "ndarray":
        return _decode_array(value)
    if kind == "deque":
        return deque(value["items"], maxlen=value["maxlen"])
    if kind == "policy" and value.get("name") == "TabularPolicy":
        return TabularPolicy
    if kind == "schedule":
        return schedule_of(value)
    raise ValueError(f"unknown tagged value {value!r}")


def _decode_array(value: Mapping[str, Any]) -> np.ndarray:
    """An array written by :func:`_encode_array` (or, by sb3-incrl 0.2.0, as a list of ``values``)."""
    dtype, shape = np.dtype(value["dtype"]), tuple(int(n) for n in value["shape"])
    if dtype.kind not in ARRAY_KINDS or any(n < 0 for n in shape):
        raise ValueError(f"an array of dtype {dtype} and shape {shape} (allowed: numbers or booleans)")
    if "base64" not in value:
        return np.array(value["values"], dtype=dtype).reshape(shape)
    raw = base64.b64decode(value["base64"], validate=True)
    if len(raw) != dtype.itemsize * math.prod(shape):
        raise ValueError(f"an array of shape {shape} and dtype {dtype} holds {len(raw)} bytes")
    return np.frombuffer(raw, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="))


def needs_unpickling(value: Any) -> bool:
    """Whether a JSON value holds an SB3 cloudpickled object (anywhere inside)."""
    if isinstance(value, dict):
        return SERIALIZED in value or any(needs_unpickling(v) for v in value.values())
    if isinstance(value, list):
        return any(needs_unpickling(v) for v in value)
    return False


def _pickled_module(entry: Any) -> str:
    """Where a cloudpickled class says it comes from (SB3 writes ``__module__`` next to it), for messages."""
    return entry.get("__module__", "?") if isinstance(entry, dict) else "?"


def _read_data(archive: zipfile.ZipFile, where: str, trust: bool, custom_objects: Mapping[str, Any]) -> dict[str, Any]:
    """The ``data`` entry as attributes: parsed, checked to be TabularQ's, decoded without unpickling."""
    if "data" not in archive.namelist():
        raise ModelFileError(f"{where} has no 'data' entry: it is not a Stable-Baselines3 model zip")
    try:
        text = archive.read("data").decode()
        raw = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ModelFileError(f"{where}: its 'data' entry is not valid JSON ({err})") from None
    if not isinstance(raw, dict):
        raise ModelFileError(f"{where}: its 'data' entry is {type(raw).__name__}, not a mapping of attributes")
    missing = [key for key in REQUIRED if key not in raw and key not in custom_objects]
    if missing:
        raise ModelFileError(
            f"{where} is not a TabularQ model: its data has no {missing} (its policy class comes from "
            f"{_pickled_module(raw.get('policy_class'))}; load it with that algorithm's own load)"
        )
    pickled = sorted(key for key, value in raw.items() if key not in custom_objects and needs_unpickling(value))
    if pickled and not trust:
        raise ModelFileError(
            f"{where}: the data entries {pickled} are cloudpickled Python objects, and unpickling them would run "
            f"code from the file; TabularQ.load never unpickles unless told: {TRUST_HINT}"
        )
    data = json_to_data(text, dict(custom_objects)) if trust else {**raw, **custom_objects}
    try:
        return {key: value if key in custom_objects else _decode(value) for key, value in data.items()}
    except (KeyError, TypeError, ValueError) as err:
        raise ModelFileError(f"{where}: a data entry is malformed ({err!r})") from None


def _read_tensors(archive: zipfile.ZipFile, where: str) -> dict[str, dict[str, th.Tensor]]:
    """The state dicts of ``policy.pth`` and ``env_model.pth``, tensors only (``weights_only=True``)."""
    params = {}
    for name in TENSOR_FILES:
        entry = f"{name}.pth"
        if entry not in archive.namelist():
            raise ModelFileError(f"{where} has no '{entry}' entry (the {name}'s tables): not a TabularQ model zip")
        try:
            with archive.open(entry) as handle:
                state = th.load(handle, map_location="cpu", weights_only=True)
        except Exception as err:  # torch raises many kinds (UnpicklingError, RuntimeError, EOFError ...)
            raise ModelFileError(
                f"{where}: '{entry}' is not a readable tensor file ({type(err).__name__}: {err})"
            ) from None
        if not isinstance(state, dict) or not all(isinstance(t, th.Tensor) for t in state.values()):
            raise ModelFileError(f"{where}: '{entry}' does not hold a state dict of tensors")
        params[name] = state
    return params


def read_model_zip(
    path: PathLike, trust: bool = False, custom_objects: Mapping[str, Any] | None = None
) -> tuple[dict[str, Any], dict[str, dict[str, th.Tensor]]]:
    """(attributes, state dicts) of a TabularQ zip; :class:`ModelFileError` for any malformed file."""
    where = file_name(path)
    if isinstance(path, str | os.PathLike) and not os.path.isfile(path):
        alternative = f"{where}.zip"
        if not os.path.isfile(alternative):
            raise ModelFileError(f"{where}: no such model file")
        path, where = alternative, alternative
    try:
        archive = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise ModelFileError(f"{where} is not a zip file (TabularQ.save writes a Stable-Baselines3 zip)") from None
    with archive:
        data = _read_data(archive, where, trust, custom_objects or {})
        params = _read_tensors(archive, where)
    return data, params


def restore(where: str, check: Callable[[], None]) -> None:
    """Run a check of loaded values; its ``TypeError`` / ``ValueError`` becomes a ModelFileError naming the file."""
    try:
        check()
    except (TypeError, ValueError, RuntimeError, KeyError) as err:
        raise ModelFileError(f"{where}: {err}") from None
