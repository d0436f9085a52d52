"""The scheme with an agent's timing: started by the learner's own surprising step, not by a notice."""

from __future__ import annotations

import numpy as np

from sb3_incrl.adapt import ExactTest, Neighbourhood, NoDetector, Strategy
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.experiments.engine import Protocol, copy_model, learn_stage, pretrain, stage_rng
from sb3_incrl.experiments.methods import after_drift
from sb3_incrl.experiments.problems import PROBLEMS
from sb3_incrl.experiments.surprise import learn_on_surprise

PROTOCOL = Protocol(episodes=60)


def _pretrained(name: str):
    problem = PROBLEMS[name]
    return pretrain(problem.tables(False), PROTOCOL, "epsilon_greedy", stage_rng(0, 0, "epsilon_greedy", "pretrain"))


def test_without_a_drift_nothing_surprises_and_learning_is_plain_q_learning_step_for_step() -> None:
    q_old, model_old, _ = _pretrained("simple-maze")
    t = PROBLEMS["simple-maze"].tables(False)
    params = PROTOCOL.schedule("epsilon_greedy", pretrain=False).values(PROTOCOL.episodes)
    q_a, model_a = q_old.copy(), copy_model(model_old)
    plain = learn_stage(q_a, model_a, t, PROTOCOL, "epsilon_greedy", params, stage_rng(0, 0, "epsilon_greedy", "x"),
                        stop_when_optimal=False)
    q_b, model_b = q_old.copy(), copy_model(model_old)
    timed = learn_on_surprise(q_b, model_b, TransitionTable(t.next_state, t.reward, t.terminal, t.start),
                              t.optimal_return, "epsilon_greedy", params, PROTOCOL,
                              stage_rng(0, 0, "epsilon_greedy", "x"), Strategy(ExactTest(), NoDetector(), Neighbourhood()),
                              stage_rng(0, 0, "epsilon_greedy", "d"))
    assert timed["adaptations"] == 0 and timed["first_surprise_episode"] == -1
    np.testing.assert_array_equal(timed["steps"], plain["steps"])
    np.testing.assert_array_equal(q_b, q_a)
    np.testing.assert_array_equal(model_b.count, model_a.count)


def test_a_blocking_drift_surprises_in_the_first_episode_and_the_online_scheme_needs_no_detector() -> None:
    q_old, model_old, _ = _pretrained("maze")
    drifted = PROBLEMS["maze"].tables(True)
    online = after_drift("incremental-online", q_old, model_old, drifted, PROTOCOL, "epsilon_greedy", 0, 0)
    assert online["first_surprise_episode"] == 1 and online["adaptations"] >= 1
    assert online["detector_steps"] == 0 and online["total_steps"] == online["learning_steps"]
    assert online["drift_pairs"] >= 1 and online["planning_backups"] == online["sweep_backups"] > 0
    assert 0 <= online["episodes_to_optimal"] <= 2  # optimal within an episode or two of the surprise
    uniform = after_drift("incremental-surprise", q_old, model_old, drifted, PROTOCOL, "epsilon_greedy", 0, 0)
    assert uniform["first_surprise_episode"] == 1 and uniform["detector_steps"] > 10_000
    assert uniform["drift_pairs"] >= 2  # the detector finds the obstacle's other side too


def test_a_shortcut_never_surprises_a_learner_on_its_old_route() -> None:
    """The drift that opens a route: nothing on the learner's path changes, so nothing starts the scheme."""
    q_old, model_old, _ = _pretrained("shortcut-maze")
    drifted = PROBLEMS["shortcut-maze"].tables(True)
    for method in ("incremental-surprise", "incremental-online"):
        record = after_drift(method, q_old, model_old, drifted, PROTOCOL, "epsilon_greedy", 0, 0)
        assert record["adaptations"] == 0 and record["detector_steps"] == 0, method
        assert record["episodes_to_optimal"] == -1  # still on the old 16-step route
    notice = after_drift("incremental", q_old, model_old, drifted, PROTOCOL, "epsilon_greedy", 0, 0)
    assert notice["drift_pairs"] >= 1  # told of the drift, the paper's detector finds the opened pairs
