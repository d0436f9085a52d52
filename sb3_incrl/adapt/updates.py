"""What an adaptation writes once the drift pairs are known: update objects, in place on Q and the model.

``apply(q, model, detection, gamma, index, changed, consistent)`` writes the newest model (the
detector's observations) and Q_n into the arrays given, at the cost of the pairs it touches, and
returns the model written (a grown copy only when a pair needs more successor slots) and what it did.
The same object runs in the batch engine and in ``IncrementalAdapt``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from sb3_incrl.core.detection import DetectionResult
from sb3_incrl.core.model import ModelArrays
from sb3_incrl.core.neighbourhood import GraphIndex
from sb3_incrl.core.optimism import NO_OPTIMISM, Optimism
from sb3_incrl.core.propagation import propagate_changes
from sb3_incrl.core.scheme import adapt_in_place, install_detection
from sb3_incrl.validation import NON_NEGATIVE, POSITIVE, check_count, check_number, from_spec


class UpdateResult(NamedTuple):
    """What an update did: the model written, the pairs it swept (``pairs``), its sweeps, backups, last
    Delta_max and whether it met theta within its bound."""

    model: ModelArrays
    pairs: int
    sweeps: int
    backups: int
    delta_max: float
    converged: bool


class Update:
    """An update: Q_n and the newest model from a detection, in place."""

    def apply(
        self,
        q: np.ndarray,
        model: ModelArrays,
        detection: DetectionResult,
        gamma: float,
        index: GraphIndex | None = None,
        changed: np.ndarray | None = None,
        consistent: bool = False,
        optimism: Optimism = NO_OPTIMISM,
    ) -> UpdateResult:
        """``consistent``: Q is the record's values (up to the update's threshold) at every pair but the
        detection's, as a continual update keeps it between changes; then no pair needs to be searched for
        values that lag the record. ``optimism``: the bonus state of an optimistic update
        (:attr:`optimism`), which values the pairs that may hide a better route above their record."""
        raise NotImplementedError

    @property
    def remeasures(self) -> bool:
        """Whether a statistical change makes every other record be re-measured."""
        return False

    def keep_consistent(
        self,
        q: np.ndarray,
        model: ModelArrays,
        gamma: float,
        pairs: np.ndarray | None,
        index: GraphIndex | None,
        changed: np.ndarray,
        optimism: Optimism = NO_OPTIMISM,
        raised: np.ndarray | None = None,
        check: bool = True,
    ) -> int:
        """Between changes (an update that plans continually): propagate the new ``pairs`` of the record, or with
        ``pairs=None`` every pair Q lags the model at; returns the pairs written. ``raised``: also the table an
        optimistic learner acts on, after Q, with ``optimism`` (Q itself then without it). ``check=False``: the
        caller built the arguments (the arrays IncrementalAdapt keeps), so they are not checked
        (:func:`~sb3_incrl.core.propagation.propagate_changes`). Default: nothing."""
        return 0

    @property
    def continual(self) -> bool:
        """Whether the update also plans between changes (:meth:`keep_consistent`)."""
        return False

    @property
    def optimism(self) -> float:
        """The optimism's bonus weight, in units of the largest recorded |reward| (0: none)."""
        return 0.0


@dataclass(frozen=True)
class Neighbourhood(Update):
    """The paper's update (Eq. 6, Algorithms 2-3): sweep the m-degree neighbourhood of the drift pairs on the
    newest model until Delta_max < ``theta`` (at most ``max_sweeps``); ``m=None``: every pair that can reach a
    drift pair (replanning)."""

    m: int | None = 12
    theta: float = 0.01
    max_sweeps: int = 10_000

    def __post_init__(self) -> None:
        check_count("m", self.m, minimum=0, allow_none=True)
        check_number("theta", self.theta, POSITIVE)
        check_count("max_sweeps", self.max_sweeps)

    def apply(self, q, model, detection, gamma, index=None, changed=None, consistent=False, optimism=NO_OPTIMISM):
        m = q.shape[0] if self.m is None else self.m
        done = adapt_in_place(q, model, detection, m, gamma, self.theta, self.max_sweeps, index, changed)
        s = done.sweep
        return UpdateResult(done.model, done.neighbourhood_pairs, s.sweeps, s.backups, s.delta_max, s.converged)

    def __str__(self) -> str:
        return "neighbourhood"


@dataclass(frozen=True)
class Sweep(Update):
    """Propagation as far as values move: prioritized sweeping over the newest model (Moore & Atkeson), each
    backup queueing the predecessors it moves by more than is negligible, at most ``max_backups`` pairs written (no
    radius: :func:`~sb3_incrl.core.propagation.propagate_changes`). A change is negligible below ``theta``, or
    below ``rtol`` x |Q| where that is smaller, never below ``atol``
    (:func:`~sb3_incrl.core.propagation.negligible`): values far from the reward are small (100 x 0.99^1000 is
    4e-3), and a change of them is followed as far as it is a fraction ``rtol`` of them; where |Q| >= theta / rtol
    the threshold is ``theta``. ``rtol=inf``: ``theta`` alone.

    ``seeds="model"`` starts from the changed pairs and from every pair whose value is not yet the newest
    model's (:func:`~sb3_incrl.core.propagation.inconsistent_pairs`: what Q-learning left lagging, a pass over
    every pair, skipped when the caller knows Q is ``consistent``), so Q becomes the newest model's values;
    ``seeds="changed"`` starts from the changed pairs only.

    ``continual=True`` also plans between changes: when learning starts, Q is swept to the recorded
    model's values, and each pair the record gains (a pair taken for the first time, a new successor)
    is propagated at the next step, so what the learner finds reaches Q at once, as in prioritized
    sweeping, while a deterministic pair already recorded costs nothing; a step at a pair whose record
    varies (a stochastic world) moves its mean, and such pairs are propagated in batches of
    ``PLAN_BATCH`` steps (:mod:`sb3_incrl.callbacks`).

    ``optimism > 0`` (needs ``continual=True``): the pairs whose record cannot tell whether a better route lies
    behind them (untried moves at states acted from, moves recorded as bumps) are worth at least staying put
    while paying the usual reward plus ``kappa * sqrt(tau)`` (:mod:`sb3_incrl.core.optimism`), with ``kappa`` =
    ``optimism`` x the largest recorded |reward| and ``tau`` the steps the pair has waited, so a route that
    opened or that the learner never tried is found without a signal from the world; a bump retried and still
    blocked waits ``BUMP_BACKOFF`` times longer before it is retried again."""

    theta: float = 1e-3
    max_backups: int = 1_000_000
    seeds: str = "model"
    continual: bool = False
    rtol: float = 1e-3
    atol: float = 1e-12
    optimism: float = 0.0

    def __post_init__(self) -> None:
        check_number("theta", self.theta, POSITIVE)
        if self.rtol != math.inf:  # inf: theta alone
            check_number("rtol", self.rtol, POSITIVE)
        check_number("atol", self.atol, NON_NEGATIVE)
        check_count("max_backups", self.max_backups)
        if not isinstance(self.continual, bool):
            raise TypeError(f"Sweep(continual={self.continual!r}) must be True or False")
        if self.seeds not in SWEEP_SEEDS:
            raise ValueError(f"Sweep(seeds={self.seeds!r}) is unknown; allowed: {list(SWEEP_SEEDS)}")
        check_number("optimism", self.optimism, NON_NEGATIVE)
        if self.optimism > 0 and not self.continual:
            raise ValueError(
                f"Sweep(optimism={self.optimism!r}) needs continual=True: the bonus grows between changes, and only a "
                "continual sweep plans between them"
            )

    def apply(self, q, model, detection, gamma, index=None, changed=None, consistent=False, optimism=NO_OPTIMISM):
        model, taken, _ = install_detection(model, detection)
        since = None if index is None else (taken if changed is None else changed)
        # (a consistent Q lags nowhere: the propagation's seeds are the changed pairs, in order, as a search would give)
        lagging = self.seeds == "model" and not consistent
        s = self._propagate(q, model, taken, gamma, index, since, optimism, lagging=lagging)
        return UpdateResult(model, s.backups, s.sweeps, s.backups, s.delta_max, s.converged)

    def keep_consistent(self, q, model, gamma, pairs, index, changed, optimism=NO_OPTIMISM, raised=None, check=True):
        seeds = _NO_PAIRS if pairs is None else pairs  # None: each table's own lagging pairs
        return self._propagate(q, model, seeds, gamma, index, changed, optimism, raised, pairs is None, check).backups

    def _propagate(self, q, model, seeds, gamma, index, since, optimism, raised=None, lagging=False, check=True):
        return propagate_changes(
            q, model, seeds, gamma, self.theta, self.max_backups, index, since, self.rtol, self.atol, optimism, raised,
            lagging, check,
        )  # fmt: skip

    def __str__(self) -> str:
        return "sweep"


#: the seeds of a continual plan of every lagging pair (:meth:`Sweep.keep_consistent` with ``pairs=None``)
_NO_PAIRS = np.zeros(0, np.int64)

#: where a :class:`Sweep` starts: the changed pairs and every pair Q lags the model at, or the changed pairs only
SWEEP_SEEDS = ("model", "changed")


@dataclass(frozen=True)
class Remeasure(Update):
    """For a change that moves every pair at once (a slip change): at a change found by the statistical test,
    every other record is forgotten and re-learned from the new world, with a re-plan by ``plan`` each time a
    pair's new evidence doubles. Needs a statistical test (``ChangeTest`` or ``AutoTest``)."""

    plan: Update = Neighbourhood()

    def __post_init__(self) -> None:
        if not isinstance(self.plan, Update) or isinstance(self.plan, Remeasure):
            raise TypeError(f"Remeasure(plan={self.plan!r}) takes an update other than Remeasure")

    def apply(self, q, model, detection, gamma, index=None, changed=None, consistent=False, optimism=NO_OPTIMISM):
        return self.plan.apply(q, model, detection, gamma, index, changed, consistent, optimism)

    @property
    def remeasures(self) -> bool:
        return True

    def __str__(self) -> str:
        return "remeasure"


UPDATE_ALIASES: dict[str, Callable[[], Update]] = {
    "neighbourhood": Neighbourhood,
    "sweep": Sweep,
    "remeasure": Remeasure,
}
UPDATE_CLASSES: dict[str, type[Update]] = dict(UPDATE_ALIASES)  # type: ignore[arg-type]


def as_update(spec: Any) -> Update:
    """An update from an object, an alias or a one-key mapping ``{name: {param: value}}``."""
    update = from_spec(spec, Update, UPDATE_ALIASES, UPDATE_CLASSES)
    if update is not None:
        return update
    raise ValueError(
        f"update={spec!r} is unknown; allowed: an Update (Neighbourhood(m, theta, max_sweeps), Sweep(theta, "
        f"max_backups), Remeasure(plan)), an alias {sorted(UPDATE_ALIASES)} or a mapping {{name: {{parameter: value}}}}"
    )
