"""``sb3-incrl train`` / ``enjoy`` end to end, and the TensorBoard scalars of docs/tensorboard.md."""

from __future__ import annotations

import json
import pathlib
import re

import gymnasium as gym
import numpy as np
import pytest
import yaml
from PIL import Image
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_incrl import TabularQ
from sb3_incrl.cli import main
from tests.conftest import drifted_env, greedy_steps, table_of

MAZE, SIMPLE = "sb3_incrl/Maze-v0", "sb3_incrl/SimpleMaze-v0"
DOCS = pathlib.Path(__file__).resolve().parent.parent / "docs" / "tensorboard.md"
# The shipped Maze-v0 section, shortened: 200k steps, epsilon at 0.05 from 60k, the drift at 150k.
MAZE_RUN = [
    "train", "--algo", "tabular_q", "--env", MAZE, "--seed", "0", "-n", "200000", "--verbose", "0",
    "--eval-freq", "100000", "--eval-episodes", "1", "--save-freq", "100000",
    "-params", "exploration_fraction:0.3",
    "env_wrapper:[{sb3_incrl.envs.drift.DriftSchedule: {drifts: [{at_timestep: 150000, kind: add_obstacle, cell: [13, 10]}]}}]",
]
SOFTMAX_RUN = [
    "train", "--env", SIMPLE, "--seed", "3", "-n", "40000", "--eval-freq", "-1", "--verbose", "0",
    "-params", "exploration:softmax", "learning_rate:lin_0.5",
]


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    root = tmp_path_factory.mktemp("runs")
    assert main([*MAZE_RUN, "-f", str(root), "-tb", str(root / "tb")]) == 0
    assert main([*SOFTMAX_RUN, "-f", str(root), "-tb", str(root / "tb")]) == 0
    assert main([*SOFTMAX_RUN, "-f", str(root)]) == 0  # same seed, next folder
    return root


def run_dir(logs: pathlib.Path, env_id: str, k: int = 1) -> pathlib.Path:
    return logs / "tabular_q" / f"{env_id.replace('/', '-')}_{k}"


def test_run_folder_layout_as_rl_zoo3(logs: pathlib.Path) -> None:
    run = run_dir(logs, MAZE)
    files = {p.relative_to(run).as_posix() for p in run.rglob("*")}
    assert {
        "sb3_incrl-Maze-v0.zip", "0.monitor.csv", "best_model.zip", "evaluations.npz",
        "rl_model_100000_steps.zip", "rl_model_200000_steps.zip", "adaptation_history.json",
        "sb3_incrl-Maze-v0/config.yml", "sb3_incrl-Maze-v0/args.yml", "sb3_incrl-Maze-v0/command.txt",
    } <= files
    config = yaml.safe_load((run / "sb3_incrl-Maze-v0" / "config.yml").read_text())
    assert config["n_timesteps"] == 200_000 and config["exploration_fraction"] == 0.3  # -n and -params applied
    assert config["env_wrapper"][0]["sb3_incrl.envs.drift.DriftSchedule"]["drifts"][0]["at_timestep"] == 150_000
    args = yaml.safe_load((run / "sb3_incrl-Maze-v0" / "args.yml").read_text())
    assert args["env"] == MAZE and args["seed"] == 0


def test_saved_model_walks_the_new_optimal_path(logs: pathlib.Path) -> None:
    model = TabularQ.load(run_dir(logs, MAZE) / "sb3_incrl-Maze-v0.zip")
    drifted, original = table_of(drifted_env(MAZE)), table_of(gym.make(MAZE))
    assert drifted.optimal_steps > original.optimal_steps  # the obstacle cuts the old path
    assert greedy_steps(model.q_table, drifted) == drifted.optimal_steps
    assert model.num_timesteps == 200_000 and model.exploration_fraction == 0.3
    history = json.loads((run_dir(logs, MAZE) / "adaptation_history.json").read_text())
    assert len(history) == 1 and history[0]["timestep"] >= 150_000 and history[0]["drift_pairs"] >= 1
    assert model.adaptation_history[0]["drift_pair_list"] == history[0]["drift_pair_list"]


def test_eval_env_follows_the_training_drifts(logs: pathlib.Path) -> None:
    """The eval at 200k walks the drifted maze, so its greedy episode has the new optimal length."""
    evaluations = np.load(run_dir(logs, MAZE) / "evaluations.npz")
    assert evaluations["timesteps"].tolist() == [100_000, 200_000]
    assert evaluations["ep_lengths"][-1, 0] == table_of(drifted_env(MAZE)).optimal_steps
    assert evaluations["results"][-1, 0] == 100.0


def test_params_override_and_same_seed_same_numbers(logs: pathlib.Path) -> None:
    first = TabularQ.load(run_dir(logs, SIMPLE, 1) / "sb3_incrl-SimpleMaze-v0.zip")
    second = TabularQ.load(run_dir(logs, SIMPLE, 2) / "sb3_incrl-SimpleMaze-v0.zip")
    assert first.exploration == "softmax" and first.lr_schedule(1.0) == 0.5 and first.lr_schedule(0.5) == 0.25
    np.testing.assert_array_equal(first.q_table, second.q_table)
    assert len(first.adaptation_history) == 1  # the config's drift at 30k and IncrementalAdapt ran
    assert greedy_steps(first.q_table, table_of(drifted_env(SIMPLE))) == table_of(drifted_env(SIMPLE)).optimal_steps


def documented_scalars() -> set[str]:
    """The tags listed in the table of docs/tensorboard.md (rows starting with | `tag` |)."""
    return set(re.findall(r"^\| `([a-z_]+/[a-z_]+)` \|", DOCS.read_text(), flags=re.MULTILINE))


def scalar_tags(tb_dir: pathlib.Path) -> dict[str, list[tuple[int, float]]]:
    (events,) = tb_dir.glob("TabularQ_1/events.out.tfevents.*")
    accumulator = EventAccumulator(str(events), size_guidance={"scalars": 0})
    accumulator.Reload()
    return {tag: [(e.step, e.value) for e in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}


def test_tensorboard_has_exactly_the_documented_scalars(logs: pathlib.Path) -> None:
    maze = scalar_tags(logs / "tb" / "sb3_incrl-Maze-v0")
    softmax = scalar_tags(logs / "tb" / "sb3_incrl-SimpleMaze-v0")
    documented = documented_scalars()
    assert len(documented) >= 20
    assert set(maze) | set(softmax) == documented
    assert "rollout/temperature" in softmax and "rollout/exploration_rate" in maze
    # the drift is logged once, at the step it was adapted to, with the numbers of the history
    history = json.loads((run_dir(logs, MAZE) / "adaptation_history.json").read_text())[0]
    assert maze["incremental/drifts"] == [(history["timestep"], 1.0)]
    assert maze["incremental/drift_pairs"] == [(history["timestep"], float(history["drift_pairs"]))]
    assert maze["incremental/detector_steps"][0][1] == history["detector_steps"]
    eps = dict(maze["rollout/exploration_rate"])
    assert max(eps.values()) <= 1.0 and eps[max(eps)] == pytest.approx(0.05)


def test_enjoy_prints_the_path_on_the_drifted_map(logs: pathlib.Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["enjoy", "--env", MAZE, "-f", str(logs)]) == 0
    out = capsys.readouterr().out
    steps = table_of(drifted_env(MAZE)).optimal_steps
    assert f"greedy path of {steps} steps, return 100, reached a terminal state" in out
    grid = out.splitlines()[1:]
    assert grid[13][10] == "#"  # the obstacle of the drift is on the map
    assert sum(line.count("*") for line in grid) == steps - 1  # every cell walked but start and goal


def test_enjoy_saves_png_and_gif(logs: pathlib.Path, tmp_path: pathlib.Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["enjoy", "--env", MAZE, "-f", str(logs), "--output", str(tmp_path / "path.png")]) == 0
    assert np.asarray(Image.open(tmp_path / "path.png")).shape == (22 * 12, 22 * 12, 3)
    assert main(["enjoy", "--env", MAZE, "-f", str(logs), "--load-best", "--no-drifts",
                 "--output", str(tmp_path / "path.gif")]) == 0
    out = capsys.readouterr().out
    steps = int(re.search(r"best_model.zip: greedy path of (\d+) steps", out).group(1))
    assert Image.open(tmp_path / "path.gif").n_frames == steps + 1


@pytest.mark.parametrize(("argv", "message"), [
    (["--exp-id", "9"], "no run folder"),
    (["--load-checkpoint", "7"], "rl_model_7_steps.zip"),
    (["--output", "x.jpg"], "unknown format '.jpg'; allowed: ['.png', '.gif']"),
    (["--env", SIMPLE, "--model", "MAZE_MODEL"], "was trained on Discrete(484) x Discrete(4), but sb3_incrl/SimpleMaze-v0 has Discrete(144)"),
])
def test_enjoy_errors(logs: pathlib.Path, capsys: pytest.CaptureFixture, argv: list[str], message: str) -> None:
    argv = [str(run_dir(logs, MAZE) / "sb3_incrl-Maze-v0.zip") if a == "MAZE_MODEL" else a for a in argv]
    assert main(["enjoy", "--env", MAZE, "-f", str(logs), *argv]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(("env_id", "steps", "ret", "drawn"), [
    ("FrozenLake-v1", 6, 1.0, "FFHH"),  # ansi frame: (2, 2) is a hole now
    ("CliffWalking-v1", 15, -15.0, "o  o  o  o  o  C"),  # ansi frame: (2, 5) is cliff now
    ("sb3_incrl/Warehouse-v0", 21, 100.0, "#.PPPP.PPPP=PPPP*#"),  # map: aisle closed, path around it
])
@pytest.mark.slow
def test_other_shipped_sections_drift_and_adapt(tmp_path, capsys, env_id, steps, ret, drawn) -> None:
    """The shipped FrozenLake, CliffWalking and Warehouse sections: the drift is detected and
    the final greedy path goes round the new hole / cliff cell / closed aisle (CliffWalking
    13 -> 15 steps, Warehouse robot 0 17 -> 21)."""
    assert main(["train", "--env", env_id, "-f", str(tmp_path), "--seed", "0", "--eval-freq", "-1", "--verbose", "0"]) == 0
    run = tmp_path / "tabular_q" / f"{env_id.replace('/', '-')}_1"
    history = json.loads((run / "adaptation_history.json").read_text())
    assert len(history) == 1 and history[0]["drift_pairs"] >= 1 and history[0]["coverage_reached"]
    assert main(["enjoy", "--env", env_id, "-f", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert f"greedy path of {steps} steps, return {ret:g}, reached a terminal state" in out
    assert drawn in out.split("\n", 1)[1]
