"""The baselines: Dyna-Q, Dyna-Q+, prioritized sweeping and PRQL on hand-checked cases, the SB3 path
step for step against the engine, save / load, and replan at the drift."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_incrl import PRQL, DynaQ, DynaQPlus, PrioritizedSweepingQ, TabularQ
from sb3_incrl.core.model import empty_model, record_transition
from sb3_incrl.core.neighbourhood import predecessor_index
from sb3_incrl.core.planning import (
    BACKUPS, CLOCK, EVALUATIONS, HEAP_SIZE, after_real_step, bonus_backup, dyna_q_step, keep_newest,
    new_planner, planned_episode, pop_top_pair, queue_pair, sweeping_step,
)
from sb3_incrl.core.prql import (
    NEW, OLD, PSI_START, TAU, choose_policy, end_episode, new_reuse, note_reward, prql_episode, reuse_action,
    start_episode,
)
from sb3_incrl.core.qlearning import EPSILON_GREEDY
from sb3_incrl.core.rng import make_rng, random_uniform
from sb3_incrl.experiments.engine import Protocol, pretrain, stage_rng
from sb3_incrl.experiments.methods import after_drift
from sb3_incrl.experiments.problems import PROBLEMS

GAMMA = 0.5


def chain():
    """0 -> 1 (reward 1) -> 2 (reward 10, the episode ends), one action: Q* = [1 + 0.5 * 10, 10] = [6, 10]."""
    model = empty_model(3, 1)
    record_transition(model, 0, 0, 1.0, 1, False)
    record_transition(model, 1, 0, 10.0, 2, True)
    return np.zeros((3, 1)), model


@pytest.mark.parametrize("seed, drawn, expected", [(7, [1, 0, 1], [6.0, 10.0]), (2, [0, 0, 1], [1.0, 10.0])])
def test_dyna_q_backs_up_the_drawn_pairs_in_full(seed: int, drawn: list[int], expected: list[float]) -> None:
    """Three backups on the chain: pair 1 then 0 gives Q* at once; 0 before 1 bootstraps from Q(1) = 0."""
    q, model = chain()
    planner = new_planner(model, "dyna_q", 3)
    assert list(planner.known[:2]) == [0, 1]
    probe = make_rng(seed)
    assert [min(int(random_uniform(probe) * 2), 1) for _ in range(3)] == drawn
    dyna_q_step(q, model, planner, 1, 0, False, GAMMA, make_rng(seed))
    np.testing.assert_array_equal(q[:2, 0], expected)
    assert planner.counters[BACKUPS] == 3


def test_dyna_q_plus_bonus_and_untried_actions() -> None:
    """The bonus is added to the modelled reward; an untried action returns to its state with reward 0."""
    q = np.array([[3.0, 5.0], [4.0, 0.0], [0.0, 0.0]])
    model = empty_model(3, 2)
    record_transition(model, 0, 0, 1.0, 1, False)
    assert bonus_backup(q, model, 0, 1, GAMMA, 2.0) == 2.0 + 0.5 * 5.0  # untried: back to state 0
    assert bonus_backup(q, model, 0, 0, GAMMA, 2.0) == 1.0 + 0.5 * 4.0 + 2.0
    planner = new_planner(model, "dyna_q_plus", 0, kappa=1.0)
    assert sorted(planner.known[:planner.counters[0]]) == [0, 1]  # both actions of the visited state 0
    for _ in range(3):  # three real steps on (0, 0): the clock ticks, the pair's last try follows
        record_transition(model, 0, 0, 1.0, 1, False)
        after_real_step(q, model, planner, 0, 0, 1.0, 1, False, GAMMA, make_rng(0))
    assert planner.counters[CLOCK] == 3 and planner.last_tried[0, 0] == 3 and planner.last_tried[0, 1] == 0
    planner = planner._replace(steps=1)
    q[:] = 0.0
    q[0] = [3.0, 5.0]
    rng = make_rng(1)
    drawn = min(int(random_uniform(make_rng(1)) * 2), 1)
    after_real_step(q, model, planner, 0, 0, 1.0, 1, False, GAMMA, rng)
    # tau = 4 - 0 for the untried action 1, 4 - 4 for the action just tried
    expected = {0: 1.0 + 0.5 * 0.0 + 0.0, 1: 2.0 + 0.5 * 5.0}[int(planner.known[drawn])]
    assert q[0, int(planner.known[drawn])] == expected


def test_the_model_keeps_the_newest_observation_of_a_contradicted_pair() -> None:
    model = empty_model(2, 1)
    for _ in range(3):
        record_transition(model, 0, 0, 0.0, 1, False)
    assert not keep_newest(model, 0, 0, 0.0, 1, False, 0.0)  # consistent: nothing changes, no new edge
    assert model.count[0, 0] == 3
    record_transition(model, 0, 0, -100.0, 0, False)  # the drift: a wall now, bounce back
    assert keep_newest(model, 0, 0, -100.0, 0, False, 0.0)
    assert model.count[0, 0] == 1 and model.reward_sum[0, 0] == -100.0
    assert list(model.successor[0, 0]) == [0, -1] and model.successor_count[0, 0, 0] == 1


def test_the_queue_pops_in_priority_order() -> None:
    planner = new_planner(empty_model(6, 1), "prioritized_sweeping", 0)
    for pair, priority in [(2, 0.5), (4, 2.0), (1, 1.0), (5, 3.0), (0, 0.7)]:
        queue_pair(planner, pair, priority)
    queue_pair(planner, 2, 2.5)  # raised
    queue_pair(planner, 5, 0.1)  # a lower priority leaves a queued pair as it is
    assert planner.counters[HEAP_SIZE] == 5
    assert [pop_top_pair(planner) for _ in range(5)] == [5, 2, 4, 1, 0]
    assert planner.counters[HEAP_SIZE] == 0 and np.all(planner.heap_where == -1)


def test_prioritized_sweeping_queues_the_predecessors() -> None:
    """Real step at the goal: pop (1, 0) -> Q(1) = 10, queue its predecessor (0, 0) at |6 - 0|; pop it -> 6."""
    q, model = chain()
    planner = new_planner(model, "prioritized_sweeping", 1, theta=1e-3)
    sweeping_step(q, model, planner, 1, 0, False, GAMMA, make_rng(0))
    np.testing.assert_array_equal(q[:2, 0], [0.0, 10.0])
    assert planner.counters[HEAP_SIZE] == 1 and planner.heap_pair[0] == 0 and planner.heap_priority[0] == 6.0
    planner = planner._replace(steps=50)
    sweeping_step(q, model, planner, 1, 0, False, GAMMA, make_rng(0))  # (1, 0) is settled: not queued again
    np.testing.assert_array_equal(q[:2, 0], [6.0, 10.0])
    assert planner.counters[BACKUPS] == 2 and planner.counters[EVALUATIONS] == 3 and planner.counters[HEAP_SIZE] == 0


def test_prql_choice_reuse_and_gains() -> None:
    """Softmax over the gains, pi-reuse's psi, and the per-episode updates of W, psi and tau."""
    q_old = np.array([[0.0, 1.0], [2.0, 0.0]])
    reuse = new_reuse(q_old, psi=1.0, nu=0.9, upsilon=0.5, tau=1.0, delta_tau=0.25)
    reuse.gains[:] = [-1.0, 1.0]
    rng = make_rng(3)
    n = 20_000
    p_old = np.exp(-1.0) / (np.exp(-1.0) + np.exp(1.0))
    picked = np.mean([choose_policy(reuse, rng) for _ in range(n)])
    assert abs(picked - p_old) < 4 * np.sqrt(p_old * (1 - p_old) / n)
    reuse.gains[:] = 0.0
    reuse.reusing[0] = True
    reuse.psi[0] = 1.0
    q_new = np.zeros((2, 2))
    assert reuse_action(q_new, reuse, 0, 0, EPSILON_GREEDY, 0.0, rng) == 1  # psi = 1: the old greedy action
    assert reuse_action(q_new, reuse, 0, 1, EPSILON_GREEDY, 0.0, rng) in (0, 1)
    assert reuse.psi[0] == 0.25  # upsilon per step
    reuse.gain[0], reuse.discount[0] = 0.0, 1.0
    for r in (1.0, 2.0, 4.0):
        note_reward(reuse, 0, r, GAMMA)
    assert reuse.gain[0] == 1.0 + 0.5 * 2.0 + 0.25 * 4.0
    end_episode(reuse, 0)
    assert reuse.gains[OLD] == 3.0 and reuse.uses[OLD] == 1 and reuse.gains[NEW] == 0.0
    assert reuse.schedule[PSI_START] == 0.9 and reuse.schedule[TAU] == 1.25 and reuse.starting[0]
    start_episode(reuse, 0, rng)
    assert reuse.psi[0] == 0.9 and reuse.gain[0] == 0.0 and not reuse.starting[0]


# -- the SB3 path runs the engine's functions ------------------------------------------------------------


def _engine_episodes(episode, learner, q, model, seed: int, episodes: int, epsilon: float) -> int:
    table = PROBLEMS["simple-maze"].tables(drifted=False).table
    rng = make_rng(seed)
    return sum(episode(q, model, table, EPSILON_GREEDY, epsilon, 0.1, 0.95, 10_000, rng, learner)
               for _ in range(episodes))


def _agent(cls, seed: int, epsilon: float, **kwargs):
    env = PROBLEMS["simple-maze"].make_env(drifted=False)
    return cls("TabularPolicy", env, learning_rate=0.1, gamma=0.95, exploration_initial_eps=epsilon,
               exploration_final_eps=epsilon, seed=seed, **kwargs)


@pytest.mark.parametrize("cls, plan, kwargs", [
    (DynaQ, "dyna_q", {"planning_steps": 5}),
    (DynaQPlus, "dyna_q_plus", {"planning_steps": 5, "kappa": 0.5}),
    (PrioritizedSweepingQ, "prioritized_sweeping", {"planning_steps": 5, "theta": 1e-3}),
])
def test_sb3_planner_is_the_engine_step_for_step(cls, plan: str, kwargs: dict) -> None:
    """Same seed, same table, from Q = 0: the same Q, model and planning counters after 3 episodes."""
    q = np.zeros((PROBLEMS["simple-maze"].tables(False).next_state.shape))
    model = empty_model(*q.shape)
    planner = new_planner(model, plan, kwargs["planning_steps"], kappa=kwargs.get("kappa", 0.0),
                          theta=kwargs.get("theta", 0.0))
    steps = _engine_episodes(planned_episode, planner, q, model, 5, 3, 0.3)
    agent = _agent(cls, 5, 0.3, **kwargs)
    agent.learn(steps)
    assert steps > 100 and agent._episode_num == 3
    assert planner.counters[BACKUPS] > 0
    np.testing.assert_array_equal(agent.q_table, q)
    np.testing.assert_array_equal(agent.env_model.arrays.count, model.count)
    np.testing.assert_array_equal(agent.planner_counters, planner.counters)


def test_sb3_prql_is_the_engine_step_for_step() -> None:
    """PRQL reusing a learned Q: the same new Q, gains and reuse schedule as the engine's episodes."""
    teacher = _agent(TabularQ, 0, 0.5)
    teacher.learn(3000)
    q_old = teacher.q_table.copy()
    q = np.zeros_like(q_old)
    reuse = new_reuse(q_old, psi=1.0, nu=0.9, upsilon=0.95, delta_tau=0.05)
    steps = _engine_episodes(prql_episode, reuse, q, empty_model(*q.shape), 9, 6, 0.2)
    agent = _agent(PRQL, 9, 0.2, old_q_table=q_old, nu=0.9, upsilon=0.95)
    agent.learn(steps)
    assert agent._episode_num == 6 and reuse.uses.sum() == 6
    np.testing.assert_array_equal(agent.q_table, q)
    np.testing.assert_array_equal(agent.reuse_gains, reuse.gains)
    np.testing.assert_array_equal(agent.reuse_schedule, reuse.schedule)


@pytest.mark.parametrize("cls, kwargs", [
    (DynaQPlus, {"planning_steps": 3, "kappa": 0.5}),
    (PrioritizedSweepingQ, {"planning_steps": 3}),
    (PRQL, {"old_q_table": np.ones((144, 4))}),  # SimpleMaze-v0: 12 x 12 cells, 4 actions
])
def test_save_load_round_trip(tmp_path, cls, kwargs: dict) -> None:
    agent = _agent(cls, 1, 0.3, **kwargs)
    agent.learn(500)
    agent.save(tmp_path / "agent.zip")
    loaded = cls.load(tmp_path / "agent.zip", env=PROBLEMS["simple-maze"].make_env(drifted=False))
    np.testing.assert_array_equal(loaded.q_table, agent.q_table)
    prefix = "reuse_" if cls is PRQL else "planner_"
    names = [name for name in vars(agent) if name.startswith(prefix)]
    assert len(names) >= 6
    for name in names:
        np.testing.assert_array_equal(getattr(loaded, name), getattr(agent, name))
    loaded.learn(200)  # and it goes on learning from there


def test_the_planner_follows_a_model_that_grew_slots() -> None:
    """After ``EnvModel.grow`` (a pair met more next states than slots), the reversed graph has room for them."""
    agent = _agent(PrioritizedSweepingQ, 2, 0.3, planning_steps=3)
    agent.learn(300)
    agent.env_model.grow()
    indptr, pairs = predecessor_index(agent.env_model.arrays)
    planner = agent.planner
    assert planner.predecessors.shape[0] == agent.env_model.arrays.successor.size
    np.testing.assert_array_equal(planner.indptr, indptr)
    np.testing.assert_array_equal(planner.predecessors[:pairs.size], pairs)
    agent.learn(300, reset_num_timesteps=False)


def test_bad_planner_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="planning_steps=-1"):
        _agent(DynaQ, 0, 0.1, planning_steps=-1)
    with pytest.raises(ValueError, match="kappa=-0.5"):
        _agent(DynaQPlus, 0, 0.1, kappa=-0.5)
    with pytest.raises(ValueError, match="old_q_table"):
        _agent(PRQL, 0, 0.1)
    with pytest.raises(ValueError, match="shape"):
        _agent(PRQL, 0, 0.1, old_q_table=np.zeros((3, 4)))


# -- the engine's entries after the drift ---------------------------------------------------------------


def test_baselines_after_the_drift_on_simple_maze() -> None:
    """From the same pre-trained Q and model: replan is optimal at once (as the scheme), the planners within a
    few episodes at a fraction of the scheme's interaction (no detector); every record counts its backups."""
    problem = PROBLEMS["simple-maze"]
    protocol = Protocol(episodes=30, pretrain_episodes=300)
    original, drifted = problem.tables(False), problem.tables(True)
    q_old, model_old, _ = pretrain(original, protocol, "epsilon_greedy", stage_rng(0, 0, "epsilon_greedy", "pretrain"))
    records = {m: after_drift(m, q_old, model_old, drifted, protocol, "epsilon_greedy", 0, 0)
               for m in ("incremental", "replan", "dyna-q", "dyna-q+", "prioritized-sweeping", "prql")}
    assert records["replan"]["episodes_to_optimal"] == 0
    assert records["replan"]["detector_steps"] == records["incremental"]["detector_steps"]
    assert records["replan"]["neighbourhood_pairs"] >= records["incremental"]["neighbourhood_pairs"]
    for method in ("dyna-q", "dyna-q+", "prioritized-sweeping"):  # no detector: far less interaction
        assert 0 <= records[method]["episodes_to_optimal"] <= 10, method
        assert records[method]["total_steps"] < 0.5 * records["incremental"]["total_steps"], method
        assert records[method]["planning_backups"] > 0 and records[method]["detector_steps"] == 0
    assert records["dyna-q"]["planning_backups"] == 50 * records["dyna-q"]["learning_steps"]
    assert records["prql"]["reuse_episodes"] > 0 and records["prql"]["planning_backups"] == 0


def test_dyna_q_plus_finds_the_shortcut_that_dyna_q_never_takes() -> None:
    """Sutton & Barto's shortcut maze (the book's rewards): the new short route gives no surprise on the old
    one; only Dyna-Q+'s bonus on the long-untried moves into the old wall finds it."""
    problem = PROBLEMS["shortcut-maze-book"]
    protocol = Protocol(episodes=150)
    original, drifted = problem.tables(False), problem.tables(True)
    assert (original.optimal_steps, drifted.optimal_steps) == (16, 10)
    q_old, model_old, _ = pretrain(original, protocol, "epsilon_greedy", stage_rng(0, 0, "epsilon_greedy", "pretrain"))
    found = {m: after_drift(m, q_old, model_old, drifted, protocol, "epsilon_greedy", 0, 0)["episodes_to_optimal"]
             for m in ("dyna-q", "dyna-q+")}
    assert found["dyna-q"] == -1
    assert 1 <= found["dyna-q+"] <= 150
