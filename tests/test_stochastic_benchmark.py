"""``sb3-incrl benchmark`` on NS-Gym's slip changes: the exact limit of a stochastic chain, the CLI's files and resume,
refused arguments."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from sb3_incrl.cli import main
from sb3_incrl.core.change_test import empty_stats
from sb3_incrl.core.model import empty_model
from sb3_incrl.core.qlearning import EPSILON_GREEDY
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.stochastic import (
    EPISODES, STEPS, from_deterministic, learn_steps, new_cursor, optimal_values, stochastic_table,
)
from sb3_incrl.experiments.engine import Protocol
from sb3_incrl.experiments.limits import behaviour_policy, expected_episode_length, physical_limit
from sb3_incrl.experiments.problems import PROBLEMS, STOCHASTIC_PROBLEMS
from sb3_incrl.experiments.stochastic_methods import StochasticProtocol, run_one_stochastic

from conftest import benchmark_summary


def _two_states():
    """State 0, action 0: ends (reward 1) or goes to 1, 1/2 each; action 1 stays. State 1, action 0: ends with 1/4
    (reward 1), back to 0 with 3/4; action 1 stays. Action 0 is optimal in both states."""
    next_state = [[[0, 1], [0, 0]], [[1, 0], [1, 1]]]
    probability = [[[0.5, 0.5], [1.0, 0.0]], [[0.25, 0.75], [1.0, 0.0]]]
    terminal = [[[True, False], [False, False]], [[True, False], [False, False]]]
    reward = [[[1.0, 0.0], [0.0, 0.0]], [[1.0, 0.0], [0.0, 0.0]]]
    return stochastic_table(next_state, probability, terminal, reward, 0)


def test_the_stochastic_chain_solved_by_hand() -> None:
    """epsilon = 1/2: pi(0) = 3/4, pi(1) = 1/4. t0 = 1 + 3/4 (1/2 t1) + 1/4 t0, t1 = 1 + 3/4 (3/4 t0) + 1/4 t1
    -> t0 = 16/5; with the cap H = 2: E[min(T, 2)] = 1 + P(T > 1) = 1 + (1 - 3/4 * 1/2) = 13/8."""
    table = _two_states()
    q_star = optimal_values(table, 0.9)[0]
    assert np.all(q_star[:, 0] > q_star[:, 1])
    pi = behaviour_policy(q_star, "epsilon_greedy", 0.5)
    uncapped = expected_episode_length(table, pi, 10_000)
    assert uncapped.steps == pytest.approx(16 / 5, rel=1e-12) and not uncapped.exact_cap
    capped = expected_episode_length(table, pi, 2)
    assert capped.exact_cap and capped.steps == pytest.approx(13 / 8, rel=1e-12)


def test_a_deterministic_world_as_one_outcome_per_pair_has_the_same_limit() -> None:
    tables = PROBLEMS["simple-maze"].tables(True)
    protocol = Protocol(episodes=200)
    as_k1 = from_deterministic(tables.next_state, tables.reward, tables.terminal, tables.start)
    deterministic, stochastic = (physical_limit(t, protocol, "epsilon_greedy") for t in (tables, as_k1))
    np.testing.assert_allclose(stochastic.per_episode, deterministic.per_episode, rtol=1e-10)
    assert stochastic.optimal_steps == pytest.approx(tables.optimal_steps)  # epsilon 0: the route, surely


@pytest.mark.parametrize("name", list(STOCHASTIC_PROBLEMS))
def test_the_learners_own_steps_acting_with_q_star_sample_the_exact_expectation(name: str) -> None:
    """learn_steps with alpha = 0 acts with the new world's Q* and never changes it: its mean episode length
    over 3000 episodes (epsilon 0.1, the world's cap) is within 4 standard errors of the exact expectation."""
    problem = STOCHASTIC_PROBLEMS[name]
    table, cap = problem.tables(True), problem.max_episode_steps
    q = optimal_values(table, 0.99)[0]
    frozen = q.copy()
    S, A, K = table.next_state.shape
    model, stats, cursor, rng = empty_model(S, A, 2 * K), empty_stats(S, A, 2 * K), new_cursor(table), make_rng(5)
    lengths = np.zeros(3000)
    for e in range(lengths.size):
        before = cursor[STEPS]
        learn_steps(q, model, stats, table, EPSILON_GREEDY, 0.1, 0.0, 0.99, cap, np.inf, cap, cursor, rng, True)
        assert cursor[EPISODES] == e + 1  # stopped at the episode's end
        lengths[e] = cursor[STEPS] - before
    np.testing.assert_array_equal(q, frozen)
    exact = expected_episode_length(table, behaviour_policy(q, "epsilon_greedy", 0.1), cap)
    se = lengths.std(ddof=1) / np.sqrt(lengths.size)
    assert abs(lengths.mean() - exact.steps) < 4 * se, (lengths.mean(), exact, se)
    assert lengths.max() <= cap


ARGS = ["benchmark", "--problems", "ns-cliffwalking-slip", "--methods", "with,incremental", "--episodes", "30",
        "--jobs", "1", "--no-progress"]


def test_a_stochastic_matrix_writes_files_that_load_back_and_resumes(tmp_path: Path, capsys) -> None:
    summary = benchmark_summary(ARGS, tmp_path, "--runs", "2")
    assert summary["computed_runs"] == 2 and summary["config"]["explorations"] == ["epsilon_greedy"]
    cells = {c["method"]: c for c in summary["cells"]}
    problem, protocol = STOCHASTIC_PROBLEMS["ns-cliffwalking-slip"], StochasticProtocol(episodes=30)
    limit = physical_limit(problem.tables(True), protocol.for_problem(problem), "epsilon_greedy")
    assert summary["limits"]["ns-cliffwalking-slip/epsilon_greedy"]["total"] == pytest.approx(limit.total)
    fresh = [run_one_stochastic(problem, protocol, "epsilon_greedy", 0, i, ["with", "incremental"]) for i in (0, 1)]
    for method, cell in cells.items():
        totals = [r["methods"][method]["total_steps"] for r in fresh]
        assert cell["total_steps"] == pytest.approx(np.mean(totals))  # same seed, same numbers
        assert cell["ratio_to_limit"] == pytest.approx(np.mean(totals) / limit.total)
    # slip 1/0/0/0 -> 0.7/0.1/0.1/0.1: new successors after a deterministic record, found by the change test
    assert cells["incremental"]["changes_found"] > 0 and cells["incremental"]["planning_backups"] > 0
    assert cells["with"]["changes_found"] == 0 and cells["with"]["planning_backups"] == 0
    record = json.loads((tmp_path / "runs" / "ns-cliffwalking-slip" / "epsilon_greedy" / "run_0000.json").read_text())
    for key in ("learning_steps", "detector_steps", "total_steps", "planning_backups", "seconds", "episodes_to_optimal"):
        assert key in record["methods"]["incremental"]
    assert len(record["methods"]["incremental"]["steps"]) == 30 and record["pretrain"]["optimal"]
    with open(tmp_path / "matrix.csv") as handle:
        assert [r["kind"] for r in csv.DictReader(handle)] == ["stochastic", "stochastic"]
    with open(tmp_path / "runs.csv") as handle:
        assert len(list(csv.DictReader(handle))) == 2 * 2
    assert (tmp_path / "ratio_epsilon_greedy.png").is_file() and (tmp_path / "ns-cliffwalking-slip.png").is_file()
    assert "| ns-cliffwalking-slip | incremental |" in capsys.readouterr().out

    run_file = tmp_path / "runs" / "ns-cliffwalking-slip" / "epsilon_greedy" / "run_0001.json"
    mtime = run_file.stat().st_mtime_ns
    more = benchmark_summary(ARGS, tmp_path, "--runs", "3")
    assert more["resumed_runs"] == 2 and more["computed_runs"] == 1 and run_file.stat().st_mtime_ns == mtime


@pytest.mark.parametrize("argv, message", [
    (["--problems", "ns-frozenlake-slip"], "unknown problem 'ns-frozenlake-slip'; allowed: all, or a comma-separated"),
    (["--problems", "ns-frozenlake-8x8-slip", "--methods", "with,dyna-q"],
     "method 'dyna-q' cannot run on 'ns-frozenlake-8x8-slip' (a stochastic problem"),
    (["--problems", "maze,ns-cliffwalking-slip", "--methods", "prioritized-sweeping"],
     "method 'prioritized-sweeping' cannot run on 'ns-cliffwalking-slip' (a stochastic problem"),
    (["--problems", "ns-cliffwalking-slip", "--exploration", "softmax"],
     "exploration 'softmax' is not run on stochastic problems; allowed: ['epsilon_greedy']"),
])
def test_bad_arguments_for_stochastic_problems_exit_2_with_a_message(argv: list[str], message: str, tmp_path: Path,
                                                                      capsys) -> None:
    try:
        code = main(["benchmark", *argv, "--out", str(tmp_path / "out"), "--no-progress"])
    except SystemExit as exit_info:
        code = exit_info.code
    assert code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_the_api_refuses_a_planner_on_a_stochastic_problem() -> None:
    with pytest.raises(ValueError, match=r"a deterministic table\); allowed: \['without', 'with', 'incremental', 'incremental-remeasure', 'replan'\]"):
        run_one_stochastic(STOCHASTIC_PROBLEMS["ns-cliffwalking-slip"], StochasticProtocol(), "epsilon_greedy", 0, 0,
                           ["dyna-q"])
    with pytest.raises(ValueError, match="pretrain_steps=5 must be in"):
        StochasticProtocol(pretrain_steps=5, pretrain_max_steps=4)


def test_the_remeasuring_method_replans_from_new_records_and_incremental_does_not() -> None:
    """FrozenLake 0.8/0.1/0.1 -> uniform, 60 episodes: both find the change; only the re-measuring method forgets
    the other records and re-plans as their new evidence doubles (core.stochastic.remeasure_after_change)."""
    record = run_one_stochastic(STOCHASTIC_PROBLEMS["ns-frozenlake-8x8-slip"], StochasticProtocol(episodes=60),
                                "epsilon_greedy", 0, 0, ["incremental", "incremental-remeasure"])
    plain, remeasured = record["methods"]["incremental"], record["methods"]["incremental-remeasure"]
    assert plain["changes_found"] >= 1 and remeasured["changes_found"] >= 1
    assert plain["replans"] == 0 and remeasured["replans"] > 0
    assert remeasured["planning_backups"] > 0 and remeasured["learning_steps"] == sum(remeasured["steps"])
