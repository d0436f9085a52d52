"""sb3_incrl/LoCA-v0 against the reference ``domain.py`` (chandar-lab/LoCA, LoCA_tabular/), pair by pair.

``tests/data/loca_reference_dynamics.npz`` holds the reference's ``_take_det_action(s, a)`` for every
pair and its ``_compute_model()`` (P[s, a, s'] without the terminal, expected reward) at stochasticity
0 and 0.25, for tasks A and B, on the papers' 4 x 25 grid and a 3 x 6 one (how it was made: docs/loca.md).
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import sb3_incrl  # noqa: F401  (registers the environments)
from sb3_incrl.envs.loca import EVAL_COLUMNS, LoCA

REFERENCE = np.load(Path(__file__).parent / "data" / "loca_reference_dynamics.npz")
SIZES = [(25, 4), (6, 3)]


@pytest.mark.parametrize("width, height", SIZES)
@pytest.mark.parametrize("task", ["A", "B"])
def test_every_pair_steps_as_the_reference(width: int, height: int, task: str) -> None:
    key = f"w{width}_h{height}_task{task}"
    ref_next, ref_reward = REFERENCE[key + "_next"], REFERENCE[key + "_reward"]
    env = LoCA(width=width, height=height, eval_columns=None)
    assert ref_next.shape == (width * height, 4)
    for s in range(width * height):
        for a in range(4):
            env.reset(options={"state": s, "task": task})
            next_state, reward, terminated, truncated, info = env.step(a)
            assert reward == ref_reward[s, a]
            assert terminated == (ref_next[s, a] == -1) and not truncated
            if terminated:  # the reference's -1: the terminal on the side the move left by
                assert info["terminal"] == ("left" if a == 3 else "right")
            else:
                assert next_state == ref_next[s, a]
    table = env.table(task)
    np.testing.assert_array_equal(np.where(table.terminal, -1, table.next_state), ref_next)
    np.testing.assert_array_equal(table.reward, ref_reward)


@pytest.mark.parametrize("width, height", SIZES)
@pytest.mark.parametrize("task", ["A", "B"])
@pytest.mark.parametrize("stochasticity", [0.0, 0.25])
def test_stochastic_model_is_the_references(width: int, height: int, task: str, stochasticity: float) -> None:
    env = LoCA(width=width, height=height, stochasticity=stochasticity, eval_columns=None)
    table, outcome = env.table(task), env.outcome_probabilities()
    n = width * height
    p = np.zeros((n, 4, n))
    for b in range(4):  # intended a carried out as b with outcome[a, b]; a terminal leaves no next state
        alive = ~table.terminal[:, b]
        p[np.flatnonzero(alive), :, table.next_state[alive, b]] += outcome[:, b]
    key = f"w{width}_h{height}_task{task}_stoch{int(stochasticity * 100):03d}"
    np.testing.assert_allclose(p, REFERENCE[key + "_P"], atol=1e-12)
    np.testing.assert_allclose(table.reward @ outcome.T, REFERENCE[key + "_R"], atol=1e-12)


def test_slip_frequency_matches_the_stochasticity() -> None:
    env = LoCA(stochasticity=0.25)
    env.reset(seed=3)
    counts = np.zeros(4)
    middle = 1 * 25 + 12  # row 1, column 12: every action moves somewhere different
    moves = {middle - 25: 0, middle + 1: 1, middle + 25: 2, middle - 1: 3}
    n = 20_000
    for _ in range(n):
        env.reset(options={"state": middle})
        counts[moves[env.step(0)[0]]] += 1
    expected = n * env.outcome_probabilities()[0]  # up with 0.8125, each other move with 0.0625
    assert np.all(np.abs(counts - expected) < 4 * np.sqrt(expected))


def test_phases_start_where_the_reference_starts() -> None:
    env = gym.make("sb3_incrl/LoCA-v0")
    assert env.spec.max_episode_steps == 100
    loca = env.unwrapped
    assert (loca.observation_space.n, loca.action_space.n) == (100, 4)
    seen: dict[str, set[int]] = {}
    for phase in ["train", "transition", "test", "eval"]:
        env.reset(seed=1, options={"phase": phase})
        seen[phase] = {env.reset()[0] for _ in range(2000)}
    assert seen["train"] == seen["test"] == set(range(100))
    assert seen["transition"] == {24, 49, 74, 99}  # the last column
    assert seen["eval"] == {r * 25 + c for r in range(4) for c in EVAL_COLUMNS}
    assert loca.task == "B"  # the phase kept its task across resets
    env.unwrapped.set_phase("train")
    assert (loca.task, env.step(1)[1]) == ("A", 0.0)


def test_one_way_passage_and_terminal_rewards() -> None:
    env = LoCA()
    env.reset(options={"state": 24, "phase": "transition"})  # task B, last column of row 0
    assert env.step(3)[:3] == (24, 0.0, False)  # left does nothing in the last column
    assert env.step(1)[1:3] == (1.0, True)  # task B's right terminal
    env.reset(options={"state": 0, "task": "A"})
    assert env.step(3)[1:3] == (2.0, True)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"stochasticity": 1.5}, "stochasticity"),
        ({"width": 1}, "width"),
        ({"eval_columns": [30]}, "eval_columns"),
        ({"rewards_b": [1.0]}, "task B"),
        ({"phase": "warmup"}, "phase"),
    ],
)
def test_bad_parameters_are_refused(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        LoCA(**kwargs)


def test_bad_reset_options_are_refused() -> None:
    env = LoCA()
    with pytest.raises(ValueError, match="state=100"):
        env.reset(options={"state": 100})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"start": 3})
    with pytest.raises(ValueError, match="task='C'"):
        env.reset(options={"task": "C"})
