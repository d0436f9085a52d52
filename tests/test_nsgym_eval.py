"""The package's learners inside NS-Gym's own evaluation loop (``ns_gym.evaluate.run_experiment``), unmocked."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("ns_gym", reason="the 'nsgym' extra (pip install 'sb3-incrl[nsgym]') is not installed")

from sb3_incrl.algorithm import TabularQ  # noqa: E402
from sb3_incrl.callbacks import IncrementalAdapt  # noqa: E402
from sb3_incrl.experiments.nsgym_eval import (  # noqa: E402
    HYPERPARAMETERS,
    IntegerWorld,
    LearnerAgent,
    RandomAgent,
    Schedule,
    current_slip,
    evaluate,
    frozen_world,
    make_world,
)


def _learner(world: str, callback=None) -> LearnerAgent:
    model = TabularQ("TabularPolicy", IntegerWorld(make_world(world, None, False)), seed=3, **HYPERPARAMETERS)
    model.learn(300, callback=callback)
    return LearnerAgent(model, callback, timeout=60.0)


@pytest.mark.parametrize("world", ["FrozenLake", "CliffWalking", "Bridge"])
def test_learner_runs_in_nsgym_run_experiment_and_learns_every_step(world, tmp_path):
    agent = _learner(world)
    before = agent.model.num_timesteps
    try:
        returns = evaluate(agent, world, Schedule(), False, 3, 0, tmp_path, "cell", max_steps=1000)
    finally:
        agent.close()
    assert len(returns) == 3  # NS-Gym's CSV holds every episode (run_episode swallows an agent's error)
    assert agent.steps > 0
    assert agent.model.num_timesteps - before == agent.steps  # model.learn took every step NS-Gym took


def test_notified_change_reaches_incremental_adapt(tmp_path):
    holder = {}

    def detector_world():
        return frozen_world("Bridge", current_slip(holder["agent"].env))

    callback = IncrementalAdapt.paper(detector_env=detector_world, notice_key="drift")
    agent = _learner("Bridge", callback)
    holder["agent"] = agent
    try:
        returns = evaluate(agent, "Bridge", Schedule(), True, 2, 0, tmp_path, "notified", max_steps=1000)
    finally:
        agent.close()
    assert len(returns) == 2
    assert any(record["cause"] == "notice" for record in agent.model.adaptation_history)


def test_the_world_slips_on_schedule_and_the_frozen_world_keeps_its_slip():
    env = make_world("FrozenLake", Schedule(at=1, k=0.3), True)
    obs, _ = env.reset(seed=0)
    flags = []
    for _ in range(3):
        obs, *_ = env.step(1)
        flags.append(obs["env_change"]["P"])
    assert flags == [0, 1, 0]
    assert np.allclose(current_slip(env), [0.7, 0.15, 0.15])
    frozen = frozen_world("FrozenLake", current_slip(env))
    frozen.reset(seed=0)
    frozen.step(1)
    assert np.allclose(current_slip(frozen.env), [0.7, 0.15, 0.15])


def test_random_baseline_in_run_experiment(tmp_path):
    returns = evaluate(RandomAgent(4, np.random.default_rng(0)), "FrozenLake", Schedule(), False, 2, 0, tmp_path, "r")
    assert len(returns) == 2


@pytest.mark.slow  # pre-trains TabularQ (20,000 steps) and runs 12 NS-Gym cells
def test_a_call_with_methods_re_measures_its_rows_and_keeps_the_others(tmp_path):
    """``reproduce nsgym --methods`` adds rows to the table of an earlier call, in the table's order."""
    import argparse
    import csv
    import json

    from sb3_incrl.experiments.nsgym_eval import run

    def call(methods: str) -> list[list[str]]:
        assert run(argparse.Namespace(methods=methods, runs=2, seed=0, out=tmp_path)) == 0
        with open(tmp_path / "nsgym_eval.csv") as handle:
            return list(csv.reader(handle))

    first = call("random")
    rows = call("tabular-q")
    assert [row[0] for row in rows[1:]] == ["TabularQ", "uniform random actions"]
    assert rows[2] == first[1]  # the earlier row, kept as it was
    report = json.loads((tmp_path / "nsgym" / "nsgym_eval.json").read_text())
    assert report["methods"] == ["tabular-q", "random"] and len(report["cells"]) == 12
