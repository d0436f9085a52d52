"""``sb3-incrl benchmark`` on a tiny matrix: files that load back, resume, refused arguments."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from sb3_incrl.cli import main
from sb3_incrl.experiments.engine import Protocol
from sb3_incrl.experiments.limits import physical_limit
from sb3_incrl.experiments.methods import run_one
from sb3_incrl.experiments.problems import PROBLEMS

from conftest import benchmark_summary

ARGS = ["benchmark", "--problems", "simple-maze", "--methods", "with,incremental", "--exploration", "epsilon_greedy",
        "--episodes", "40", "--jobs", "1", "--no-progress"]


def test_a_tiny_matrix_writes_files_that_load_back_and_resumes(tmp_path: Path, capsys) -> None:
    summary = benchmark_summary(ARGS, tmp_path, "--runs", "2")
    assert summary["computed_runs"] == 2 and summary["resumed_runs"] == 0
    cells = {c["method"]: c for c in summary["cells"]}
    assert set(cells) == {"with", "incremental"}
    protocol = Protocol(episodes=40)
    limit = physical_limit(PROBLEMS["simple-maze"].tables(True), protocol, "epsilon_greedy").total
    fresh = [run_one(PROBLEMS["simple-maze"], protocol, "epsilon_greedy", 0, i, ["with", "incremental"]) for i in (0, 1)]
    for method, cell in cells.items():
        totals = [r["methods"][method]["total_steps"] for r in fresh]
        assert cell["total_steps"] == pytest.approx(np.mean(totals))  # the saved runs are the engine's runs
        assert cell["limit"] == pytest.approx(limit) and cell["ratio_to_limit"] == pytest.approx(np.mean(totals) / limit)
    assert cells["incremental"]["detector_steps"] > 0 and cells["incremental"]["planning_backups"] > 0
    assert cells["incremental"]["ratio_to_limit"] > 1  # nobody beats the physical limit
    with open(tmp_path / "matrix.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [(r["method"], float(r["total_steps"])) for r in rows] == [(m, cells[m]["total_steps"]) for m in ("with", "incremental")]
    with open(tmp_path / "runs.csv") as handle:
        assert len(list(csv.DictReader(handle))) == 2 * 2
    assert (tmp_path / "ratio_epsilon_greedy.png").stat().st_size > 0 and (tmp_path / "simple-maze.png").is_file()
    assert "| simple-maze | epsilon_greedy | incremental |" in capsys.readouterr().out

    run_file = tmp_path / "runs" / "simple-maze" / "epsilon_greedy" / "run_0001.json"
    mtime = run_file.stat().st_mtime_ns
    more = benchmark_summary(ARGS, tmp_path, "--runs", "3")  # resume: two runs kept, one computed
    assert more["resumed_runs"] == 2 and more["computed_runs"] == 1
    assert run_file.stat().st_mtime_ns == mtime


@pytest.mark.parametrize("argv, message", [
    (["--problems", "maze,lava"], "unknown problem 'lava'; allowed: all, or a comma-separated list of maze"),
    (["--methods", "dyna"], "unknown method 'dyna'; allowed: all, or a comma-separated list of without"),
    (["--runs", "0"], "0 must be >= 1"),
    (["--exploration", "greedy"], "invalid choice: 'greedy'"),
])
def test_bad_arguments_exit_2_with_a_message(argv: list[str], message: str, tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["benchmark", *argv, "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_an_out_holding_another_matrix_is_refused(tmp_path: Path, capsys) -> None:
    benchmark_summary(ARGS, tmp_path, "--runs", "1")
    other = [a if a != "with,incremental" else "with" for a in ARGS]
    assert main([*other, "--runs", "1", "--out", str(tmp_path)]) == 2
    assert "differs in: methods" in capsys.readouterr().err


def test_a_damaged_run_file_is_named_and_recomputed_with_resume(tmp_path: Path, capsys) -> None:
    first = benchmark_summary(ARGS, tmp_path, "--runs", "1")
    damaged = tmp_path / "runs" / "simple-maze" / "epsilon_greedy" / "run_0000.json"
    damaged.write_text('{"problem": ')
    assert main([*ARGS, "--runs", "1", "--out", str(tmp_path)]) == 2
    assert "run_0000.json" in capsys.readouterr().err
    again = benchmark_summary(ARGS, tmp_path, "--runs", "1", "--resume")
    assert again["computed_runs"] == 1
    assert [c["total_steps"] for c in again["cells"]] == [c["total_steps"] for c in first["cells"]]


def test_the_published_pivots_pool_runs_show_their_cells_and_refuse_two_runs_that_disagree(tmp_path: Path) -> None:
    from sb3_incrl.experiments import benchmark

    three = benchmark_summary(ARGS, tmp_path / "three", "--runs", "3")
    one = json.loads(json.dumps(three))
    one["cells"] = [{**c, "method": "without", "runs": 1, "runs_never_optimal": 1} for c in three["cells"][:1]]
    cells = benchmark.pooled_cells([three, three, one])  # the same cell twice is one measurement
    rows = benchmark.pivot(cells, "epsilon_greedy", [("incremental", "inc"), ("without", "scratch"), ("dyna-q", "dq")],
                           ["simple-maze"], benchmark.ratio_cell)
    incremental = cells["simple-maze", "epsilon_greedy", "incremental"]
    assert incremental["ratio_to_limit"] == pytest.approx(5.675, abs=5e-4)  # 3 decimals below 10, 1 above
    assert rows == [["method", "SimpleMaze-v0"], ["inc", "5.675"], ["scratch", "128.4 (1 of 1 never)"], ["dq", "-"]]
    protocol = Protocol(episodes=40)
    records = [run_one(PROBLEMS["simple-maze"], protocol, "epsilon_greedy", 0, i, ["incremental"]) for i in range(3)]
    before = [int(np.sum(r["methods"]["incremental"]["steps"][: r["methods"]["incremental"]["episodes_to_optimal"]]))
              + r["methods"]["incremental"]["detector_steps"] for r in records]
    assert incremental["runs_never_optimal"] == 0 and incremental["steps_to_optimal_median"] == np.median(before)
    assert benchmark.steps_to_optimal_text(incremental) == f"{np.mean(before):,.0f}, {np.median(before):,.0f}"

    edited = json.loads(json.dumps(three))
    edited["cells"][1]["total_steps"] += 1
    with pytest.raises(ValueError, match="two pooled runs disagree on the cell simple-maze/epsilon_greedy/incremental"):
        benchmark.pooled_cells([three, edited])
