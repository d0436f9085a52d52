"""One place for the checks at the public boundary: ranges, types, finiteness, counts, states.

Every public entry point (``TabularQ``, ``IncrementalAdapt``, the experiment protocol, the
configs) checks its arguments with these helpers before any compiled code runs, so that an
error names the bad value and what is allowed, and the kernels stay lean and unchecked.
Wrong types raise ``TypeError``, wrong values ``ValueError``; a ``bool`` is never a number
(``learning_rate=True`` is not 1.0). The per-step checks (:func:`state_indices`,
:func:`check_finite_rewards`) are vectorised and cost well under a microsecond a step.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Iterable, Mapping
from numbers import Integral, Real
from typing import Any, Literal, NamedTuple, TypeVar, overload

import numba as nb
import numpy as np
from gymnasium import spaces


class WrongType(TypeError, ValueError):
    """An argument of the wrong type; also a ``ValueError``, so one ``except ValueError`` catches every bad argument."""


def is_number(value: Any) -> bool:
    """A real number (Python or numpy), never a ``bool``."""
    return isinstance(value, Real) and not isinstance(value, (bool, np.bool_))


def is_integer(value: Any) -> bool:
    """An integer (Python or numpy), never a ``bool``."""
    return isinstance(value, Integral) and not isinstance(value, (bool, np.bool_))


class Interval(NamedTuple):
    """The allowed values of a number: ``[low, high]``, either end open if told."""

    low: float
    high: float
    low_open: bool = False
    high_open: bool = False

    def __str__(self) -> str:
        left = "(" if self.low_open or self.low == -math.inf else "["
        right = ")" if self.high_open or self.high == math.inf else "]"
        return f"{left}{self.low!r}, {self.high!r}{right}"

    def contains(self, value: float) -> bool:
        above = self.low < value if self.low_open else self.low <= value
        below = value < self.high if self.high_open else value <= self.high
        return above and below


UNIT_OPEN_LOW = Interval(0.0, 1.0, low_open=True)  # a learning rate, rho
UNIT = Interval(0.0, 1.0)  # a discount, a probability, a fraction
POSITIVE = Interval(0.0, math.inf, low_open=True)
NON_NEGATIVE = Interval(0.0, math.inf)
ANY_FINITE = Interval(-math.inf, math.inf)


def check_number(name: str, value: Any, allowed: Interval = ANY_FINITE) -> float:
    """``value`` as a float if it is a finite number inside ``allowed``; else a clear error."""
    if not is_number(value):
        raise WrongType(f"{name}={value!r} must be a finite number in {allowed}, not a {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        where = "" if allowed == ANY_FINITE else f" in {allowed}"
        raise ValueError(f"{name}={value!r} is not finite; allowed: a finite number{where}")
    if not allowed.contains(value):
        raise ValueError(f"{name}={value!r} is outside the allowed range {allowed}")
    return value


@overload
def check_count(name: str, value: Any, minimum: int = 1, allow_none: Literal[False] = False) -> int: ...
@overload
def check_count(name: str, value: Any, minimum: int = 1, allow_none: bool = ...) -> int | None: ...
def check_count(name: str, value: Any, minimum: int = 1, allow_none: bool = False) -> int | None:
    """``value`` as an int if it is an integer >= ``minimum`` (or None when allowed)."""
    if value is None and allow_none:
        return None
    or_none = " or None" if allow_none else ""
    if not is_integer(value):
        raise WrongType(f"{name}={value!r} must be an integer >= {minimum}{or_none}, not a {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name}={value!r} must be an integer >= {minimum}{or_none}")
    return int(value)


def check_choice(name: str, value: Any, allowed: Any) -> Any:
    """``value`` if it is one of ``allowed`` (a collection of hashables)."""
    if not isinstance(value, str | int) or value not in allowed:
        raise ValueError(f"{name}={value!r} is unknown; allowed: {sorted(allowed)}")
    return value


_Built = TypeVar("_Built")


def from_spec(
    spec: Any, kind: type[_Built], aliases: Mapping[str, Callable[[], _Built]], classes: Mapping[str, type[_Built]]
) -> _Built | None:
    """What a config's ``spec`` names: ``spec`` itself if it is a ``kind``, the object of an alias, or the class
    a one-key mapping ``{name: {param: value}}`` names built with those parameters; None for anything else
    (the caller says what is allowed)."""
    if isinstance(spec, kind):
        return spec
    if isinstance(spec, str) and spec in aliases:
        return aliases[spec]()
    if isinstance(spec, dict) and len(spec) == 1:
        ((name, params),) = spec.items()
        if name in classes and isinstance(params, dict):
            return classes[name](**params)
    return None


def check_members(what: str, names: Iterable[Any], allowed: Collection[Any], refusal: str = "is unknown") -> None:
    """ValueError naming the first of ``names`` that is not one of ``allowed``, and the allowed ones
    (in their order: e.g. the methods of a registry)."""
    for name in names:
        if name not in allowed:
            raise ValueError(f"{what} {name!r} {refusal}; allowed: {list(allowed)}")


def check_discrete(name: str, space: Any) -> spaces.Discrete:
    """``space`` if it is a ``Discrete`` space (what a table can index)."""
    if not isinstance(space, spaces.Discrete):
        raise ValueError(
            f"TabularQ supports only Discrete observation and action spaces; the {name} space is {space}. "
            "Discretise the environment (e.g. a wrapper mapping observations to an index) first."
        )
    return space


def check_integer_observation(obs: Any) -> None:
    """One env observation of a Discrete space: an integer (Python, numpy, or a one-element integer array)."""
    if is_integer(obs) or (isinstance(obs, np.ndarray) and obs.dtype.kind in "iu" and obs.size == 1):
        return
    raise WrongType(
        f"observation {obs!r} ({type(obs).__name__}) is not an integer: TabularQ needs Discrete state indices"
    )


@nb.njit(cache=True, _nrt=False)
def first_outside(indices: np.ndarray, n: int) -> int:
    """Index of the first entry outside ``[0, n)``, or -1 (one pass, no allocation)."""
    for i in range(indices.shape[0]):
        if indices[i] < 0 or indices[i] >= n:
            return i
    return -1


def checked_pairs(pairs: Any, n_pairs: int, name: str) -> np.ndarray:
    """``pairs`` as an int64 vector of flat pair indices s * A + a, refused unless they are integers in
    [0, ``n_pairs``): compiled code indexes tables with them. An int64 vector is not copied (this runs at every
    checked plan)."""
    if not (isinstance(pairs, np.ndarray) and pairs.ndim == 1):
        pairs = np.asarray(pairs).reshape(-1)
    if pairs.size and pairs.dtype.kind not in "iu":  # (dtype.kind, not np.issubdtype: this runs at every plan)
        raise TypeError(f"{name} must hold flat pair indices (integers s * A + a), got dtype {pairs.dtype}")
    pairs = pairs.astype(np.int64, copy=False)
    if first_outside(pairs, n_pairs) >= 0:
        raise ValueError(f"{name} holds pairs outside [0, {n_pairs}): min {pairs.min()}, max {pairs.max()}")
    return pairs


@nb.njit(cache=True, _nrt=False)
def first_non_finite(values: np.ndarray) -> int:
    """Index of the first NaN or infinite entry, or -1."""
    for i in range(values.shape[0]):
        if not np.isfinite(values[i]):
            return i
    return -1


_INT64 = np.dtype(np.int64)


def state_indices(values: Any, space: spaces.Discrete, what: str = "observation") -> np.ndarray:
    """0-based ``int64`` table indices of the elements ``values`` of a Discrete ``space``.

    ``Discrete(n, start=k)`` holds k..k+n-1: the index is the value minus k. Floats (1.7
    would silently become state 1), booleans and values outside the space are refused:
    an index outside the table would make the compiled code read or write out of bounds.
    """
    array = np.asarray(values)
    if array.dtype.kind not in "iu":
        raise WrongType(
            f"{what} {values!r} ({array.dtype}) is not an integer: {space} holds the integers "
            f"[{space.start}, {space.start + space.n})"
        )
    # The common case (a 1-D int64 array, start 0) costs no copy: this runs every step.
    indices = array if array.dtype is _INT64 else array.astype(np.int64)
    if space.start:
        indices = indices - np.int64(space.start)
    flat = indices if indices.ndim == 1 else indices.reshape(-1)
    bad = first_outside(flat, space.n)
    if bad >= 0:
        raise ValueError(
            f"{what} {array.reshape(-1)[bad].item()} is outside the state range "
            f"[{space.start}, {space.start + space.n}) of {space}"
        )
    return indices


def check_finite_rewards(rewards: np.ndarray, states: np.ndarray, actions: np.ndarray, step: int) -> None:
    """Refuse a NaN or infinite reward: one would silently turn the whole Q-table into NaN."""
    bad = first_non_finite(rewards)
    if bad >= 0:
        raise ValueError(
            f"reward {float(rewards[bad])!r} at step {step} (env {bad}: state index {int(states[bad])}, "
            f"action index {int(actions[bad])}) is not finite; TabularQ needs finite rewards"
        )


def check_detector_spaces(
    env: Any, model_observation_space: spaces.Discrete, model_action_space: spaces.Discrete
) -> None:
    """The detector env must index the model's table as the training env does.

    The detector steps it with 0-based table indices and records what it sees straight into
    arrays of the model's size: an env with more states (FrozenLake 8x8 or Taxi for a 4x4
    model) would make the compiled detector write outside them, and a ``start`` offset would
    shift every state.
    """
    for name, space, model_space in (
        ("observation", env.observation_space, model_observation_space),
        ("action", env.action_space, model_action_space),
    ):
        if not isinstance(space, spaces.Discrete) or space.n != model_space.n:
            raise ValueError(
                f"detector_env {env} has the {name} space {space}, but the model's table is built for "
                f"{model_space}; give a detector env of the same layout size"
            )
        if space.start != 0:
            raise ValueError(
                f"detector_env {env} has the {name} space {space}: the detector steps envs with 0-based "
                "indices, so IncrementalAdapt needs spaces with start=0"
            )
