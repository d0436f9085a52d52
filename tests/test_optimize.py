"""``-optimize``: rl-zoo3's Optuna search over TabularQ's and IncrementalAdapt's parameters.

Small budgets: 2 trials on SimpleMaze-v0 with a drift at step 4000 of 8000. The eval env gets
a step cost of -1 (``--eval-env-kwargs step_reward:-1``), so the objective is 100 minus the
greedy path's steps before the goal: 90 on the drifted maze (11 steps), 94 on the original
(7 steps), which tells whether the evaluations saw the drift.
"""

from __future__ import annotations

import pathlib

import pytest

from sb3_incrl import TabularQ, cli
from sb3_incrl.adapt import ExactTest, Neighbourhood, Strategy, Uniform
from sb3_incrl.callbacks import IncrementalAdapt
from sb3_incrl.config import load_yaml

optuna = pytest.importorskip("optuna", reason="the 'zoo' extra (rl_zoo3, optuna) is not installed")
pytest.importorskip("rl_zoo3", reason="the 'zoo' extra (rl_zoo3) is not installed")
from sb3_incrl import optimize, zoo  # noqa: E402  (needs rl_zoo3)

SIMPLE = "sb3_incrl/SimpleMaze-v0"
ENV_NAME = "sb3_incrl-SimpleMaze-v0"
CONF = f"""{SIMPLE}:
  policy: TabularPolicy
  n_timesteps: 8000
  learning_rate: 0.3
  exploration_fraction: 0.3
  env_wrapper:
    - sb3_incrl.envs.drift.DriftSchedule:
        drifts:
          - {{at_timestep: 4000, kind: add_obstacle, cell: [7, 4]}}
          - {{at_timestep: 4000, kind: add_obstacle, cell: [8, 4]}}
  callback:
    - sb3_incrl.callbacks.IncrementalAdapt: {{detector: {{uniform: {{max_steps: 30000}}}}}}
"""
SEARCH = ["--n-trials", "2", "--n-evaluations", "2", "--eval-episodes", "1", "--seed", "3",
          "--eval-env-kwargs", "step_reward:-1", "--verbose", "0"]


@pytest.fixture
def conf(tmp_path: pathlib.Path) -> pathlib.Path:
    path = tmp_path / "conf.yml"
    path.write_text(CONF)
    return path


def load_study(storage: pathlib.Path, name: str) -> optuna.Study:
    backend = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage)))
    return optuna.load_study(study_name=name, storage=backend)


@pytest.mark.slow
def test_sb3_incrl_train_optimize_then_train_with_the_best_trial(tmp_path, conf) -> None:
    logs = tmp_path / "logs"
    assert cli.main(["train", "--env", SIMPLE, "-conf", str(conf), "-optimize", "-f", str(logs), *SEARCH]) == 0
    reports = sorted((logs / "tabular_q").glob(f"report_{ENV_NAME}_2-trials-8000-tpe-median_*.csv"))
    assert len(reports) == 1 and reports[0].with_suffix(".pkl").is_file()  # rl-zoo3's study files
    storage = logs / "tabular_q" / f"{ENV_NAME}_study.log"
    study = load_study(storage, f"tabular_q_{ENV_NAME}")
    assert len(study.trials) == 2
    # every evaluation after the drift is on the drifted layout: 100 - 10 for its 11-step optimum
    assert study.best_value == 90.0
    assert {"learning_rate", "one_minus_gamma", "exploration", "m", "theta", "detector"} <= set(study.best_params)

    assert cli.main(["train", "--env", SIMPLE, "-conf", str(conf), "--storage", str(storage),
                     "--study-name", f"tabular_q_{ENV_NAME}", "-f", str(logs), "--eval-freq", "0",
                     "--seed", "0", "--verbose", "0"]) == 0
    run = logs / "tabular_q" / f"{ENV_NAME}_2"  # _1 is rl-zoo3's folder of the search
    saved = load_yaml(run / ENV_NAME / "config.yml")
    best = study.best_params
    assert saved["learning_rate"] == best["learning_rate"] and saved["gamma"] == 1.0 - best["one_minus_gamma"]
    adapt = saved["callback"][0]["sb3_incrl.callbacks.IncrementalAdapt"]
    detector = {"uniform": {"max_steps": 30000, "rho": best["rho"]}} if best["detector"] == "uniform" else "local-route"
    assert adapt == {"test": "exact", "detector": detector,
                     "update": {"neighbourhood": {"m": best["m"], "theta": best["theta"]}}}
    model = TabularQ.load(run / f"{ENV_NAME}.zip")
    assert model.gamma == saved["gamma"] and model.exploration == best["exploration"]


def test_rl_zoo3_launcher_optimize_writes_the_study(tmp_path, conf) -> None:
    logs, storage = tmp_path / "logs", tmp_path / "study.log"
    argv = ["train", "--algo", "tabular_q", "--env", SIMPLE, "-conf", str(conf), "-optimize", "-f", str(logs),
            "--storage", str(storage), "--study-name", "zoo", *SEARCH]
    assert zoo.main(argv) == 0
    assert len(list((logs / "tabular_q").glob(f"report_{ENV_NAME}_2-trials-8000-tpe-median_*.csv"))) == 1
    study = load_study(storage, "zoo")
    assert [t.state.name for t in study.trials] == ["COMPLETE", "COMPLETE"] and study.best_value == 90.0


def test_sampled_adaptation_parameters_reach_incremental_adapt() -> None:
    zoo.register_algorithm()
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

    params = {"learning_rate": 0.2, "one_minus_gamma": 0.05, "exploration": "softmax", "exploration_fraction": 0.3,
              "exploration_initial_temperature": 20.0, "exploration_final_temperature": 0.5,
              "m": 4, "rho": 0.8, "theta": 0.001, "detector": "uniform"}
    kwargs = HYPERPARAMS_SAMPLER["tabular_q"](optuna.trial.FixedTrial(params), 4, 1, {})
    assert kwargs == {"learning_rate": 0.2, "gamma": 0.95, "exploration": "softmax", "exploration_fraction": 0.3,
                      "exploration_initial_temperature": 20.0, "exploration_final_temperature": 0.5}
    section = [{"sb3_incrl.callbacks.IncrementalAdapt": {"update": {"neighbourhood": {"m": 12}},
                                                         "detector": {"uniform": {"max_steps": 1234}}}}]
    (adapt,) = zoo.tuned_callback_list({"callback": section})
    assert isinstance(adapt, IncrementalAdapt)
    assert adapt.strategy == Strategy(ExactTest(), Uniform(rho=0.8, max_steps=1234), Neighbourhood(m=4, theta=0.001))
    (untouched,) = zoo.tuned_callback_list({"callback": section})  # the next build has no pending trial
    assert untouched.strategy.update == Neighbourhood(m=12)
    converted = HYPERPARAMS_CONVERTER["tabular_q"](params)
    adapt_kwargs = converted["callback"][0]["sb3_incrl.callbacks.IncrementalAdapt"]
    assert adapt_kwargs["update"]["neighbourhood"]["m"] == 4 and converted["gamma"] == 0.95


def test_optimize_refuses_a_search_whose_evaluations_never_see_the_drift(tmp_path, capsys) -> None:
    # the shipped Maze-v0 section drifts at step 200000: with -n 200000 no evaluation comes after it
    argv = ["train", "--env", "sb3_incrl/Maze-v0", "-optimize", "--n-trials", "8", "-n", "200000", "-f", str(tmp_path)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "the first drift is at step 200000 and the last evaluation at step 200000" in err and "-n 400000" in err
    assert not (tmp_path / "tabular_q").exists()


def test_storage_without_study_name_is_an_error(tmp_path, capsys) -> None:
    assert cli.main(["train", "--env", SIMPLE, "--storage", str(tmp_path / "s.log"), "-f", str(tmp_path)]) == 2
    assert "--storage needs --study-name" in capsys.readouterr().err
