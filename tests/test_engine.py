"""The batch engine: same steps as TabularQ, same curves as the SB3 path, the scheme's numbers."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_incrl import TabularQ
from sb3_incrl.adapt import Uniform
from sb3_incrl.core.model import empty_model
from sb3_incrl.core.qlearning import EXPLORATIONS, run_episodes, softmax_action
from sb3_incrl.core.rng import make_rng
from sb3_incrl.experiments.engine import Protocol, pretrain, stage_rng
from sb3_incrl.experiments.methods import PAPER_METHODS, after_drift, run_one
from sb3_incrl.experiments.problems import PROBLEMS
from sb3_incrl.experiments.sb3_path import SB3_METHODS, after_drift_sb3, run_one_sb3

SEEDS = range(20)


@pytest.mark.parametrize("exploration, param", [("epsilon_greedy", 0.3), ("softmax", 2.0)])
def test_engine_q_learning_is_tabular_q_step_for_step(exploration: str, param: float) -> None:
    """Same seed, same random stream, same table: the same Q-table and model, bit for bit."""
    problem = PROBLEMS["maze"]
    tables = problem.tables(drifted=False)
    q = np.zeros(tables.next_state.shape)
    model = empty_model(*q.shape)
    steps = run_episodes(q, model, tables.table,
                         EXPLORATIONS[exploration], np.full(4, param), 0.01, 0.95, 10_000, make_rng(7))
    kwargs = ({"exploration_initial_eps": param, "exploration_final_eps": param} if exploration == "epsilon_greedy"
              else {"exploration_initial_temperature": param, "exploration_final_temperature": param})
    agent = TabularQ("TabularPolicy", problem.make_env(drifted=False), learning_rate=0.01, gamma=0.95,
                     exploration=exploration, seed=7, **kwargs)
    agent.learn(int(steps.sum()))
    assert steps.sum() > 1000  # a real comparison: thousands of steps, not a handful
    np.testing.assert_array_equal(agent.q_table, q)
    np.testing.assert_array_equal(agent.env_model.arrays.count, model.count)
    assert agent._episode_num == 4


def test_one_pass_softmax_draws_boltzmann_probabilities() -> None:
    """The engine's (and TabularQ's) one-pass softmax picks a with p = exp(Q/T) / sum exp(Q/T)."""
    q_row, temperature, n = np.array([1.0, 0.0, -1.0, 0.5]), 0.5, 200_000
    rng = make_rng(11)
    counts = np.bincount([softmax_action(q_row, temperature, rng) for _ in range(n)], minlength=4)
    expected = np.exp(q_row / temperature) / np.exp(q_row / temperature).sum()
    np.testing.assert_allclose(counts / n, expected, atol=4 * np.sqrt(expected * (1 - expected) / n).max())


def _z(a: np.ndarray, b: np.ndarray) -> float:
    """Difference of two sample means in standard errors."""
    se = np.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
    return abs(a.mean() - b.mean()) / max(se, 1e-9)


@pytest.mark.slow
def test_sb3_path_gives_the_engine_curves_on_simple_maze() -> None:
    """The whole protocol (pre-training, drift, three methods) through model.learn, 20 seeds."""
    problem = PROBLEMS["simple-maze"]
    protocol = Protocol(episodes=20, pretrain_episodes=0)  # pre-training stops at the first optimal greedy path
    engine = [run_one(problem, protocol, "epsilon_greedy", 0, i) for i in SEEDS]
    sb3 = [run_one_sb3(problem, protocol, "epsilon_greedy", 0, i) for i in SEEDS]
    pre_e = np.array([r["pretrain"]["learning_steps"] for r in engine], float)
    pre_s = np.array([r["pretrain"]["learning_steps"] for r in sb3], float)
    assert _z(pre_e, pre_s) < 4
    assert all(r["pretrain"]["optimal"] for r in engine + sb3)
    for method in PAPER_METHODS:
        for first, last in ((0, 5), (5, 20)):  # the early and the late part of the curve
            e = np.array([np.mean(r["methods"][method]["steps"][first:last]) for r in engine])
            s = np.array([np.mean(r["methods"][method]["steps"][first:last]) for r in sb3])
            assert _z(e, s) < 4, (method, first, last, e.mean(), s.mean())
    inc_e = np.array([r["methods"]["incremental"]["steps"][:20].mean() for r in engine])
    without_e = np.array([r["methods"]["without"]["steps"][:20].mean() for r in engine])
    assert inc_e.mean() < without_e.mean()  # the curves compared are not all alike


@pytest.mark.slow
def test_sb3_path_gives_the_engine_curves_on_maze_after_the_drift() -> None:
    """Maze-v0 after the drift, from the same pre-trained Q, the scheme through IncrementalAdapt, 20 seeds.

    (The direct methods on Maze-v0 cost ~10^4 steps an episode: too slow through SB3 for a test;
    SimpleMaze-v0 above compares them.)
    """
    problem = PROBLEMS["maze"]
    protocol = Protocol(episodes=6, pretrain_episodes=0)
    original, drifted = problem.tables(drifted=False), problem.tables(drifted=True)
    q_old, model_old, pre = pretrain(original, protocol, "epsilon_greedy", stage_rng(0, 0, "epsilon_greedy", "pretrain"))
    assert pre["optimal"]
    e = [after_drift("incremental", q_old, model_old, drifted, protocol, "epsilon_greedy", 0, i) for i in SEEDS]
    s = [after_drift_sb3("incremental", q_old, model_old, problem, protocol, "epsilon_greedy", 0, i) for i in SEEDS]
    for key in ("detector_steps", "neighbourhood_pairs"):
        a, b = (np.array([r[key] for r in rs], float) for rs in (e, s))
        assert _z(a, b) < 4, (key, a.mean(), b.mean())
    for first, last in ((0, 1), (1, 6)):
        a, b = (np.array([np.mean(r["steps"][first:last]) for r in rs]) for rs in (e, s))
        assert _z(a, b) < 4, (first, last, a.mean(), b.mean())
    assert all(r["drift_pairs"] == 2 for r in e + s)  # the 2 moves into the paper's obstacle
    assert all(r["adaptations"] == 1 for r in s)


@pytest.fixture(scope="module")
def simple_maze_pretrained():
    """SimpleMaze-v0's pre-trained Q and model (the engine's), shared by the per-method comparisons."""
    problem = PROBLEMS["simple-maze"]
    protocol = Protocol(episodes=15, pretrain_episodes=0)
    q_old, model_old, pre = pretrain(problem.tables(drifted=False), protocol, "epsilon_greedy",
                                     stage_rng(0, 0, "epsilon_greedy", "pretrain"))
    assert pre["optimal"]
    return problem, protocol, q_old, model_old


@pytest.mark.parametrize("method", [m for m in SB3_METHODS if m not in PAPER_METHODS])
@pytest.mark.slow
def test_sb3_path_gives_the_engine_curves_for_every_other_method(method: str, simple_maze_pretrained) -> None:
    """Each baseline and scheme variant through model.learn (its SB3 class or IncrementalAdapt's options) learns
    as the engine's method does from the same pre-trained Q: the same curve and costs within 4 standard errors."""
    problem, protocol, q_old, model_old = simple_maze_pretrained
    drifted = problem.tables(drifted=True)
    e = [after_drift(method, q_old, model_old, drifted, protocol, "epsilon_greedy", 0, i) for i in SEEDS]
    s = [after_drift_sb3(method, q_old, model_old, problem, protocol, "epsilon_greedy", 0, i) for i in SEEDS]
    for first, last in ((0, 3), (3, 15)):
        a, b = (np.array([np.mean(r["steps"][first:last]) for r in rs]) for rs in (e, s))
        assert _z(a, b) < 4, (first, last, a.mean(), b.mean())
    for key in ("detector_steps", "planning_backups"):
        a, b = (np.array([r.get(key, 0) for r in rs], float) for rs in (e, s))
        assert _z(a, b) < 4, (key, a.mean(), b.mean())
    assert sum(r["planning_backups"] for r in e) > 0 or method == "prql"  # a method that computes was compared


def test_sb3_path_refuses_a_method_it_does_not_have() -> None:
    problem = PROBLEMS["simple-maze"]
    q = np.zeros(problem.tables(False).next_state.shape)
    with pytest.raises(ValueError, match="'dyna' has no SB3 path; allowed: .*'replan'"):
        after_drift_sb3("dyna", q, empty_model(*q.shape), problem, Protocol(), "epsilon_greedy", 0, 0)


def test_runs_are_reproducible_and_independent() -> None:
    problem = PROBLEMS["simple-maze"]
    protocol = Protocol(episodes=30, pretrain_episodes=50)
    a = run_one(problem, protocol, "softmax", 3, 1)
    b = run_one(problem, protocol, "softmax", 3, 1)
    c = run_one(problem, protocol, "softmax", 3, 2)
    for method in PAPER_METHODS:
        np.testing.assert_array_equal(a["methods"][method]["steps"], b["methods"][method]["steps"])
    assert a["methods"]["incremental"]["detector_steps"] == b["methods"]["incremental"]["detector_steps"]
    assert not np.array_equal(a["methods"]["without"]["steps"], c["methods"]["without"]["steps"])


def test_default_protocol_on_maze_reproduces_the_measured_facts() -> None:
    """Default pre-training; incremental learning is on the new 43-step optimum from the first episode."""
    problem = PROBLEMS["maze"]
    protocol = Protocol(episodes=50)
    record = run_one(problem, protocol, "epsilon_greedy", 0, 0)
    assert record["optimal_steps"] == {"original": 37, "drifted": 43}
    assert record["pretrain"]["optimal"] and record["pretrain"]["episodes"] >= 5000
    inc = record["methods"]["incremental"]
    assert inc["optimal_at_start"] and inc["drift_pairs"] == 2 and inc["coverage_reached"]
    assert inc["detector_coverage"] >= Uniform().rho and 10_000 < inc["detector_steps"] < 60_000
    assert inc["total_steps"] == inc["learning_steps"] + inc["detector_steps"]
    assert np.mean(inc["steps"]) < 50
    assert np.mean(record["methods"]["with"]["steps"]) > 1000  # the old Q leads into the obstacle for long


def test_bad_protocol_values_are_refused() -> None:
    with pytest.raises(ValueError, match="episodes=0 must be an integer >= 1"):
        Protocol(episodes=0)
    with pytest.raises(ValueError, match="pretrain_episodes=30000 must be in"):
        Protocol(pretrain_episodes=30_000)
    with pytest.raises(ValueError, match="method 'both' is unknown"):
        after_drift("both", np.zeros((4, 4)), empty_model(4, 4), PROBLEMS["maze"].tables(True), Protocol(),
                    "softmax", 0, 0)
