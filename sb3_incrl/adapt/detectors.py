"""What runs after a surprise to find the drift pairs: detector objects over a table or a gymnasium env.

Each detector is a small frozen object holding its own parameters; ``detect(world, model,
surprise, tolerance)`` returns the detection of this drift (``surprise``, the learner's own
departing steps as found by ``detect_online``, merged with what the detector found). The same
object runs in the batch engine (a :class:`TableWorld`: a deterministic transition table, compiled
drivers) and in ``IncrementalAdapt`` (an :class:`EnvWorld`: a copy of the gymnasium env), through
the core drivers of :mod:`sb3_incrl.core.detection`, :mod:`~sb3_incrl.core.local_detection` and
:mod:`~sb3_incrl.core.route_search`. ``a >> b`` runs ``a``, then ``b`` with ``a``'s detection as
what is known (``Local(1) >> Route()``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_incrl.core.detection import DetectionResult, detect_drift, detect_drift_on_table, merge_detections
from sb3_incrl.core.local_detection import detect_local, detect_local_on_table
from sb3_incrl.core.model import ModelArrays
from sb3_incrl.core.route_search import detect_route, detect_route_on_table
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.validation import NON_NEGATIVE, UNIT_OPEN_LOW, check_count, check_number


@dataclass(frozen=True)
class TableWorld:
    """The new world as a deterministic transition table (the batch engine): detectors start at ``table.start``;
    ``q``: the learner's Q, which orders the route detector's check (None: breadth-first, the same answer)."""

    table: TransitionTable
    rng: np.ndarray
    episode_steps: int
    q: np.ndarray | None = None

    def uniform(
        self,
        model: ModelArrays,
        rho: float,
        max_steps: int,
        episode_steps: int,
        tolerance: float,
        stall_factor: float,
    ):
        return detect_drift_on_table(
            self.table, model, rho, max_steps, episode_steps, tolerance, self.rng, stall_factor
        )

    def local(self, model: ModelArrays, states: np.ndarray, radius: int, max_steps: int, tolerance: float):
        return detect_local_on_table(
            self.table, model, states, radius, max_steps, tolerance, start_state=self.table.start
        )

    def route(self, model: ModelArrays, known: DetectionResult, max_steps: int, tolerance: float):
        return detect_route_on_table(self.table, model, known, self.table.start, max_steps, tolerance, self.q)


@dataclass(frozen=True)
class EnvWorld:
    """The new world as a gymnasium env (``IncrementalAdapt``): ``make()`` -> (env, whether to close it after),
    a fresh one per detector run, reset with ``seed``; ``q`` as :class:`TableWorld`'s."""

    make: Callable[[], tuple[gym.Env, bool]]
    rng: np.ndarray
    episode_steps: int
    seed: int | None
    q: np.ndarray | None = None

    def _run(self, run: Callable[[gym.Env], DetectionResult]) -> DetectionResult:
        env, made = self.make()
        try:
            return run(env)
        finally:
            if made:
                env.close()

    def uniform(
        self,
        model: ModelArrays,
        rho: float,
        max_steps: int,
        episode_steps: int,
        tolerance: float,
        stall_factor: float,
    ):
        return self._run(
            lambda env: detect_drift(
                env, model, rho, max_steps, episode_steps, tolerance, self.rng, self.seed, stall_factor
            )
        )

    def local(self, model: ModelArrays, states: np.ndarray, radius: int, max_steps: int, tolerance: float):
        return self._run(lambda env: detect_local(env, model, states, radius, max_steps, tolerance, self.seed))

    def route(self, model: ModelArrays, known: DetectionResult, max_steps: int, tolerance: float):
        return self._run(lambda env: detect_route(env, model, known, max_steps, tolerance, self.seed, self.q))


World = TableWorld | EnvWorld


class Detector:
    """A detector: ``detect(world, model, surprise, tolerance)`` -> the drift's detection, ``surprise`` included.

    ``surprise`` is None only for a notice or a periodic check (no step surprised the learner), which
    only a detector that needs no place to look at (``Uniform``) can serve (``needs_surprise``).
    """

    #: whether it needs the learner's surprise to know where to look
    needs_surprise = True

    def detect(
        self, world: World, model: ModelArrays, surprise: DetectionResult | None, tolerance: float
    ) -> DetectionResult:
        raise NotImplementedError

    def __rshift__(self, then: Detector) -> Chain:
        if not isinstance(then, Detector):
            return NotImplemented
        return Chain(self, then)

    def parts(self) -> tuple[Detector, ...]:
        """The detectors run in turn (one for a single detector)."""
        return (self,)


@dataclass(frozen=True)
class NoDetector(Detector):
    """No detector: the learner's surprising steps are the drift pairs (no extra interaction)."""

    def detect(self, world, model, surprise, tolerance):
        return surprise

    def __str__(self) -> str:
        return "none"


@dataclass(frozen=True)
class Uniform(Detector):
    """The paper's detector-agent (Algorithm 1): random actions, episode after episode, until ``rho`` of the
    model's pairs are retaken or ``max_steps`` are spent; ``episode_steps`` caps an episode (None: the
    training env's time limit, else 10,000; the protocol's episode cap in the engine); ``stall_factor`` > 0
    also stops it once its coverage stops growing (:func:`~sb3_incrl.core.detection.coverage_stalled`;
    0: the paper's rule)."""

    rho: float = 0.95
    max_steps: int = 200_000
    episode_steps: int | None = None
    stall_factor: float = 0.0
    needs_surprise = False

    def __post_init__(self) -> None:
        check_number("rho", self.rho, UNIT_OPEN_LOW)
        check_count("max_steps", self.max_steps)
        check_count("episode_steps", self.episode_steps, allow_none=True)
        check_number("stall_factor", self.stall_factor, NON_NEGATIVE)

    def detect(self, world, model, surprise, tolerance):
        cap = world.episode_steps if self.episode_steps is None else self.episode_steps
        found = world.uniform(model, self.rho, self.max_steps, cap, tolerance, self.stall_factor)
        return merge_detections(surprise, found)

    def __str__(self) -> str:
        return "uniform"


@dataclass(frozen=True)
class Local(Detector):
    """A directed detector routed on the model (:mod:`sb3_incrl.core.local_detection`): it retakes the pairs
    within ``radius`` steps of the surprise (and of each drift pair it finds), at most ``max_steps``."""

    radius: int = 1
    max_steps: int = 200_000

    def __post_init__(self) -> None:
        check_count("radius", self.radius, minimum=0)
        check_count("max_steps", self.max_steps)

    def detect(self, world, model, surprise, tolerance):
        states = np.flatnonzero(surprise.drift.any(axis=1))
        return merge_detections(surprise, world.local(model, states, self.radius, self.max_steps, tolerance))

    def __str__(self) -> str:
        return "local"


@dataclass(frozen=True)
class Route(Detector):
    """When the newest model knows no route from the start to the goal, re-verify the pairs recorded as blocked
    and the untried ones, nearest first, until a route is known (:mod:`sb3_incrl.core.route_search`); no step
    when a route is left."""

    max_steps: int = 200_000

    def __post_init__(self) -> None:
        check_count("max_steps", self.max_steps)

    def detect(self, world, model, surprise, tolerance):
        return world.route(model, surprise, self.max_steps, tolerance)

    def __str__(self) -> str:
        return "route"


@dataclass(frozen=True)
class Chain(Detector):
    """``first``, then ``then`` with ``first``'s detection as what is known (``first >> then``)."""

    first: Detector
    then: Detector

    def __post_init__(self) -> None:
        for part in (self.first, self.then):
            if not isinstance(part, Detector) or isinstance(part, NoDetector):
                raise TypeError(f"a detector chain takes detectors other than NoDetector(), got {part!r}")

    @property
    def needs_surprise(self) -> bool:  # type: ignore[override]
        return self.first.needs_surprise or self.then.needs_surprise

    def detect(self, world, model, surprise, tolerance):
        return self.then.detect(world, model, self.first.detect(world, model, surprise, tolerance), tolerance)

    def parts(self) -> tuple[Detector, ...]:
        return (*self.first.parts(), *self.then.parts())

    def __str__(self) -> str:
        return "-".join(str(part) for part in self.parts())


#: the short names a YAML config may give (``detector: local-route``), each with its parameters' defaults
DETECTOR_ALIASES: dict[str, Callable[[], Detector]] = {
    "none": NoDetector,
    "uniform": Uniform,
    "local": Local,
    "route": Route,
    "local-route": lambda: Local() >> Route(),
}
#: the detector classes a YAML mapping may name with parameters (``detector: {local: {radius: 2}}``)
DETECTOR_CLASSES: dict[str, type[Detector]] = {"none": NoDetector, "uniform": Uniform, "local": Local, "route": Route}


def as_detector(spec: Any) -> Detector:
    """A detector from an object, an alias, a one-key mapping ``{name: {param: value}}`` or a list run in turn."""
    if isinstance(spec, Detector):
        return spec
    if isinstance(spec, str):
        if spec not in DETECTOR_ALIASES:
            raise ValueError(f"detector={spec!r} is unknown; allowed: {sorted(DETECTOR_ALIASES)} or a Detector object")
        return DETECTOR_ALIASES[spec]()
    if isinstance(spec, dict) and len(spec) == 1:
        ((name, params),) = spec.items()
        if name not in DETECTOR_CLASSES or not isinstance(params, dict):
            raise ValueError(
                f"detector={spec!r}: a mapping names one of {sorted(DETECTOR_CLASSES)} with a mapping of its parameters"
            )
        return DETECTOR_CLASSES[name](**params)
    if isinstance(spec, list | tuple) and len(spec) >= 2:
        parts = [as_detector(part) for part in spec]
        chained = parts[0]
        for part in parts[1:]:
            chained = chained >> part
        return chained
    raise TypeError(
        f"detector={spec!r} must be a Detector (Uniform(), Local(radius), Route(), NoDetector(), a >> b), "
        f"an alias {sorted(DETECTOR_ALIASES)}, a mapping {{name: {{parameter: value}}}} or a list of them"
    )
