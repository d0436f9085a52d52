"""The method registry: each entry starts, learns and records the same keys; unknown names are refused."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_incrl.experiments.engine import Protocol, pretrain, stage_rng, stage_seed
from sb3_incrl.experiments.methods import METHODS, PAPER_METHODS, after_drift, run_one
from sb3_incrl.experiments.problems import PROBLEMS

KEYS = {"steps", "learning_steps", "detector_steps", "total_steps", "planning_backups", "seconds",
        "episodes_to_optimal", "route"}


@pytest.mark.slow  # every method of the registry, ~30 s: CI's slow tier
def test_every_method_records_interaction_compute_and_time() -> None:
    problem = PROBLEMS["simple-maze"]
    protocol = Protocol(episodes=15, pretrain_episodes=50)
    record = run_one(problem, protocol, "epsilon_greedy", 0, 0, methods=list(METHODS))
    assert set(record["methods"]) == set(METHODS)
    for name, rec in record["methods"].items():
        assert KEYS <= set(rec), name
        assert rec["total_steps"] == rec["learning_steps"] + rec["detector_steps"] == rec["steps"].sum() + rec["detector_steps"]
        assert rec["seconds"] > 0
    inc = record["methods"]["incremental"]
    assert inc["detector_steps"] > 0 and inc["planning_backups"] == inc["sweep_backups"] > 0
    assert record["methods"]["with"]["planning_backups"] == record["methods"]["without"]["planning_backups"] == 0
    assert set(PAPER_METHODS) <= set(METHODS)


def test_the_old_q_and_model_are_left_untouched() -> None:
    problem = PROBLEMS["simple-maze"]
    protocol = Protocol(episodes=5, pretrain_episodes=50)
    q_old, model_old, _ = pretrain(problem.tables(False), protocol, "softmax", stage_rng(0, 0, "softmax", "pretrain"))
    q_copy, count_copy = q_old.copy(), model_old.count.copy()
    for name in METHODS:
        after_drift(name, q_old, model_old, problem.tables(True), protocol, "softmax", 0, 0)
    np.testing.assert_array_equal(q_old, q_copy)
    np.testing.assert_array_equal(model_old.count, count_copy)


def test_stage_seeds_keep_the_paper_codes_and_separate_new_names() -> None:
    assert stage_seed(3, 1, "softmax", "with").entropy == [3, 1, 5 + 2]
    streams = {tuple(stage_seed(0, 0, "softmax", s).generate_state(2)) for s in ("dyna-q", "prioritized", "with")}
    assert len(streams) == 3


def test_an_unknown_method_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match=r"method 'dyna' is unknown; allowed: \['without', 'with', .*'incremental'"):
        run_one(PROBLEMS["simple-maze"], Protocol(episodes=5), "softmax", 0, 0, methods=["dyna"])
