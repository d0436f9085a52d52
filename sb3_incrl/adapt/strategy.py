"""A scheme of incremental adaptation as one object: test -> detector -> update (and an optional periodic check).

:class:`Strategy` is what ``IncrementalAdapt`` runs and what the batch engine's method registry
holds, so a method is defined once. :meth:`Strategy.of` fills what is not given and refuses a
combination in which a given argument would do nothing. ``Strategy.paper()`` is the paper's
scheme; ``Strategy.default()`` (:data:`DEFAULT`) is what ``IncrementalAdapt()`` runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sb3_incrl.adapt.detectors import Detector, NoDetector, Route, Uniform, as_detector
from sb3_incrl.adapt.tests import AutoTest, ExactTest, Test, as_test
from sb3_incrl.adapt.updates import Neighbourhood, Sweep, Update, as_update
from sb3_incrl.validation import check_count


@dataclass(frozen=True)
class Periodic:
    """A check every ``every`` learner steps with ``detector`` (one that needs no surprise, e.g. ``Uniform``):
    the only way to find a drift that surprises no step, such as a route that opens."""

    every: int
    detector: Detector = Uniform(max_steps=10_000)

    def __post_init__(self) -> None:
        check_count("every", self.every)
        if not isinstance(self.detector, Detector) or self.detector.needs_surprise:
            raise ValueError(
                f"Periodic(detector={self.detector!r}) needs a detector that needs no surprise to look at (Uniform)"
            )


@dataclass(frozen=True)
class Strategy:
    """What judges a step (``test``), what finds the drift pairs after a surprise (``detector``), what writes Q_n
    and the newest model (``update``) and an optional periodic ``check``."""

    test: Test
    detector: Detector
    update: Update
    check: Periodic | None = None

    def __post_init__(self) -> None:
        for name, value, kind in (
            ("test", self.test, Test),
            ("detector", self.detector, Detector),
            ("update", self.update, Update),
        ):
            if not isinstance(value, kind):
                raise TypeError(f"{name}={value!r} must be a {kind.__name__}")
        if self.check is not None and not isinstance(self.check, Periodic):
            raise TypeError(f"check={self.check!r} must be a Periodic(every, detector) or None")
        if not self.test.exact and not isinstance(self.detector, NoDetector):
            raise ValueError(
                f"detector={self.detector!r} would never run with test={self.test!r}: the change test finds the "
                "drift pairs itself; use detector=NoDetector() or a test with an exact part (ExactTest, AutoTest)"
            )
        if not self.test.exact and self.check is not None:
            raise ValueError(f"check={self.check!r} needs a test with an exact part (ExactTest, AutoTest)")
        if self.update.remeasures and not self.test.statistical:
            raise ValueError(
                f"update={self.update!r} re-measures after a statistical change: it needs ChangeTest or AutoTest, "
                f"not test={self.test!r}"
            )

    @classmethod
    def of(cls, test: Any = None, detector: Any = None, update: Any = None, check: Any = None) -> Strategy:
        """The default strategy with what is given in its place (objects, aliases or mappings); with a test
        that has no exact part, the detector left out is ``NoDetector()``."""
        test = DEFAULT.test if test is None else as_test(test)
        if detector is None:
            detector = DEFAULT.detector if test.exact else NoDetector()
        return cls(test, as_detector(detector), DEFAULT.update if update is None else as_update(update), check)

    @classmethod
    def paper(cls) -> Strategy:
        """The paper's scheme: the exact test, the uniform detector-agent, the m = 12 neighbourhood swept."""
        return cls(ExactTest(), Uniform(), Neighbourhood())

    @classmethod
    def default(cls) -> Strategy:
        """What ``IncrementalAdapt()`` runs (:data:`DEFAULT`)."""
        return DEFAULT

    def notice_detector(self) -> Detector:
        """What runs at a notice (no surprise to look at): the strategy's first detector that needs no surprise,
        else ``Uniform()``."""
        return next((part for part in self.detector.parts() if not part.needs_surprise), Uniform())

    def describe(self) -> dict[str, str]:
        """The strategy's parts by their short names (what a history record says)."""
        return {"test": str(self.test), "detector": str(self.detector), "update": str(self.update)}


#: ``IncrementalAdapt()``: the automatic test, the route check after a surprise, and a sweep that makes Q the
#: newest model's values at each change and keeps it so between changes, the learner acting on Q raised by a bonus
#: for untried moves and bumps that have waited (optimism 3e-3, chosen on the generated worlds' tuning seeds;
#: docs/adaptation.md says why)
DEFAULT = Strategy(AutoTest(), Route(), Sweep(continual=True, optimism=3e-3))
