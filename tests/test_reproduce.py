"""``sb3-incrl reproduce``: the small reproduction's summary, its files, resume, bad arguments, Ray."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sb3_incrl.cli import main
from sb3_incrl.experiments.dispatch import run_tasks
from sb3_incrl.experiments.engine import Protocol
from sb3_incrl.experiments.methods import run_one
from sb3_incrl.experiments.problems import PROBLEMS


def _reproduce(out: Path, *extra: str) -> dict:
    assert main(["reproduce", *extra, "--out", str(out), "--no-progress"]) == 0
    with open(out / "summary.json") as handle:
        return json.load(handle)


@pytest.mark.parametrize("problem", ["maze", "simple-maze"])
@pytest.mark.slow
def test_small_reproduction_incremental_learning_beats_both_direct_methods(problem: str, tmp_path: Path) -> None:
    data = _reproduce(tmp_path, problem, "--runs", "10", "--episodes", "100", "--jobs", "2")
    for exploration in ("epsilon_greedy", "softmax"):
        methods = data["summary"][exploration]["methods"]
        early = {m: methods[m]["mean_steps_early"] for m in methods}
        assert early["incremental"] < early["with"] and early["incremental"] < early["without"], (exploration, early)
        assert methods["incremental"]["detector_steps"] > 0 == methods["with"]["detector_steps"]
        assert data["summary"][exploration]["pretrain"]["optimal_runs"] == 10
    with open(tmp_path / "steps.csv") as handle:
        rows = list(csv.reader(handle))
    assert rows[0][:4] == ["exploration", "method", "run", "1"] and len(rows[0]) == 3 + 100
    assert len(rows) == 1 + 2 * 3 * 10
    for exploration in ("epsilon_greedy", "softmax"):
        png = tmp_path / f"{problem}_{exploration}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def _run_files(out: Path) -> dict[str, int]:
    return {str(p.relative_to(out)): p.stat().st_mtime_ns for p in sorted((out / "runs").rglob("run_*.json"))}


@pytest.mark.slow
def test_an_interrupted_reproduction_resumes_without_losing_or_repeating_runs(tmp_path: Path) -> None:
    args = ["reproduce", "maze", "--runs", "8", "--episodes", "200", "--exploration", "softmax", "--jobs", "1",
            "--out", str(tmp_path), "--no-progress"]
    proc = subprocess.Popen([sys.executable, "-m", "sb3_incrl", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL,  # SIGINT's default, even under a background job (which ignores it)
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while len(_run_files(tmp_path) if (tmp_path / "runs").exists() else {}) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    kept = _run_files(tmp_path)
    assert 2 <= len(kept) < 8, "the interruption came too late to test resuming"
    assert not (tmp_path / "summary.json").exists()

    _reproduce(tmp_path, *args[1:-3])
    timing = json.loads((tmp_path / "timing.json").read_text())
    assert timing["resumed"]["runs"] == len(kept) and timing["computed"]["runs"] == 8 - len(kept)
    after = _run_files(tmp_path)
    assert len(after) == 8
    assert all(after[name] == mtime for name, mtime in kept.items())  # finished runs were not redone
    assert not [p for p in tmp_path.rglob("*") if ".tmp" in p.name]
    with open(tmp_path / "steps.csv") as handle:
        rows = list(csv.reader(handle))[1:]
    assert sorted((r[1], int(r[2])) for r in rows) == sorted((m, i) for m in ("without", "with", "incremental")
                                                             for i in range(8))
    # a resumed run has the numbers it would have had without the interruption
    fresh = run_one(PROBLEMS["maze"], Protocol(episodes=200), "softmax", 0, 7)
    with open(tmp_path / "runs" / "softmax" / "run_0007.json") as handle:
        saved = json.load(handle)
    assert saved["methods"]["with"]["steps"] == fresh["methods"]["with"]["steps"].tolist()


@pytest.mark.parametrize("argv, message", [
    (["reproduce", "warehouse-9"], "invalid choice: 'warehouse-9'"),
    (["reproduce", "maze", "--runs", "0"], "0 must be >= 1"),
    (["reproduce", "maze", "--jobs", "0"], "0 is not allowed"),
    (["reproduce", "maze", "--engine", "gpu"], "invalid choice: 'gpu'"),
])
def test_bad_arguments_exit_2_with_a_message_and_write_nothing(argv, message, tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_an_out_that_is_a_file_is_refused_and_left_alone(tmp_path, capsys) -> None:
    target = tmp_path / "results.txt"
    target.write_text("keep me")
    with pytest.raises(SystemExit) as exit_info:
        main(["reproduce", "maze", "--out", str(target)])
    assert exit_info.value.code == 2
    assert "exists and is not a directory" in capsys.readouterr().err
    assert target.read_text() == "keep me"


def test_an_out_holding_another_experiment_is_refused(tmp_path, capsys) -> None:
    _reproduce(tmp_path, "simple-maze", "--runs", "2", "--episodes", "20", "--jobs", "1")
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")}
    assert main(["reproduce", "simple-maze", "--runs", "2", "--episodes", "30", "--out", str(tmp_path)]) == 2
    assert "differs in: protocol" in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")} == before


@pytest.mark.slow
def test_runs_through_a_local_ray_instance_give_the_same_numbers() -> None:
    ray = pytest.importorskip("ray", reason="the optional extra 'ray' (pip install 'sb3-incrl[ray]') is not installed")
    problem, protocol = PROBLEMS["simple-maze"], Protocol(episodes=20, pretrain_episodes=50)
    tasks = [(problem, protocol, "epsilon_greedy", 5, i) for i in range(3)]
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        through_ray = sorted(run_tasks(run_one, tasks, jobs=2, backend="ray"), key=lambda r: r["run"])
    finally:
        ray.shutdown()
    assert [r["run"] for r in through_ray] == [0, 1, 2]
    for record, task in zip(through_ray, tasks):
        local = run_one(*task)
        np.testing.assert_array_equal(record["methods"]["incremental"]["steps"], local["methods"]["incremental"]["steps"])
        assert record["methods"]["incremental"]["detector_steps"] == local["methods"]["incremental"]["detector_steps"]
