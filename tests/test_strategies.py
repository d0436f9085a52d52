"""IncrementalAdapt's strategy objects: every accepted combination uses every argument it was given.

The combinations of the constructor's strategy arguments (test, detector, update, check,
notice_key) are enumerated; each is either refused with a ValueError or runs one short scenario
through ``model.learn``. An accepted combination's argument is used when leaving it out (its
default in its place) changes what the run does: its history, its detector steps, its Q or its
model. The scenario has what each argument acts on: a drift announced by ``info["drift"]``, an
obstacle on the learned route whose pair was recorded once (the automatic test reads a departure
from a record seen once as a sign that the world varies), and room for a periodic check.
"""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback

from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import (
    DEFAULT,
    AutoTest,
    ChangeTest,
    ExactTest,
    Local,
    Neighbourhood,
    NoDetector,
    Periodic,
    Remeasure,
    Route,
    Strategy,
    Uniform,
)
from sb3_incrl.envs import DriftSchedule, greedy_path

from conftest import pretrained, table_of

SIMPLE = "sb3_incrl/SimpleMaze-v0"
OBSTACLES = ([7, 4], [8, 4])
#: the arguments and the values enumerated for each (None: left out, the default)
CHOICES = {
    "test": (None, ExactTest(), ChangeTest(), AutoTest()),
    "detector": (None, NoDetector(), Uniform(max_steps=300), Local(1) >> Route()),  # Route: the default
    "update": (None, Neighbourhood(m=4), Remeasure()),
    "check": (None, Periodic(150, Uniform(max_steps=200))),
    "notice_key": (None, "drift"),
}


def combinations() -> list[dict]:
    return [
        {k: v for k, v in zip(CHOICES, values) if v is not None} for values in itertools.product(*CHOICES.values())
    ]


def accepted(kwargs: dict) -> bool:
    try:
        IncrementalAdapt(**kwargs)
    except ValueError:
        return False
    return True


class DriftUnannounced(BaseCallback):
    """Both obstacles appear at step 20 with no info key (so only a surprise can start the scheme)."""

    def _on_step(self) -> bool:
        if self.model.num_timesteps == 20:
            for cell in OBSTACLES:
                self.training_env.get_attr("unwrapped", [0])[0].add_obstacle(cell)
        return True


def entry_pair(arrays, env) -> tuple[int, int]:
    """A recorded pair whose step leads into the first obstacle's cell."""
    table = table_of(gym.make(SIMPLE))
    blocked = env.unwrapped.cell_to_state(OBSTACLES[0])
    return next((s, a) for s, a in zip(*np.nonzero(table.next_state == blocked)) if arrays.count[s, a] > 0)


def scenario_model(world: str) -> tuple[TabularQ, list]:
    """SimpleMaze pre-trained, both obstacles on its route at step 20. ``announced``: by ``info["drift"]``;
    ``thin``: announced, and the step into the first obstacle was recorded once; ``route only``: unannounced,
    and the model records the greedy route's pairs alone (after the drift it knows no route); ``varying``:
    unannounced, and one pair far from the drift records two successors (the world looks stochastic)."""
    announced = world in ("announced", "thin")
    drifts = [{"at_timestep": 20, "kind": "add_obstacle", "cell": c} for c in OBSTACLES] if announced else []
    env = DriftSchedule(gym.make(SIMPLE), drifts)
    q, arrays = pretrained(SIMPLE)
    model = TabularQ("TabularPolicy", env, learning_rate=0.1, exploration_initial_eps=0.1,
                     exploration_final_eps=0.1, seed=0)
    model.q_table[:] = q
    if world == "thin":
        s, a = entry_pair(arrays, env)
        arrays.count[s, a], arrays.successor_count[s, a, 0] = 1, 1
        arrays.reward_sum[s, a] = arrays.reward_last[s, a]
    if world == "route only":
        table = table_of(gym.make(SIMPLE))
        route = greedy_path(table.next_state, table.terminal, q, table.start, 200)[:-1]
        keep = np.zeros(q.shape, bool)
        keep[route, q[route].argmax(axis=1)] = True
        for array in arrays:
            array[~keep] = -1 if array is arrays.successor else 0
    if world == "varying":
        arrays.successor[0, 0, 1], arrays.successor_count[0, 0, 1] = 1, 1
        arrays.count[0, 0] += 1
    model.env_model.arrays = arrays
    return model, [] if announced else [DriftUnannounced()]


WORLDS = ("announced", "thin", "route only", "varying")


def run(kwargs: dict, world: str) -> tuple:
    """What one run does: its history, detector steps, Q and model."""
    model, extra = scenario_model(world)
    adapt = IncrementalAdapt(**kwargs)
    model.learn(250, callback=[adapt, *extra])
    records = tuple((r["cause"], r["drift_pairs"], r["detector_steps"], r["replans"]) for r in adapt.history)
    arrays = model.env_model.arrays
    return records, model.detector_timesteps, round(float(model.q_table.sum()), 6), int(arrays.count.sum())


def signature(kwargs: dict) -> tuple:
    """The runs in every world."""
    return tuple(run(kwargs, world) for world in WORLDS)


ACCEPTED = [kwargs for kwargs in combinations() if accepted(kwargs)]


def test_the_enumeration_refuses_some_combinations_and_accepts_others() -> None:
    assert 40 < len(ACCEPTED) < len(combinations())
    assert Route() == DEFAULT.detector  # the route detector is enumerated as the default
    refused = [kwargs for kwargs in combinations() if not accepted(kwargs)]
    assert {"test": ChangeTest(), "detector": Local(1) >> Route()} in refused  # the change test runs no detector
    assert {"test": ExactTest(), "update": Remeasure()} in refused  # re-measuring needs a statistical change


@pytest.fixture(scope="module")
def signatures() -> dict[str, tuple]:
    return {repr(sorted(kwargs.items(), key=str)): signature(kwargs) for kwargs in ACCEPTED}


def _key(kwargs: dict) -> str:
    return repr(sorted(kwargs.items(), key=str))


@pytest.mark.slow
def test_every_argument_of_an_accepted_combination_changes_what_the_run_does(signatures) -> None:
    unused = []
    for kwargs in ACCEPTED:
        for name in kwargs:
            without = {k: v for k, v in kwargs.items() if k != name}
            if _key(without) in signatures and signatures[_key(without)] == signatures[_key(kwargs)]:
                if IncrementalAdapt(**without).strategy == IncrementalAdapt(**kwargs).strategy:
                    continue  # given as what is filled in when it is left out: the same run, by definition
                unused.append((name, kwargs))
    assert unused == []


def test_no_argument_is_the_default_strategy() -> None:
    assert IncrementalAdapt().strategy == IncrementalAdapt.default().strategy == Strategy.default() == DEFAULT
    assert IncrementalAdapt.paper().strategy == Strategy(ExactTest(), Uniform(), Neighbourhood())
