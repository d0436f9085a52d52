"""What judges each step against the model's record: the exact drift test, the statistical change test, or both.

- :class:`ExactTest`: :func:`~sb3_incrl.core.model.drift_test`, for deterministic worlds: a step
  that departs from a pair's deterministic record is a drift, at once, and the detector runs.
- :class:`ChangeTest`: :mod:`sb3_incrl.core.change_test`'s CUSUMs on every pair's successors and
  rewards, for stochastic worlds and noisy rewards: a changed pair's record is replaced by its new
  outcomes and is the drift pair (no detector-agent).
- :class:`AutoTest`: exact while the world has looked deterministic, then statistical.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sb3_incrl.core.change_test import DEFAULT_FALSE_ALARM_RATE, threshold
from sb3_incrl.validation import NON_NEGATIVE, check_count, check_number, from_spec


class Test:
    """A test of the learner's steps. ``exact``: departures from deterministic records start the detector;
    ``statistical``: the change test runs (``false_alarm_rate``)."""

    exact = False
    statistical = False
    reward_tolerance = 0.0
    false_alarm_rate = DEFAULT_FALSE_ALARM_RATE


def _check_rate(rate: float) -> None:
    check_number("false_alarm_rate", rate)
    threshold(rate)  # ValueError outside (0, 1)


@dataclass(frozen=True)
class ExactTest(Test):
    """The exact drift test: a reward, a successor or a termination that departs from a deterministic record
    (rewards within ``reward_tolerance`` agree). A pair whose record varies is not judged (a warning says so)."""

    reward_tolerance: float = 0.0
    exact = True

    def __post_init__(self) -> None:
        check_number("reward_tolerance", self.reward_tolerance, NON_NEGATIVE)

    def __str__(self) -> str:
        return "exact"


@dataclass(frozen=True)
class ChangeTest(Test):
    """The statistical change test, with ``false_alarm_rate`` expected false drifts per step in a stationary
    world; a changed pair is the drift pair, found from the learner's own steps (no detector)."""

    false_alarm_rate: float = DEFAULT_FALSE_ALARM_RATE
    statistical = True

    def __post_init__(self) -> None:
        _check_rate(self.false_alarm_rate)

    def __str__(self) -> str:
        return "change"


@dataclass(frozen=True)
class AutoTest(Test):
    """Exact while the world looks deterministic, statistical once it does not. A departure from a deterministic
    record is a drift at once when no pair of the model varies and its pairs were seen again, each time with
    the outcome recorded, at least ``min_evidence`` times in all; the first step at a pair whose record varies,
    or a departure with less evidence, hands every later step to the change test (``false_alarm_rate``), so a
    stochastic world raises no storm of false drifts. Rewards within ``reward_tolerance`` agree."""

    false_alarm_rate: float = DEFAULT_FALSE_ALARM_RATE
    reward_tolerance: float = 0.0
    min_evidence: int = 16
    exact = True
    statistical = True

    def __post_init__(self) -> None:
        _check_rate(self.false_alarm_rate)
        check_number("reward_tolerance", self.reward_tolerance, NON_NEGATIVE)
        check_count("min_evidence", self.min_evidence, minimum=0)

    def __str__(self) -> str:
        return "auto"


TEST_ALIASES: dict[str, Callable[[], Test]] = {"exact": ExactTest, "change": ChangeTest, "auto": AutoTest}
TEST_CLASSES: dict[str, type[Test]] = dict(TEST_ALIASES)  # type: ignore[arg-type]


def as_test(spec: Any) -> Test:
    """A test from an object, an alias or a one-key mapping ``{name: {param: value}}``."""
    test = from_spec(spec, Test, TEST_ALIASES, TEST_CLASSES)
    if test is not None:
        return test
    raise ValueError(
        f"test={spec!r} is unknown; allowed: a Test (ExactTest(reward_tolerance), ChangeTest(false_alarm_rate), "
        f"AutoTest(false_alarm_rate, reward_tolerance, min_evidence)), an alias {sorted(TEST_ALIASES)} or a mapping "
        "{name: {parameter: value}}"
    )
