"""With a stall rule (``stall_factor``) the paper's detector stops when its coverage stops growing, so it cannot burn
its budget where rho is out of reach; without one (the default) it runs as the paper's."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_incrl.core.detection import STALL_FACTOR, detect_drift, detect_drift_on_table, stall_window
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.envs import reachable_states
from sb3_incrl.envs.large import model_of_table
from sb3_incrl.envs.loca import TASK_REWARDS, LoCA, loca_table

from conftest import drifted_env, pretrained, table_of

MAZE = "sb3_incrl/Maze-v0"


def loca_model_and_transition_table():
    """LoCA (4 x 25): a model of every pair under task A; task B's table started in the last column (phase 2),
    from where only the 16 pairs of that column can be taken (moving left there does nothing)."""
    a, b = (loca_table(25, 4, TASK_REWARDS[task]) for task in "AB")
    model = model_of_table(TransitionTable(a.next_state, a.reward, a.terminal, 12))
    return model, TransitionTable(b.next_state, b.reward, b.terminal, 24)


def test_loca_phase_two_stops_after_its_column_instead_of_the_whole_budget() -> None:
    model, table = loca_model_and_transition_table()
    burnt = detect_drift_on_table(table, model, 0.95, 200_000, 100, 0.0, make_rng(0))  # the paper's rule
    assert (burnt.steps, burnt.covered, burnt.n_sum, burnt.stalled) == (200_000, 16, 400, False)
    found = detect_drift_on_table(table, model, 0.95, 200_000, 100, 0.0, make_rng(0), stall_factor=STALL_FACTOR)
    assert found.stalled and not found.reached and found.covered == 16
    assert found.steps == 591 and stall_window(16, 10.0) < found.steps < 1_000
    # the same drift pairs: the right terminal of each row, whose reward fell from 4 to 1
    assert np.array_equal(found.drift, burnt.drift)
    assert np.argwhere(found.drift).tolist() == [[24, 1], [49, 1], [74, 1], [99, 1]]


def test_the_gym_driver_stops_on_a_stall_too() -> None:
    model, _ = loca_model_and_transition_table()
    found = detect_drift(
        LoCA(phase="transition"), model, 0.95, 200_000, 100, 0.0, make_rng(0), seed=0, stall_factor=STALL_FACTOR
    )
    assert found.stalled and found.covered == 16 and found.steps < 1_000
    assert np.argwhere(found.drift).tolist() == [[24, 1], [49, 1], [74, 1], [99, 1]]


@pytest.mark.parametrize("seed", range(5))
def test_a_detector_whose_coverage_grows_is_not_stopped(seed: int) -> None:
    """Maze-v0 with the paper's obstacle, rho = 0.95: the same run with and without the stall rule."""
    _, model = pretrained(MAZE)
    table = TransitionTable(*table_of(drifted_env(MAZE)))
    plain = detect_drift_on_table(table, model, 0.95, 200_000, 10_000, 0.0, make_rng(seed))
    found = detect_drift_on_table(table, model, 0.95, 200_000, 10_000, 0.0, make_rng(seed), stall_factor=STALL_FACTOR)
    assert found.reached and not found.stalled
    assert (found.steps, found.covered) == (plain.steps, plain.covered)
    assert np.array_equal(found.drift, plain.drift)


def test_an_unreachable_rho_stops_on_the_stall_inside_the_budget() -> None:
    """rho = 1 cannot be met (the obstacle seals three cells off): the detector takes all but 2 of the 1024
    reachable pairs (the budget's run takes all 1024), then 70,000 steps find nothing new and it stops."""
    _, model = pretrained(MAZE)
    table = TransitionTable(*table_of(drifted_env(MAZE)))
    found = detect_drift_on_table(table, model, 1.0, 300_000, 10_000, 0.0, make_rng(0), stall_factor=STALL_FACTOR)
    reachable = reachable_states(table.next_state, table.start)
    assert int(np.count_nonzero(model.count[reachable])) == 1024
    assert found.stalled and found.covered == 1022
    assert found.steps < 300_000 / 2
    assert found.drift.sum() == 2


@pytest.mark.parametrize("bad", [-1.0, True, "10"])
def test_a_bad_stall_factor_is_refused(bad) -> None:
    model, table = loca_model_and_transition_table()
    with pytest.raises(ValueError, match="stall_factor"):
        detect_drift_on_table(table, model, 0.95, 1_000, 100, 0.0, make_rng(0), stall_factor=bad)
