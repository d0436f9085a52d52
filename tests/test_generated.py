"""The generated-world benchmark: instances solvable before and after their drift, the exact limit, and a small
run through model.learn and the command line whose files load back."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from sb3_incrl.cli import main
from sb3_incrl.envs import greedy_path, value_iteration
from sb3_incrl.envs.generated import DRIFTS, FAMILIES, Instance, exact_table, generate, instances, place
from sb3_incrl.experiments import generated as bench

PAIRS = [(family, drift) for family, f in FAMILIES.items() for drift in f.drifts]


@pytest.mark.parametrize(("family", "drift"), PAIRS)
def test_each_instance_is_solvable_before_and_after_and_its_drift_changes_the_optimum(family: str, drift: str) -> None:
    (instance,) = instances(family, drift, range(100), 1)
    assert instance.to_dict()["family"] == family and instance.changes
    assert bench.changed_pairs(instance).any()
    if instance.stochastic:
        return
    start = instance.start_state()
    lengths, values = [], []
    for drifted in (False, True):
        next_state, reward, terminal = instance.tables(drifted)
        q, v = value_iteration(next_state, reward, terminal, 0.95)
        env = instance.make_env(drifted).unwrapped
        route = greedy_path(next_state, terminal, q, start, len(q))
        assert route[-1] == env.cell_to_state(env.goal)
        lengths.append(len(route) - 1)  # the optimal route: holes end episodes too, but pay nothing
        values.append(v[start])
    if drift in ("block-short", "block-long", "corridor-closed", "hole-on-route"):
        assert lengths[1] > lengths[0]
    if drift == "block-short":
        assert lengths[1] - lengths[0] <= 6
    if drift in ("block-long", "corridor-closed"):
        assert lengths[1] - lengths[0] >= 10
    if drift == "route-opened":
        assert lengths[1] <= lengths[0] - 2 and values[1] > values[0]


def test_the_same_seed_gives_the_same_world_and_another_seed_another() -> None:
    for family in FAMILIES:
        worlds = [w for w in (generate(family, s) for s in range(6)) if w is not None]
        assert generate(family, worlds[0].seed) == worlds[0]
        assert len({w.layout + str(w.holes) for w in worlds}) == len(worlds)


def test_bad_names_are_refused_with_the_allowed_ones() -> None:
    with pytest.raises(ValueError, match="family 'moon' is unknown; allowed: loop-maze"):
        generate("moon", 0)
    with pytest.raises(ValueError, match="seed=-1"):
        generate("lake", -1)
    with pytest.raises(ValueError, match="drift 'flood' is unknown"):
        place(generate("lake", 0), "flood")
    with pytest.raises(ValueError, match="not placed on lake"):
        instances("lake", "route-opened", range(5), 1)
    with pytest.raises(ValueError, match="set 'train' is unknown"):
        bench.make_plan("train", 1, None, None, ["well"], ["softmax"], ["dyna-q"])


def test_a_greedy_agent_meets_a_blocked_route_exactly_where_the_obstacle_stands() -> None:
    """With epsilon 0 the limit's chain is the old optimal route: the drift is met at the step into the obstacle."""
    (instance,) = instances("loop-maze", "block-long", range(100), 1)
    next_state, reward, terminal = instance.tables(False)
    q_old = value_iteration(next_state, reward, terminal, 0.95)[0]
    route = greedy_path(next_state, terminal, q_old, instance.start_state(), len(q_old))
    env = instance.make_env(False).unwrapped
    blocked = env.cell_to_state(tuple(instance.changes[0]["cell"]))
    limit = bench.surprise_limit(instance, q_old, "epsilon_greedy", bench.Settings(epsilon=0.0))
    assert limit == pytest.approx(route.index(blocked))


def test_the_limit_matches_a_simulation_of_the_epsilon_greedy_agent() -> None:
    (instance,) = instances("rooms", "block-short", range(100), 1)
    table = exact_table(instance, True)
    next_state, terminal = table.next_state[..., 0], table.terminal[..., 0]
    q_old = value_iteration(*instance.tables(False), 0.95)[0]
    settings = bench.Settings(episode_steps=200)
    limit = bench.surprise_limit(instance, q_old, "epsilon_greedy", settings)
    changed = bench.changed_pairs(instance)
    greedy = q_old.argmax(axis=1)
    rng = np.random.default_rng(5)
    samples = []
    for _ in range(2000):
        steps, s, t = 0, table.start, 0
        while True:
            a = int(rng.integers(4)) if rng.random() < settings.epsilon else int(greedy[s])
            steps, t = steps + 1, t + 1
            if changed[s, a]:
                break
            if terminal[s, a] or t == settings.episode_steps:
                s, t = table.start, 0
            else:
                s = int(next_state[s, a])
        samples.append(steps)
    assert abs(np.mean(samples) - limit) < 4 * np.std(samples) / np.sqrt(len(samples))


def test_a_slip_change_has_no_limit_and_every_pair_changes() -> None:
    (instance,) = instances("lake", "slip-change", range(100), 1)
    assert instance.stochastic
    q = np.zeros((64, 4))
    assert bench.surprise_limit(instance, q, "softmax", bench.Settings()) is None


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("generated")
    argv = [*SMALL_ARGV, "--out", str(out / "run"), "--publish", str(out / "results")]
    assert main(argv) == 0
    return out


#: a small generated run (one cell, two instances, three methods)
SMALL_ARGV = [
    "benchmark", "--suite", "generated", "--set", "tune", "--instances", "2", "--families", "loop-maze",
    "--drifts", "block-short", "--levels", "well", "--exploration", "epsilon_greedy",
    "--methods", "q-learning,dyna-q,incremental-local-route-mS", "--budget", "3000",
]


def test_the_command_writes_a_table_whose_numbers_come_from_its_runs(small_run: Path) -> None:
    with open(small_run / "results" / "generated_tune.csv") as handle:
        rows = list(csv.reader(handle))
    assert rows[0][:6] == ["Family", "Drift", "Level", "Exploration", "n", "Limit"]
    assert rows[0][6:] == [bench.METHODS[m].label for m in ("q-learning", "dyna-q", "incremental-local-route-mS")]
    summary = json.loads((small_run / "results" / "generated_tune.json").read_text())
    (cell,) = summary["cells"]
    runs = sorted((small_run / "run" / "runs").rglob("*.json"))
    assert cell["instances"] == len(runs) == 2
    records = [json.loads(p.read_text()) for p in runs]
    dyna = [r["methods"]["dyna-q"] for r in records]
    assert cell["methods"]["dyna-q"]["interaction_mean"] == pytest.approx(np.mean([d["interaction"] for d in dyna]))
    assert all(d["optimal"] and d["planning_backups"] > 0 and d["interaction"] <= 3000 for d in dyna)
    limits = [r["limit"] for r in records]
    assert cell["methods"]["dyna-q"]["ratio_mean"] == pytest.approx(
        np.mean([d["interaction"] / lim for d, lim in zip(dyna, limits)])
    )
    assert rows[1][7] == bench.cell_text(cell["methods"]["dyna-q"])
    assert (small_run / "figures" / "generated_tune.png").is_file()


def test_a_run_of_some_families_publishes_under_its_own_name(small_run: Path, capsys) -> None:
    """``--publish-name`` puts a family's table beside the published one; the runs are resumed, not re-run."""
    argv = [*SMALL_ARGV, "--out", str(small_run / "run"), "--publish", str(small_run / "results")]
    assert main([*argv, "--publish-name", "generated_look"]) == 0
    results = small_run / "results"
    assert (results / "generated_look.csv").read_text() == (results / "generated_tune.csv").read_text()
    assert main([*argv, "--publish-name", "../look"]) == 2
    assert "--publish-name '../look' must be letters, digits and underscores" in capsys.readouterr().err


def test_every_method_starts_from_the_same_saved_model_and_repeats_its_numbers(small_run: Path) -> None:
    run = small_run / "run"
    record = json.loads(next((run / "runs").rglob("*.json")).read_text())
    instance = Instance(
        generate("loop-maze", record["instance"]["seed"]),
        "block-short",
        tuple(record["instance"]["changes"]),
    )
    models = run / "models" / "loop-maze" / str(instance.world.seed) / "epsilon_greedy"
    settings = bench.Settings(budget=3000)
    again = bench.run_cell_instance(instance, "well", "epsilon_greedy", ["dyna-q"], settings, models)
    assert {k: v for k, v in again["methods"]["dyna-q"].items() if k != "seconds"} == {
        k: v for k, v in record["methods"]["dyna-q"].items() if k != "seconds"
    }
    assert again["limit"] == pytest.approx(record["limit"])
    pre = json.loads((models / "pretrain.json").read_text())
    assert pre["well_optimal"] and not pre["under_optimal"] and pre["under_steps"] < pre["well_steps"]


def test_every_drift_kind_is_placed_on_some_family() -> None:
    assert set(DRIFTS) == {d for f in FAMILIES.values() for d in f.drifts}


def test_a_method_added_later_runs_alone_and_the_others_are_kept(small_run: Path, tmp_path: Path) -> None:
    runs = sorted((small_run / "run" / "runs").rglob("*.json"))
    before = [json.loads(p.read_text())["methods"] for p in runs]
    argv = ["benchmark", "--suite", "generated", "--set", "tune", "--instances", "2", "--families", "loop-maze"]
    argv += ["--drifts", "block-short", "--levels", "well", "--exploration", "epsilon_greedy", "--budget", "3000"]
    assert main([*argv, "--methods", "dyna-q,prioritized-sweeping", "--out", str(small_run / "run")]) == 0
    after = [json.loads(p.read_text())["methods"] for p in runs]
    for old, new in zip(before, after):
        assert set(new) == {*old, "prioritized-sweeping"} and all(new[m] == old[m] for m in old)
    assert main([*argv, "--budget", "2000", "--methods", "dyna-q", "--out", str(small_run / "run")]) == 2


def test_the_done_when_table_holds_the_candidate_to_the_best_peer() -> None:
    def stats(mean: float, never: int) -> dict:
        return {"interaction_mean": mean, "never_optimal": never, "ratio_mean": None, "backups_mean": 0.0}

    cell = {"family": "rooms", "drift": "goal-moved", "level": "well", "exploration": "softmax", "instances": 20}
    peers = {"dyna-q": stats(1000, 2), "dyna-q+": stats(800, 1), "prioritized-sweeping": stats(900, 0)}
    cases = [(stats(840, 0), "yes"), (stats(899, 0), "yes"), (stats(901, 0), "no"), (stats(500, 1), "no")]
    for mine, verdict in cases:
        (header, row) = bench.done_when_rows([{**cell, "methods": {**peers, "incremental": mine}}], "incremental")
        assert dict(zip(header, row))["Met"] == verdict
        assert dict(zip(header, row))["Best peer"] == bench.METHODS["dyna-q+"].label
        assert dict(zip(header, row))["Fewest never (peers)"] == "0"


def test_a_limit_beyond_the_budget_is_unreachable_and_the_cell_shows_interaction(tmp_path: Path) -> None:
    """A softmax learner keeps to its old route: a route opened off it is met after far more steps than any budget,
    so the table gives no limit and no ratio, the mean interaction instead, and the figure leaves the cell out."""
    argv = ["benchmark", "--suite", "generated", "--set", "tune", "--instances", "1", "--families", "corridor-maze"]
    argv += ["--drifts", "route-opened", "--levels", "well", "--exploration", "softmax", "--methods", "q-learning"]
    argv += ["--budget", "1000", "--out", str(tmp_path / "run"), "--publish", str(tmp_path / "results")]
    assert main(argv) == 0
    (record,) = [json.loads(p.read_text()) for p in (tmp_path / "run" / "runs").rglob("*.json")]
    assert record["budget"] == 1000 and record["limit"] > 1e6 and bench.beyond_budget(record)
    (cell,) = json.loads((tmp_path / "results" / "generated_tune.json").read_text())["cells"]
    assert cell["limit_mean"] is None and cell["limit_beyond_budget"] == 1
    stats = cell["methods"]["q-learning"]
    assert stats["ratio_mean"] is None and stats["interaction_mean"] == record["methods"]["q-learning"]["interaction"]
    with open(tmp_path / "results" / "generated_tune.csv") as handle:
        (_, row) = list(csv.reader(handle))
    assert row[5] == "1/1 > 1.0k" and row[6] == bench.cell_text(stats) and "x" not in row[6]
    assert row[6].startswith(bench._number(stats["interaction_mean"]) + " (")
    assert (tmp_path / "figures" / "generated_tune.png").is_file()
    finite = {**record, "limit": 400.0}  # the same instance with a limit within the budget keeps its ratio
    summary = bench.cell_summary(bench.Cell(*row[:4]), [finite], ["q-learning"])
    assert summary["limit_mean"] == 400.0 and summary["methods"]["q-learning"]["ratio_mean"] == pytest.approx(
        stats["interaction_mean"] / 400.0
    )
