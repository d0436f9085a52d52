"""The optimistic sweep (``Sweep(optimism=...)``, the default's): untried moves and bumps valued by a bonus that grows
while they wait, in the table the learner acts on; Q itself stays the record's values."""

from __future__ import annotations

import numpy as np
import pytest
from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import AutoTest, Route, Strategy, Sweep
from sb3_incrl.core.model import empty_model, record_transition
from sb3_incrl.core.optimism import (
    NO_OPTIMISM,
    Optimism,
    BUMP_BACKOFF,
    bonus_weight,
    note_pair,
    optimism_cap,
    optimistic_value,
    refresh_every,
)
from sb3_incrl.core.propagation import inconsistent_pairs
from sb3_incrl.envs.generated import instances
from sb3_incrl.experiments import generated as bench
from sb3_incrl.experiments.engine import Protocol, pretrain, stage_rng
from sb3_incrl.experiments.methods import after_drift
from sb3_incrl.experiments.problems import PROBLEMS

from conftest import pretrained

GAMMA = 0.9


def two_state_model():
    """State 0: action 0 -> state 1 (reward 1, terminal), action 1 a bump (reward -1), action 2 untried;
    state 1 never acted from."""
    model = empty_model(2, 3)
    record_transition(model, 0, 0, 1.0, 1, True)
    record_transition(model, 0, 1, -1.0, 0, False)
    return model


def test_an_optimistic_pair_is_worth_staying_for_its_reward_plus_the_bonus() -> None:
    model = two_state_model()
    q = np.array([[1.0, -1.0 + GAMMA, 0.0], [0.0, 0.0, 0.0]])
    last = np.zeros((2, 3), np.int64)
    small = Optimism(last, 25, 0.01, 0.0, np.inf)  # bonus 0.01 * 5 = 0.05
    # a bump may have opened: it pays the usual reward (0) + the bonus; staying is worth 0.05 / (1 - gamma) = 0.5 <
    # the state's best other pair (1), so the record's value stands (-inf: no optimism)
    assert optimistic_value(q, model, small, 0, 1, GAMMA) == -np.inf
    # an untried pair valued the same way is worth its reward + gamma x the best other pair
    assert optimistic_value(q, model, small, 0, 2, GAMMA) == pytest.approx(0.05 + GAMMA * 1.0)
    medium = small._replace(now=100)  # bonus 0.1: staying (1.0) ties the best other pair, for the bump too
    assert optimistic_value(q, model, medium, 0, 1, GAMMA) == pytest.approx(0.1 / (1 - GAMMA))
    assert optimistic_value(q, model, medium, 0, 2, GAMMA) == pytest.approx(0.1 / (1 - GAMMA))
    large = Optimism(last, 10_000, 0.01, 0.0, np.inf)  # bonus 1: staying (10) beats every other pair
    assert optimistic_value(q, model, large, 0, 2, GAMMA) == pytest.approx(1.0 / (1 - GAMMA))
    # never worth more than the cap (the most the learner has seen the world pay)
    assert optimistic_value(q, model, large._replace(cap=1.5), 0, 2, GAMMA) == 1.5
    assert optimism_cap(q, 0.01, 1e-2) == 1.0 and optimism_cap(q, 0.5, 1e-2) == 50.0
    assert optimism_cap(q, 0.0, 1e-2) == 0.0  # nothing recorded yet: no optimism
    # no optimism: the recorded move, a state never acted from, kappa 0
    assert optimistic_value(q, model, large, 0, 0, GAMMA) == -np.inf
    assert optimistic_value(q, model, large, 1, 0, GAMMA) == -np.inf
    assert optimistic_value(q, model, NO_OPTIMISM._replace(last=last), 0, 2, GAMMA) == -np.inf


def test_a_bump_retried_and_still_blocked_waits_backoff_times_longer() -> None:
    model = two_state_model()
    q = np.zeros((2, 3))
    last = np.zeros((2, 3), np.int64)
    note_pair(q, model, last, 0, 1, 300, GAMMA)  # the bump retried after waiting 300 steps
    assert last[0, 1] == 300 + (BUMP_BACKOFF - 1) * 300  # its bonus grows again from then on
    note_pair(q, model, last, 0, 1, 400, GAMMA)  # an exploring step into it meanwhile does not shorten the wait
    assert last[0, 1] == 300 * BUMP_BACKOFF
    note_pair(q, model, last, 0, 0, 400, GAMMA)  # a pair whose record shows where it leads: from now
    assert last[0, 0] == 400


def test_a_step_asks_for_a_plan_only_for_a_new_state_or_a_bump_valued_above_its_record() -> None:
    model = two_state_model()
    record_transition(model, 0, 0, 0.0, 0, False)  # the move now varies: 1 (terminal, reward 1) or back to 0
    last = np.zeros((2, 3), np.int64)
    backup = 0.5 + 0.5 * GAMMA * 2.0  # half of reward 1, half of gamma x V(0) = 2 (the untried pair's)
    q = np.array([[backup + 0.3, 1.5, 2.0], [0.0, 0.0, 0.0]])  # the moved pair above its record, the bump too
    # the varying move stands above its record (its mean moved): the continual plan of moved records follows that
    assert not note_pair(q, model, last, 0, 0, 10, GAMMA)
    # the bump valued above its record (-1 + gamma x 2) by its bonus, which the step resets: its state planned again
    assert note_pair(q, model, last, 0, 1, 10, GAMMA)
    q[0, 1] = -1.0 + GAMMA * 2.0  # the bump at its record: nothing to plan
    assert not note_pair(q, model, last, 0, 1, 20, GAMMA)
    assert note_pair(q, model, last, 1, 0, 30, GAMMA)  # state 1 acted from for the first time: its pairs wait now
    assert (last[1] == 30).all()


def test_the_bonus_weight_is_in_units_of_the_largest_reward_and_an_untried_pair_pays_the_usual_one() -> None:
    model = empty_model(3, 2)
    for s in range(3):
        record_transition(model, s, 0, -1.0, (s + 1) % 3, False)
    record_transition(model, 2, 1, -100.0, 2, True)
    assert bonus_weight(1e-3, model) == (pytest.approx(0.1), -1.0)
    assert bonus_weight(1e-3, empty_model(3, 2)) == (0.0, 0.0)
    assert refresh_every(40) == 100 and refresh_every(40_000) == 800


def test_an_untried_pair_pays_what_a_step_pays_even_where_bumps_are_most_of_the_record() -> None:
    # a corridor: each state has one move on and two walls; the walls' -100 is the most common reward by pairs
    model = empty_model(4, 3)
    for s in range(3):
        record_transition(model, s, 0, 0.0, s + 1, False)
        for a in (1, 2):
            record_transition(model, s, a, -100.0, s, False)
    assert bonus_weight(1e-3, model) == (pytest.approx(0.1), 0.0)
    only_bumps = empty_model(2, 2)
    record_transition(only_bumps, 0, 1, -100.0, 0, False)
    assert bonus_weight(1e-3, only_bumps) == (pytest.approx(0.1), -100.0)


def test_q_stays_the_record_values_and_the_learner_acts_on_the_raised_table() -> None:
    q, arrays = pretrained("sb3_incrl/SimpleMaze-v0")
    model = TabularQ("TabularPolicy", "sb3_incrl/SimpleMaze-v0", exploration_initial_eps=0.1, seed=0)
    model.q_table[:], model.env_model.arrays = q, arrays
    adapt = IncrementalAdapt()
    model.learn(3_000, callback=adapt)
    record = model.env_model.arrays
    assert inconsistent_pairs(model.q_table, record, model.gamma, 1e-3, 1e-3, 1e-12).size == 0
    state = adapt.state()["optimism"]
    assert np.all(state["behaviour_q"] >= model.q_table - 0.05)  # (both within the sweep's threshold of their fixed points)
    # the bumps the raised table led the learner to retry (every wall within reach), still walls: their waits grew
    assert (state["last"] > state["clock"]).sum() >= 20
    assert model.behaviour_q is None  # a learn call without the callback acts on Q again


def test_bad_optimism_is_refused_early(tmp_path) -> None:
    with pytest.raises(ValueError, match=r"optimism=0.001\) needs continual=True"):
        Sweep(optimism=1e-3)
    with pytest.raises(ValueError, match="optimism"):
        Sweep(continual=True, optimism=-1.0)
    model = TabularQ("TabularPolicy", "sb3_incrl/SimpleMaze-v0", gamma=1.0, seed=0)
    with pytest.raises(ValueError, match="needs gamma < 1"):
        model.learn(10, callback=IncrementalAdapt())
    model = TabularQ("TabularPolicy", "sb3_incrl/SimpleMaze-v0", seed=0)
    model.learn(200, callback=IncrementalAdapt())
    model.save(tmp_path / "model.zip")
    loaded = TabularQ.load(tmp_path / "model.zip", env="sb3_incrl/SimpleMaze-v0")
    assert np.array_equal(
        loaded.adaptation_state["optimism"]["last"], model.current_adaptation_state()["optimism"]["last"]
    )
    loaded.adaptation_state["optimism"]["last"] = loaded.adaptation_state["optimism"]["last"][:1]
    with pytest.raises(ValueError, match="optimism.last must be an int64 array"):
        loaded.learn(10, callback=IncrementalAdapt())


def test_a_detour_through_cells_the_model_never_saw_is_found_only_with_the_bonus(tmp_path) -> None:
    """A generated loop maze (held-out seed 100033) whose obstacle makes the optimum run up a corridor the
    well-trained model never entered: without the bonus, epsilon never takes the learner up it within the budget."""
    (instance,) = instances("loop-maze", "block-short", [100033], 1)
    settings = bench.Settings()
    assert bench.pretrain(instance, "epsilon_greedy", settings, tmp_path)["well_optimal"]
    names = ["incremental-default", "incremental-auto-route-continual"]
    runs = bench.run_cell_instance(instance, "well", "epsilon_greedy", names, settings, tmp_path)["methods"]
    assert bench.METHODS["incremental-auto-route-continual"].callback is not None
    assert Strategy.default() == Strategy(AutoTest(), Route(), Sweep(continual=True, optimism=3e-3))
    assert runs["incremental-default"]["optimal"] and runs["incremental-default"]["interaction"] < 6_000
    assert not runs["incremental-auto-route-continual"]["optimal"]  # 10,000 steps, never optimal


@pytest.mark.parametrize("exploration", ["epsilon_greedy", "softmax"])
def test_a_route_that_opens_behind_a_recorded_wall_is_found_by_retrying_the_bump(exploration) -> None:
    """The shortcut maze: the gap the model recorded as a wall (-100) opens; nothing on the old route changes, so
    only a retried bump finds it. Without the optimism (the local + route scheme) the learner stays on the old
    16-step route."""
    protocol = Protocol(episodes=100)
    problem = PROBLEMS["shortcut-maze"]
    q, model, _ = pretrain(problem.tables(False), protocol, exploration, stage_rng(0, 0, exploration, "pretrain"))
    drifted = problem.tables(True)
    found = after_drift("incremental-default", q, model, drifted, protocol, exploration, 0, 0)
    assert 0 <= found["episodes_to_optimal"] <= 60
    stays = after_drift("incremental-local-route", q, model, drifted, protocol, exploration, 0, 0)
    assert stays["episodes_to_optimal"] == -1
