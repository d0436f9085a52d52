"""rl-zoo3 trains TabularQ from the same YAML through ``python -m sb3_incrl.zoo train``."""

from __future__ import annotations

import pathlib

import gymnasium as gym
import pytest

from sb3_incrl import TabularQ
from sb3_incrl.config import load_yaml
from sb3_incrl.zoo import main, zoo_arguments
from tests.conftest import drifted_env, greedy_steps, table_of

rl_zoo3 = pytest.importorskip("rl_zoo3", reason="the 'zoo' extra (rl_zoo3) is not installed")

SIMPLE = "sb3_incrl/SimpleMaze-v0"


@pytest.mark.slow
def test_rl_zoo3_trains_simple_maze_from_the_yaml(tmp_path: pathlib.Path) -> None:
    argv = ["train", "--algo", "tabular_q", "--env", f"sb3_incrl:{SIMPLE}", "-f", str(tmp_path), "--seed", "0",
            "--eval-freq", "20000", "--eval-episodes", "1", "-n", "40000", "--verbose", "0", "-tb", str(tmp_path / "tb")]
    assert main(argv) == 0
    assert "tabular_q" in rl_zoo3.utils.ALGOS
    run = tmp_path / "tabular_q" / "sb3_incrl-SimpleMaze-v0_1"
    for name in ("sb3_incrl-SimpleMaze-v0.zip", "0.monitor.csv", "best_model.zip", "evaluations.npz",
                 "sb3_incrl-SimpleMaze-v0/config.yml", "sb3_incrl-SimpleMaze-v0/args.yml"):
        assert (run / name).is_file(), name
    saved = load_yaml(run / "sb3_incrl-SimpleMaze-v0" / "config.yml")  # rl-zoo3's OrderedDict tag, read safely
    assert saved["callback"][0]["sb3_incrl.callbacks.IncrementalAdapt"]["update"] == {"neighbourhood": {"m": 12, "theta": 0.01}}
    model = TabularQ.load(run / "sb3_incrl-SimpleMaze-v0.zip")
    assert model.num_timesteps == 40_000 and model.learning_rate.__class__.__name__ == "ConstantSchedule"
    assert len(model.adaptation_history) == 1  # the YAML's drift at 30k reached IncrementalAdapt
    drifted = table_of(drifted_env(SIMPLE))
    assert greedy_steps(model.q_table, drifted) == drifted.optimal_steps > table_of(gym.make(SIMPLE)).optimal_steps
    assert list((tmp_path / "tb" / "sb3_incrl-SimpleMaze-v0").glob("TabularQ_1/events.out.tfevents.*"))


def test_launcher_rewrites_env_id_and_eval_env_kwargs(tmp_path: pathlib.Path) -> None:
    conf = tmp_path / "conf.yml"
    conf.write_text(f"{SIMPLE}:\n  policy: TabularPolicy\n  n_timesteps: 100\n  env_kwargs: {{step_reward: -1.0}}\n")
    args = zoo_arguments(["--algo", "tabular_q", "--env", f"sb3_incrl:{SIMPLE}", "-conf", str(conf), "--seed", "1"])
    assert args[args.index("--env") + 1] == SIMPLE
    assert args[args.index("--gym-packages") + 1] == "sb3_incrl"
    assert args[args.index("--eval-env-kwargs") + 1] == "step_reward:-1.0"
    assert args[args.index("--seed") + 1] == "1"  # other rl-zoo3 flags pass through


@pytest.mark.parametrize(("argv", "message"), [
    (["--algo", "ppo", "--env", SIMPLE], "this launcher trains 'tabular_q'"),
    (["--algo", "tabular_q", "--env", SIMPLE, "-params", "gama:0.9"], "-params: unknown key 'gama'"),
    (["--algo", "tabular_q", "--env", SIMPLE, "-params", "normalize:True"], "normalize=True cannot apply"),
    (["--algo", "tabular_q", "--env", "CartPole-v1"], "no section for env id 'CartPole-v1'"),
    (["--algo", "tabular_q", "--env", SIMPLE, "--env-kwargs", "bogus:1"], "unexpected keyword argument 'bogus'"),
    (["--algo", "tabular_q", "--env", SIMPLE, "--eval-env-kwargs", "bogus:1"], "unexpected keyword argument 'bogus'"),
])
def test_launcher_errors_before_rl_zoo3_starts(tmp_path, capsys, argv, message) -> None:
    assert main(["train", *argv, "-f", str(tmp_path)]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "tabular_q").exists()
