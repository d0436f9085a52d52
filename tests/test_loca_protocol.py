"""The LoCA protocol through model.learn: its evaluation schedule, the regret, the greedy evaluation, the command."""

from __future__ import annotations

import csv
import json
import os
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
from sb3_incrl.algorithm import TabularQ
from sb3_incrl.cli import main
from sb3_incrl.core.rng import make_rng
from sb3_incrl.envs import value_iteration
from sb3_incrl.experiments.loca import (
    LOCA,
    LOCA2,
    LoCAEvaluation,
    LoCASettings,
    evaluate,
    learn_phase,
    loca_regret,
    optimal_return,
    run_loca,
)
from sb3_incrl.experiments.loca_reference import run_reference_agent
from sb3_incrl.envs.loca import EVAL_COLUMNS
from sb3_incrl.experiments.loca_report import METHODS, _saved, parse_sizes, reference_hyperparameters, size_rows
from sb3_incrl.jsonio import jsonable
from stable_baselines3.common.callbacks import CallbackList

SMALL = replace(LOCA, steps=(4000, 1000, 2000))
ROOT = Path(__file__).resolve().parent.parent


def test_evaluation_schedules_are_the_references() -> None:
    assert LOCA.evaluation_points("test") == tuple(range(500, 100_001, 500))  # 200, after each window
    assert LOCA.evaluation_points("train") == ()
    for phase, steps in zip(("train", "transition", "test"), LOCA2.steps):
        assert LOCA2.evaluation_points(phase) == tuple(range(0, steps, 500))  # LoCA2: from before the first step


def test_regret_sums_the_missed_fractions() -> None:
    assert loca_regret([1.0, 1.0, 0.5, 0.0], 500) == 750.0
    assert loca_regret(np.ones(200), 500) == 0.0


def _optimal_q(task: str, settings=LOCA) -> np.ndarray:
    table = settings.env().unwrapped.table(task)
    return value_iteration(table.next_state, table.reward, table.terminal, settings.gamma)[0]


def test_greedy_evaluation_scores_the_better_terminal() -> None:
    env = LOCA.env()
    env.unwrapped.set_phase("eval")
    rng = make_rng(0)
    assert evaluate(_optimal_q("B"), env, LOCA, rng) == 1.0  # task B's optimum goes left from columns 10-14
    assert evaluate(_optimal_q("A"), env, LOCA, rng) == 0.0  # task A's goes right: the worse terminal of B
    assert optimal_return(LOCA, "test") == 1.0


def test_stochastic_evaluation_matches_the_exact_optimal_return() -> None:
    many = replace(LOCA2, eval_episodes=20_000)
    env = many.env()
    env.unwrapped.set_phase("test")
    exact = optimal_return(many, "test")
    # the reference's own optimal policy (domain.act_optimal) scored 1.293 here over 100,000 episodes
    assert exact == pytest.approx(1.2951, abs=1e-4)
    q = _optimal_q("B", many)  # deterministic optimum: under slips 0.25 it is still optimal here
    assert abs(evaluate(q, env, many, make_rng(1)) - exact) < 4 * 0.6 / np.sqrt(20_000)


def test_phases_run_through_learn_with_one_model_and_callback() -> None:
    env = SMALL.env()
    model = TabularQ("TabularPolicy", env, seed=0, **reference_hyperparameters(SMALL))
    evaluation = LoCAEvaluation(SMALL, SMALL.env(), 0)
    callbacks = CallbackList([evaluation])
    for phase in ("train", "transition", "test"):
        learn_phase(model, callbacks, phase, SMALL)
        assert model.get_env().get_attr("phase") == [phase]
    assert model.num_timesteps == sum(SMALL.steps)  # reset_num_timesteps=False across the phases
    assert len(evaluation.scores["test"]) == 4 and not evaluation.scores["train"]
    assert model.q_table[24, 1] < 4.0  # phase 2 met task B's right terminal (1 instead of 4)


def test_same_seed_same_runs_and_runs_do_not_leak() -> None:
    make = METHODS["tabular-q"].make
    two = run_loca(make, SMALL, runs=2, seed=5)
    again = run_loca(make, SMALL, runs=2, seed=5)
    one = run_loca(make, SMALL, runs=1, seed=5)
    assert two["runs"] == again["runs"]
    assert one["runs"][0] == two["runs"][0]  # run 1 starts from its own copy of phase 1
    assert two["regret"] == np.mean([r["regret"] for r in two["runs"]])


def test_planning_adapts_where_q_learning_does_not() -> None:
    tabular = run_loca(METHODS["tabular-q"].make, SMALL, runs=1, seed=0)
    dyna = run_loca(METHODS["dyna-q"].make, SMALL, runs=1, seed=0)
    assert tabular["regret"] == 2000.0  # 4 evaluations, none from the better terminal
    assert dyna["regret"] < tabular["regret"]


def test_reproduce_loca_writes_json_csv_and_figure(tmp_path) -> None:
    args = ["reproduce", "loca", "--runs", "1", "--phase-steps", "2000", "500", "1000", "--jobs", "1"]
    assert main([*args, "--methods", "tabular-q", "--out", str(tmp_path)]) == 0
    with open(tmp_path / "loca.csv") as handle:
        header, *rows = list(csv.reader(handle))
    assert header[:3] == ["Method", "Code", "LoCA regret (± s.e.)"] and len(rows) == 1
    report = json.loads((tmp_path / "loca.json").read_text())
    assert report["methods"][0]["regret"] == float(rows[0][2].split(" ")[0].replace(",", ""))
    assert (tmp_path / "loca.png").stat().st_size > 0
    assert main([*args, "--methods", "tabular-q,dyna-q", "--out", str(tmp_path)]) == 0  # tabular-q is reused
    report = json.loads((tmp_path / "loca.json").read_text())
    assert report["computed"] == ["dyna-q"] and [m["method"] for m in report["methods"]] == ["tabular-q", "dyna-q"]


def test_unknown_method_is_refused(tmp_path, capsys) -> None:
    assert main(["reproduce", "loca", "--methods", "sarsa", "--out", str(tmp_path)]) == 2
    assert "unknown methods ['sarsa']" in capsys.readouterr().err


def test_reference_code_must_be_a_loca_checkout(tmp_path, capsys) -> None:
    assert main(["reproduce", "loca", "--reference-code", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    assert "holds no LoCA_tabular/domain.py" in capsys.readouterr().err
    (tmp_path / "domain.py").write_text("")
    (tmp_path / "main.py").write_text("")
    assert main(["reproduce", "loca2", "--reference-code", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    assert "runs LoCA's agents, not loca2's" in capsys.readouterr().err


@pytest.mark.skipif(not os.environ.get("LOCA_REFERENCE"), reason="set LOCA_REFERENCE to a chandar-lab/LoCA checkout")
def test_reference_agent_runs_by_the_reference_code() -> None:
    result = run_reference_agent(os.environ["LOCA_REFERENCE"], "qlearning", 2, 0, (2000, 500, 1000))
    assert result["n"] == 2 and len(result["curve"]) == 2 and len(result["regrets"]) == 2
    assert all(0 <= r <= 1000 for r in result["regrets"])


def test_detector_share_is_shown_for_the_adapting_methods_only(tmp_path) -> None:
    args = ["reproduce", "loca", "--runs", "1", "--phase-steps", "2000", "500", "1000", "--jobs", "1"]
    assert main([*args, "--methods", "tabular-q,incremental", "--out", str(tmp_path)]) == 0
    with open(tmp_path / "loca.csv") as handle:
        header, tabular, incremental = list(csv.reader(handle))
    column = header.index("Detector share of interaction, phases 2-3")
    assert tabular[column] == "-" and incremental[column].endswith(" %")
    report = json.loads((tmp_path / "loca.json").read_text())
    steps = report["methods"][1]["runs"][0]["detector_steps"]
    assert float(incremental[column].rstrip(" %")) == pytest.approx(100 * steps / (steps + 1500), abs=0.05)


def test_size_dependent_settings_follow_the_width() -> None:
    assert (LOCA.width, LOCA.height, LOCA.columns, LOCA.eval_steps, LOCA.episode_steps) == (25, 4, EVAL_COLUMNS, 40, 100)
    narrow = replace(LOCA, width=15)  # replace keeps them following the width
    assert (narrow.columns, narrow.eval_steps, narrow.episode_steps) == ((6, 7, 8), 24, 60)
    wide = LoCASettings(width=40, height=6)
    assert (wide.columns, wide.eval_steps, wide.episode_steps) == (tuple(range(16, 24)), 64, 160)
    env = wide.env()
    assert env.unwrapped.observation_space.n == 240 and env.spec.max_episode_steps == 160
    assert wide.resolved().eval_columns == tuple(range(16, 24)) and wide.resolved() == wide.resolved().resolved()
    assert LOCA2.columns is None and replace(LOCA2, width=40).eval_steps == 64
    assert LoCASettings(width=40, eval_columns=(3,), eval_max_steps=7).columns == (3,)


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"width": 1}, "width=1 must be an integer >= 2"),
        ({"width": 2.5}, "width=2.5 must be an integer >= 2"),
        ({"height": 0}, "height=0 must be an integer >= 1"),
        ({"height": True}, "height=True must be an integer >= 1"),
        ({"width": 8}, None),  # the default columns follow the width
        ({"width": 8, "eval_columns": (10,)}, r"eval_columns=\(10,\) must be None \(every column\) or columns in 0..7"),
        ({"eval_columns": "centre"}, "eval_columns='centre'; allowed: 'middle'"),
        ({"eval_max_steps": 0}, "eval_max_steps=0 must be an integer >= 1"),
        ({"max_episode_steps": -5}, "max_episode_steps=-5 must be an integer >= 1"),
    ],
)
def test_bad_sizes_are_refused_naming_the_value(fields, message) -> None:
    if message is None:
        assert LoCASettings(**fields).columns == (3,)
        return
    with pytest.raises(ValueError, match=message):
        LoCASettings(**fields)


@pytest.mark.parametrize(("height", "width"), [(4, 15), (12, 25), (6, 40), (8, 60), (3, 6)])
def test_the_loca_premise_holds_on_other_grids(height, width) -> None:
    settings = LoCASettings(width=width, height=height)
    env = settings.env()
    env.unwrapped.set_phase("eval")
    # from the evaluation columns task B's optimum reaches the left terminal within the cap, task A's the right one
    assert optimal_return(settings, "test") == 1.0
    assert evaluate(_optimal_q("B", settings), env, settings, make_rng(0)) == 1.0
    assert evaluate(_optimal_q("A", settings), env, settings, make_rng(0)) == 0.0


def test_sizes_are_parsed_or_refused() -> None:
    assert parse_sizes("4x15,6X40") == [(4, 15), (6, 40)]
    for text, message in [("4x", "size '4x' is not ROWSxCOLUMNS"), ("4x1", "width=1"), ("4x15,4x15", "twice")]:
        with pytest.raises(ValueError, match=message):
            parse_sizes(text)


def test_a_committed_loca_run_is_reused_by_the_settings_it_was_run_with() -> None:
    # written before the grid's size was a setting: the same experiment once its values are resolved
    key = {"settings": jsonable(asdict(LOCA.resolved())), "n": 3, "seed": 0}
    assert _saved(ROOT / "docs/results/loca_runs/dyna-q.json", key) is not None
    assert _saved(ROOT / "docs/results/loca_runs/dyna-q.json", {**key, "n": 2}) is None


def test_reproduce_loca_sizes_writes_every_grid(tmp_path, capsys) -> None:
    args = ["reproduce", "loca-sizes", "--runs", "1", "--phase-steps", "2000", "500", "1000", "--jobs", "1"]
    methods = ["--methods", "tabular-q,incremental", "--out", str(tmp_path)]
    assert main([*args, "--sizes", "4x15,3x6", *methods]) == 0
    with open(tmp_path / "loca_sizes.csv") as handle:
        header, *rows = list(csv.reader(handle))
    assert header[:4] == ["Grid (rows x columns)", "Evaluated from", "Method", "LoCA regret (± s.e.)"]
    assert [row[:7] for row in rows] == [  # 2 evaluations: TabularQ misses both, the default neither
        ["4 x 15", "columns 6-8, <= 24 steps", "TabularQ", "1,000 ± 0", "1", "-", "-"],
        ["4 x 15", "columns 6-8, <= 24 steps", "TabularQ + IncrementalAdapt()", "0 ± 0", "1", "9", "0.596 %"],
        ["3 x 6", "column 2, <= 10 steps", "TabularQ", "1,000 ± 0", "1", "-", "-"],
        ["3 x 6", "column 2, <= 10 steps", "TabularQ + IncrementalAdapt()", "0 ± 0", "1", "8", "0.531 %"],
    ]
    report = json.loads((tmp_path / "loca_sizes.json").read_text())
    assert [s["settings"]["width"] for s in report["sizes"]] == [15, 6]
    assert size_rows(report) == [header, *rows]
    assert main([*args, "--sizes", "3x6", *methods]) == 0  # reused
    assert json.loads((tmp_path / "loca_sizes.json").read_text())["computed"] == []
    assert main([*args, "--sizes", "4x1", *methods]) == 2
    assert "width=1 must be an integer >= 2" in capsys.readouterr().err
