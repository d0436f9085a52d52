"""``sb3-incrl reproduce warehouse``: routes judged by return, the drift types' results, the outputs."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from sb3_incrl.cli import main
from sb3_incrl.envs import shortest_path_lengths
from sb3_incrl.experiments.engine import Protocol, greedy_route, greedy_route_is_optimal, pretrain, stage_rng
from sb3_incrl.experiments.methods import PAPER_METHODS
from sb3_incrl.experiments.problems import EXPERIMENTS, PROBLEMS, WAREHOUSE_DRIFTS, Problem, Tables

RUNS, EPISODES = 4, 200
WAREHOUSE = EXPERIMENTS["warehouse"]
#: drift types that change transitions (a detour is longer): fewer steps per episode means sooner on the new route
TRANSITION_DRIFTS = ("pod", "aisle", "station")


@pytest.fixture(scope="module")
def reproduction(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("warehouse")
    args = ["reproduce", "warehouse", "--runs", str(RUNS), "--episodes", str(EPISODES), "--jobs", "2",
            "--out", str(out), "--no-progress"]
    assert main(args) == 0
    with open(out / "summary.json") as handle:
        return out, json.load(handle)


def route_return(route: list[int], tables: Tables, gamma: float = 0.95) -> float:
    """Discounted return of a route given as states (each move goes to a different cell, so its action is unique)."""
    total = 0.0
    for t, (s, s_next) in enumerate(zip(route[:-1], route[1:])):
        (action,) = np.flatnonzero(tables.next_state[s] == s_next)
        total += gamma ** t * tables.reward[s, action]
    assert tables.terminal[route[-2], action], "the route ends at the station"
    return total


def test_each_drift_affects_exactly_its_robots() -> None:
    """A part's robots are those whose V*(start) the drift changes (value iteration on every robot's table)."""
    for part, (drift, robots) in WAREHOUSE_DRIFTS.items():
        changed = set()
        for robot in range(4):
            problem = Problem(f"check-{part}-{robot}", "sb3_incrl/Warehouse-v0", (drift,), env_kwargs={"robot": robot})
            if problem.tables(True).optimal_return != pytest.approx(problem.tables(False).optimal_return, abs=1e-9):
                changed.add(robot)
        assert changed == set(robots), part
        assert [p.env_kwargs["robot"] for p in WAREHOUSE.parts[part]] == list(robots)


def test_greedy_routes_are_judged_by_return_not_length() -> None:
    """Under congestion the pre-trained route is still the shortest (17 steps) but no longer optimal."""
    problem = PROBLEMS["warehouse-congestion-r0"]
    original, drifted = problem.tables(False), problem.tables(True)
    assert (original.optimal_steps, drifted.optimal_steps) == (17, 21)
    assert shortest_path_lengths(drifted.next_state, drifted.terminal, drifted.start) == 17
    assert drifted.optimal_return == pytest.approx(100 * 0.95 ** 20)
    q, _, record = pretrain(original, Protocol(), "epsilon_greedy", stage_rng(0, 0, "epsilon_greedy", "pretrain"))
    assert record["optimal"] and len(record["route"]) - 1 == 17
    assert greedy_route(q, drifted) == record["route"]  # same moves in the drifted layout: still 17 steps
    assert not greedy_route_is_optimal(q, drifted.next_state, drifted.reward, drifted.terminal, drifted.start, 0.95,
                                       drifted.optimal_return)
    assert route_return(record["route"], drifted) < drifted.optimal_return - 1
    # on the maze both judgements agree: the value-optimal path is the shortest one
    maze = PROBLEMS["maze"].tables(True)
    assert maze.optimal_steps == shortest_path_lengths(maze.next_state, maze.terminal, maze.start) == 43


@pytest.mark.slow
def test_incremental_learning_beats_both_direct_methods_on_every_drift_type(reproduction) -> None:
    _, data = reproduction
    assert list(data["summary"]) == list(WAREHOUSE_DRIFTS)
    for part, by_exploration in data["summary"].items():
        robots = len(WAREHOUSE_DRIFTS[part][1])
        for exploration, summary in by_exploration.items():
            assert summary["runs"] == RUNS * robots and summary["pretrain"]["optimal_runs"] == RUNS * robots
            m = summary["methods"]
            early = {k: m[k]["mean_steps_early"] for k in PAPER_METHODS}
            inc = m["incremental"]
            assert inc["detector_steps"] > 0 == m["with"]["detector_steps"]
            # measured: 0-2 episodes, against 8-182 (or never) for the direct methods
            assert inc["episodes_to_optimal"] <= 2.5, (part, exploration, inc["episodes_to_optimal"])
            if part != "congestion":
                assert inc["total_steps"] < min(m["without"]["total_steps"], m["with"]["total_steps"])
            if part in TRANSITION_DRIFTS:
                assert early["incremental"] < min(early["without"], early["with"]), (part, exploration, early)
                assert inc["runs_never_optimal"] == 0
            else:
                # a pure reward change: the old route is shorter than the new optimum, so steps cannot rank the
                # methods; RL with pi*_old keeps it (fewest steps) and never finds the optimal route
                assert early["with"] < early["incremental"] < early["without"], (exploration, early)
                assert m["with"]["runs_never_optimal"] == RUNS * robots
                assert inc["runs_never_optimal"] <= 1 and inc["total_steps"] < m["without"]["total_steps"]


# slow tier with the two other tests of the 'reproduction' fixture (a reproduction with two workers, the file's
# long part); the default tier keeps test_warehouse.py's checks of the same routes on the engine
@pytest.mark.slow
def test_pictures_show_optimal_routes_before_and_incremental_routes_after(reproduction) -> None:
    out, _ = reproduction
    for part, problems in WAREHOUSE.parts.items():
        for problem in problems:
            original, drifted = problem.tables(False), problem.tables(True)
            for exploration in ("epsilon_greedy", "softmax"):
                with open(out / "runs" / problem.name / exploration / "run_0000.json") as handle:
                    record = json.load(handle)
                assert route_return(record["pretrain"]["route"], original) == pytest.approx(original.optimal_return)
                if record["methods"]["incremental"]["episodes_to_stable_optimal"] >= 0:
                    assert route_return(record["methods"]["incremental"]["route"], drifted) == pytest.approx(
                        drifted.optimal_return)
        image = matplotlib.image.imread(out / f"warehouse_{part}_routes.png")
        assert image.ndim == 3 and image.shape[0] > 300 and image.shape[1] > 800


@pytest.mark.slow
def test_outputs_exist_load_back_and_resume(reproduction) -> None:
    out, data = reproduction
    problems = WAREHOUSE.problems
    with open(out / "steps.csv") as handle:
        rows = list(csv.reader(handle))
    assert rows[0][:5] == ["problem", "exploration", "method", "run", "1"] and len(rows[0]) == 4 + EPISODES
    assert len(rows) == 1 + len(problems) * 2 * len(PAPER_METHODS) * RUNS
    assert {r[0] for r in rows[1:]} == {p.name for p in problems}
    assert sorted(data["problems"]) == sorted(p.name for p in problems)
    for part in WAREHOUSE_DRIFTS:
        png = out / f"warehouse_{part}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    # the part's curve is the mean over its robots' runs
    pod_robots = {p.name for p in WAREHOUSE.parts["pod"]}
    pod = np.array([r[4:] for r in rows[1:] if r[0] in pod_robots and r[1:3] == ["softmax", "incremental"]], float)
    assert pod.shape == (3 * RUNS, EPISODES)
    summary = data["summary"]["pod"]["softmax"]["methods"]["incremental"]
    assert summary["mean_steps_early"] == pytest.approx(pod[:, :100].mean())
    # a second call with the same arguments computes nothing and gives the same summary
    assert main(["reproduce", "warehouse", "--runs", str(RUNS), "--episodes", str(EPISODES), "--out", str(out),
                 "--no-progress"]) == 0
    with open(out / "summary.json") as handle:
        again = json.load(handle)
    timing = json.loads((out / "timing.json").read_text())
    assert timing["computed"]["runs"] == 0 and timing["resumed"]["runs"] == len(problems) * 2 * RUNS
    assert again == data
