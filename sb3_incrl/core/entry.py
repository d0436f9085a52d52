"""A kernel called at every step through one compiled entry point, without numba's dispatch.

Numba's dispatcher types every argument of every call and looks up the overload compiled for those types: about
30 ns an argument, 0.6 us for the 20 arguments of IncrementalAdapt's judgement of a step, 6 % of a small world's
step. The entry point of one overload skips that, and checks little: it unboxes each argument as the overload's
type says, so an array of another dtype with the same item size, or with more dimensions, would be misread. A
caller that calls it keeps, beside it, what it was resolved for, and checks that at every call: the arrays it
owns by identity (their type cannot change: every one is made C-contiguous of one dtype), the arrays from outside
(the step a VecEnv returned) by their dtype and dimensions, read in any layout (a strided view is read through
its strides), and anything else goes back through :func:`entry_point`.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Collection, Sequence
from typing import Any

import numba as nb
import numpy as np

#: a number argument's type from the kernel's annotation: an int passed where a float is meant is converted, not
#: typed as an integer, so that one overload serves both
_NUMBER_TYPES = {"float": nb.float64, "int": nb.int64, "bool": nb.boolean}
#: the values each annotation takes (a float where an int is meant is refused: it would be truncated)
_NUMBERS: dict[str, tuple[type, ...]] = {
    "float": (int, float, np.integer, np.floating),
    "int": (int, np.integer),
    "bool": (bool, np.bool_),
}


def entry_point(kernel: Any, args: Sequence[Any], any_layout: Collection[int] = ()) -> Callable[..., Any]:
    """The compiled entry point of numba ``kernel`` for the types of ``args`` (compiled, or loaded from numba's
    cache, if it is not yet): arrays as numba types them, those at the positions ``any_layout`` in any layout;
    numbers as the kernel's annotation names them (``float``: float64, ``int``: int64). Raises ``TypeError`` for
    an argument that is neither an array nor a number the annotation names."""
    parameters = list(inspect.signature(kernel.py_func).parameters.values())
    if len(parameters) != len(args):
        raise TypeError(f"{kernel.__name__} takes {len(parameters)} arguments, not {len(args)}")
    types = []
    for i, (parameter, value) in enumerate(zip(parameters, args)):
        if isinstance(value, np.ndarray):
            typ = nb.typeof(value)
            types.append(typ.copy(layout="A") if i in any_layout else typ)
        elif isinstance(value, _NUMBERS.get(parameter.annotation, ())):
            types.append(_NUMBER_TYPES[parameter.annotation])
        else:
            raise TypeError(f"{kernel.__name__}'s argument {parameter.name} is {type(value).__name__}")
    return kernel.compile(tuple(types))


class StepKernel:
    """A kernel called at every step with the record's six arrays first and a step's five arrays (states, actions,
    rewards, next states, terminals) from ``at``: through its entry point while the record is the one it was
    resolved for (checked by identity) and the step's rewards and terminals are 1-D of its dtypes; resolved again
    (:func:`entry_point`, the step's arrays in any layout) when they change. The step's states, actions and next
    states must be 1-D int64 arrays at every call (``TabularQ.learn`` makes them so: table indices), and every
    other array it takes of one type for good: the caller's own, each made C-contiguous of its dtype. Rewards or
    terminals that are not 1-D arrays go through numba's dispatch, which types what they are or refuses them."""

    __slots__ = ("kernel", "at", "call", "record", "reward_dtype", "terminal_dtype")

    def __init__(self, kernel: Any, at: int) -> None:
        self.kernel, self.at = kernel, at
        self.call: Callable[..., Any] = kernel
        self.record: Any = None
        self.reward_dtype: np.dtype | None = None
        self.terminal_dtype: np.dtype | None = None

    def run(self, record: Any, args: Sequence[Any]) -> Any:
        """The kernel's result for ``args``, whose first six are ``record``'s arrays."""
        rewards, terminals = args[self.at + 2], args[self.at + 4]
        try:
            fits = (record is self.record and rewards.dtype is self.reward_dtype and rewards.ndim == 1
                    and terminals.dtype is self.terminal_dtype and terminals.ndim == 1)  # fmt: skip
        except AttributeError:
            fits = False
        return (self.call if fits else self._resolve(record, args))(*args)

    def _resolve(self, record: Any, args: Sequence[Any]) -> Callable[..., Any]:
        rewards, terminals = args[self.at + 2], args[self.at + 4]
        if not all(isinstance(x, np.ndarray) and x.ndim == 1 for x in (rewards, terminals)):
            return self.kernel
        self.call = entry_point(self.kernel, args, range(self.at, self.at + 5))
        self.record, self.reward_dtype, self.terminal_dtype = record, rewards.dtype, terminals.dtype
        return self.call
