"""Incremental adaptation as strategy objects: tests, detectors, updates, and the strategy that composes them.

``IncrementalAdapt(test=..., detector=..., update=...)`` (:mod:`sb3_incrl.callbacks`) runs a
:class:`Strategy` through SB3; the batch engine's methods (:mod:`sb3_incrl.experiments.registry`)
hold the same objects.
"""

from sb3_incrl.adapt.detectors import Chain, Detector, Local, NoDetector, Route, Uniform
from sb3_incrl.adapt.strategy import DEFAULT, Periodic, Strategy
from sb3_incrl.adapt.tests import AutoTest, ChangeTest, ExactTest, Test
from sb3_incrl.adapt.updates import Neighbourhood, Remeasure, Sweep, Update

__all__ = [
    "DEFAULT",
    "AutoTest",
    "Chain",
    "ChangeTest",
    "Detector",
    "ExactTest",
    "Local",
    "Neighbourhood",
    "NoDetector",
    "Periodic",
    "Remeasure",
    "Route",
    "Strategy",
    "Sweep",
    "Test",
    "Uniform",
    "Update",
]
