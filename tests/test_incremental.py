"""IncrementalAdapt on TabularQ: the paper's drifts, the comparison with Q-learning, SB3 semantics, errors."""

from __future__ import annotations

import glob
import json

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ProgressBarCallback
from stable_baselines3.common.env_util import make_vec_env
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.algorithm import last_callback
from sb3_incrl.adapt import ExactTest, Neighbourhood, Uniform
from sb3_incrl.core.model import empty_model
from sb3_incrl.core.qlearning import EPSILON_GREEDY, run_episodes
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.core.rng import make_rng
from sb3_incrl.envs import DriftSchedule
from sb3_incrl.envs.toy_text import ToyTextDrifts

from conftest import StopOnOptimalPath, Table, drifted_env, greedy_steps, pretrained, table_of

MAZE = "sb3_incrl/Maze-v0"
SIMPLE = "sb3_incrl/SimpleMaze-v0"
UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
#: exploration after the drift, the same for the three methods (the authors' incremental start value)
EPSILON = 0.1
ALPHA = 0.01  # the paper's
SEEDS = range(10)
#: steps of Q-learning after which a run that has not found the new optimal path is counted as this many
DIRECT_CAP = 1_000_000
PAPER_DRIFT = [{"at_episode": 0, "kind": "add_obstacle", "cell": [13, 10]}]


def state(cell: tuple[int, int], cols: int = 22) -> int:
    return cell[0] * cols + cell[1]


def after(env_id: str, drifts: list[dict]) -> Table:
    """The table of the layout after all ``drifts``."""
    env = gym.make(env_id)
    for drift in drifts:
        getattr(env.unwrapped, drift["kind"])(drift["cell"])
    return table_of(env)


def pretrained_model(env: gym.Env, env_id: str, seed: int = 0, **kwargs) -> TabularQ:
    """A TabularQ holding the Q-table and model of the paper's pre-training on the original layout."""
    q, arrays = pretrained(env_id, seed)
    model = TabularQ(
        "TabularPolicy", env, learning_rate=ALPHA, exploration_initial_eps=EPSILON,
        exploration_final_eps=EPSILON, seed=seed, **kwargs,
    )
    model.q_table[:] = q
    model.env_model.arrays = arrays
    return model


def drifting(env_id: str, drifts: list[dict]) -> gym.Env:
    return DriftSchedule(gym.make(env_id), drifts)


# ---------------------------------------------------------------- the paper's maze
def q_learning_steps_to_optimal_path(q: np.ndarray, table: Table, seed: int, every: int = 500) -> int:
    """Steps of Q-learning (compiled core, episode by episode) until the greedy path is optimal;
    ``DIRECT_CAP`` if never (a lower bound then). Checked at the first episode end after each
    ``every`` steps, to keep the test fast: it may miss a transient optimum, which a check after every
    episode finds (means over the 10 seeds then: 323k and 384k instead of 323k and 392k)."""
    model = empty_model(*q.shape)
    rng = make_rng(seed)
    one_episode = np.array([EPSILON])
    optimal = table.optimal_steps
    total = checked = 0
    while total < DIRECT_CAP:
        total += int(run_episodes(q, model, TransitionTable(*table),
                                  EPSILON_GREEDY, one_episode, ALPHA, 0.95, 10_000, rng)[0])
        if total - checked >= every:
            checked = total
            if greedy_steps(q, table) == optimal:
                return total
    return DIRECT_CAP


def test_incremental_reaches_the_new_optimum_far_sooner_than_q_learning() -> None:
    table = table_of(drifted_env(MAZE))
    without, with_old, incremental, detector = [], [], [], []
    for seed in SEEDS:
        q_old, _ = pretrained(MAZE, seed)
        without.append(q_learning_steps_to_optimal_path(np.zeros_like(q_old), table, 1000 + seed))
        with_old.append(q_learning_steps_to_optimal_path(q_old.copy(), table, 2000 + seed))
        model = pretrained_model(drifted_env(MAZE), MAZE, seed)
        stop = StopOnOptimalPath(table)
        adapt = IncrementalAdapt.paper()
        model.learn(100_000, callback=[adapt, stop])
        # Optimal at the end of the very episode in which the drift was met (Q_n is optimal at once).
        assert len(adapt.history) == 1
        assert [stop.reached_at] == model.get_env().envs[0].get_episode_lengths() == [model.num_timesteps]
        incremental.append(stop.reached_at)
        detector.append(model.detector_timesteps)
    including = np.add(incremental, detector)
    print(f"\nsteps to the new optimal path over {len(SEEDS)} seeds (mean):"
          f" without pi_old {np.mean(without):.0f} ({without.count(DIRECT_CAP)} runs at the cap {DIRECT_CAP}),"
          f" with pi_old {np.mean(with_old):.0f}, incremental {np.mean(incremental):.1f}"
          f" (+ detector {np.mean(detector):.0f} = {np.mean(including):.0f})")
    print(f"ratios without/incremental {np.mean(without) / np.mean(incremental):.0f}"
          f" (incl. detector {np.mean(without) / np.mean(including):.1f}),"
          f" with/incremental {np.mean(with_old) / np.mean(incremental):.0f}"
          f" (incl. detector {np.mean(with_old) / np.mean(including):.1f})")
    print("per seed:", without, with_old, incremental, detector)
    # Measured (10 seeds): ~323k (2 at the cap) and ~392k vs ~49 steps, ~27.6k with the detector.
    assert max(incremental) < 100
    for direct in (without, with_old):
        assert np.mean(direct) / np.mean(incremental) > 1_000
        assert np.mean(direct) / np.mean(including) > 4
        assert all(d > i for d, i in zip(direct, including))


EXPLORATION_KWARGS = {  # after the drift; a temperature of 1 against Q-values of tens is mostly greedy
    "epsilon_greedy": {},
    "softmax": {"exploration": "softmax", "exploration_initial_temperature": 1.0, "exploration_final_temperature": 1.0},
}


@pytest.mark.parametrize("exploration", list(EXPLORATION_KWARGS))
def test_paper_drift_is_met_inside_one_learn_and_adapted_at_once(exploration: str) -> None:
    """at_timestep drift; the greedy path is the new 43-step one right after adaptation, before any update."""
    env = drifting(MAZE, [{"at_timestep": 10, "kind": "add_obstacle", "cell": [13, 10]}])
    model = pretrained_model(env, MAZE, **EXPLORATION_KWARGS[exploration])
    table = after(MAZE, PAPER_DRIFT)
    stop = StopOnOptimalPath(table, every=1)  # checks right after IncrementalAdapt, on the same step
    adapt = IncrementalAdapt.paper()
    model.learn(5_000, callback=[adapt, stop])
    (record,) = adapt.history
    assert stop.reached_at == record["timestep"] > 10
    assert {tuple(p) for p in record["drift_pair_list"]} <= {(state((13, 11)), LEFT), (state((14, 10)), UP)}
    assert record["trigger"][0]["reward"] == -100.0 and record["trigger"][0]["recorded"] == 0.0
    assert record["neighbourhood_pairs"] in (360, 388)  # one or both drift pairs found (rho = 0.95)
    assert record["detector_coverage"] >= 0.95 and record["coverage_reached"] and record["sweep_converged"]
    assert record["sweep_backups"] == record["sweeps"] * record["neighbourhood_pairs"]
    assert model.detector_timesteps == record["detector_steps"] > 10_000


def test_same_seed_same_adaptation() -> None:
    def run() -> tuple[np.ndarray, list[dict]]:
        model = pretrained_model(drifting(MAZE, PAPER_DRIFT), MAZE, seed=4)
        adapt = IncrementalAdapt.paper()
        model.learn(1_000, callback=adapt)
        return model.q_table.copy(), [{k: v for k, v in r.items() if k != "adapt_seconds"} for r in adapt.history]

    (q1, h1), (q2, h2) = run(), run()
    assert np.array_equal(q1, q2) and h1 == h2 and len(h1) == 1


class OutOfRangeDetector(Uniform):
    """A user's detector with a bug: the pairs it says it took lie outside the table."""

    def detect(self, world, model, surprise, tolerance):
        detection = super().detect(world, model, surprise, tolerance)
        return detection._replace(taken=np.array([3, model.count.size + 7], np.int64))


def test_a_detection_whose_pairs_lie_outside_the_table_is_refused() -> None:
    """The callback plans between changes without checking its arguments (they are its own): a detection is
    checked when it arrives, so a user's detector that names pairs outside the table gets a clear error, not a
    crash, and the model keeps what it had."""
    model = pretrained_model(drifting(MAZE, PAPER_DRIFT), MAZE, seed=4)
    q_before = model.q_table.copy()
    adapt = IncrementalAdapt(test=ExactTest(), detector=OutOfRangeDetector(), update=Neighbourhood())
    with pytest.raises(ValueError, match=r"a detection's taken pairs holds pairs outside \[0, 1936\)"):
        model.learn(1_000, callback=adapt)
    assert not adapt.history and np.isfinite(model.q_table).all()
    assert np.abs(model.q_table - q_before).max() < 1.0  # (Q-learning's steps before the drift, no update)


@pytest.mark.parametrize("key", ["new_pairs", "moved_pairs"])
def test_saved_queued_pairs_outside_the_table_are_refused(key: str) -> None:
    """The pairs a saved state queues for a plan are checked when it is taken up (the plans are not)."""
    model = pretrained_model(drifting(MAZE, []), MAZE)
    model.adaptation_state = {key: [5, model.q_table.size]}
    with pytest.raises(ValueError, match=rf"cannot be taken up: {key} holds pairs outside \[0, 1936\)"):
        model.learn(10, callback=IncrementalAdapt())


class CountedQ(TabularQ):
    """TabularQ counting the steps a callback recorded and learned in its own compiled call."""

    learned_by_callback = 0

    def step_learned(self, alpha: float, abs_td: float, stopped: int) -> None:
        self.learned_by_callback += 1
        super().step_learned(alpha, abs_td, stopped)


class AfterAdapt(BaseCallback):
    """A callback after IncrementalAdapt: the update must then learn every step itself (this one runs in between)."""

    def _on_step(self) -> bool:
        return True


@pytest.mark.filterwarnings("ignore:rich is experimental")
@pytest.mark.parametrize("make", [IncrementalAdapt, IncrementalAdapt.paper], ids=["default", "paper"])
@pytest.mark.parametrize("n_envs", [1, 2])
def test_a_step_learned_in_the_judgement_call_is_the_update_s_step(make, n_envs: int) -> None:
    """IncrementalAdapt last in the chain learns a quiet step in its judgement's compiled call: the same run, bit for
    bit (Q, model, random stream, the drift's record), as when a callback after it leaves every step to the update."""

    def run(extra: list[BaseCallback]) -> tuple[CountedQ, IncrementalAdapt]:
        env = make_vec_env(lambda: drifting(MAZE, PAPER_DRIFT), n_envs=n_envs, seed=4)
        model = CountedQ("TabularPolicy", env, learning_rate=ALPHA, exploration_initial_eps=EPSILON,
                         exploration_final_eps=EPSILON, seed=4)  # fmt: skip
        q, arrays = pretrained(MAZE, 4)
        model.q_table[:] = q
        model.env_model.arrays = arrays
        adapt = make()
        model.learn(3_000, callback=[adapt, *extra], progress_bar=not extra)  # (a bar after it: it only draws)
        return model, adapt

    (fused, by_call), (apart, by_update) = run([]), run([AfterAdapt()])
    assert fused.last_callback is None  # (the chain is not kept past learn)
    assert fused.learned_by_callback > 2_000 // n_envs and apart.learned_by_callback == 0
    assert np.array_equal(fused.q_table, apart.q_table)
    assert all(np.array_equal(x, y) for x, y in zip(fused.env_model.arrays, apart.env_model.arrays, strict=True))
    assert np.array_equal(fused._rng, apart._rng) and fused._episode_num == apart._episode_num
    drop = ("adapt_seconds",)
    assert len(by_call.history) >= 1
    assert [{k: v for k, v in r.items() if k not in drop} for r in by_call.history] == [
        {k: v for k, v in r.items() if k not in drop} for r in by_update.history
    ]


@pytest.mark.parametrize("n_envs", [1, 2])
def test_a_step_learned_in_the_change_test_s_call_is_the_update_s_step(n_envs: int) -> None:
    """Under the change test (a slippery lake: the default's automatic test turns statistical), IncrementalAdapt last
    in the chain makes the optimistic note, the test and the learning of a quiet step one compiled call: the same
    run, bit for bit, as when a callback after it leaves every step to the update, through a slip change it finds."""

    def run(extra: list[BaseCallback]) -> tuple[CountedQ, IncrementalAdapt]:
        def lake() -> gym.Env:
            lake = ToyTextDrifts(gym.make("FrozenLake-v1", map_name="8x8", is_slippery=True))
            return DriftSchedule(lake, drifts=[{"at_timestep": 3_000, "kind": "set_slip", "p": 0.0}])

        env = make_vec_env(lake, n_envs=n_envs, seed=2)
        model = CountedQ("TabularPolicy", env, learning_rate=ALPHA, gamma=0.95, exploration_initial_eps=EPSILON,
                         exploration_final_eps=EPSILON, seed=2)  # fmt: skip
        adapt = IncrementalAdapt()
        model.learn(10_000, callback=[adapt, *extra])
        return model, adapt

    (fused, by_call), (apart, by_update) = run([]), run([AfterAdapt()])
    assert fused.learned_by_callback > 6_000 // n_envs and apart.learned_by_callback == 0
    assert np.array_equal(fused.q_table, apart.q_table)
    assert all(np.array_equal(x, y) for x, y in zip(fused.env_model.arrays, apart.env_model.arrays, strict=True))
    assert np.array_equal(fused._rng, apart._rng) and fused._episode_num == apart._episode_num
    assert by_call.planning_backups == by_update.planning_backups > 0
    drop = ("adapt_seconds",)
    assert [r["cause"] for r in by_call.history][:1] == ["change"]
    assert [{k: v for k, v in r.items() if k not in drop} for r in by_call.history] == [
        {k: v for k, v in r.items() if k not in drop} for r in by_update.history
    ]


def test_the_last_callback_is_the_chain_s_last_a_progress_bar_aside() -> None:
    first, second = AfterAdapt(), AfterAdapt()
    assert last_callback(CallbackList([first, CallbackList([second, ProgressBarCallback()])])) is second
    assert last_callback(CallbackList([first, ProgressBarCallback()])) is first
    assert last_callback(second) is second


def test_trigger_pair_the_detector_missed_is_a_drift_pair_of_its_own() -> None:
    """A 50-step detector budget never gets near the obstacle: the learner's own surprising step is
    still a drift pair (its observation the newest model of it), so it is swept and never triggers again."""
    model = pretrained_model(drifting(MAZE, PAPER_DRIFT), MAZE)
    adapt = IncrementalAdapt(test="exact", detector=Uniform(max_steps=50), update=Neighbourhood())
    model.learn(300, callback=adapt)
    first = adapt.history[0]
    (trigger,) = first["trigger"]
    assert (first["drift_pairs"], first["detector_steps"]) == (1, 50)
    assert first["drift_pair_list"] == [[trigger["state"], trigger["action"]]]
    assert first["neighbourhood_pairs"] > 100 and first["sweep_converged"]
    assert not first["coverage_reached"] and first["detector_coverage"] < 0.1
    assert model.env_model.reward(trigger["state"], trigger["action"]) == -100.0
    assert len(adapt.history) <= 2  # at most the other drift pair, once
    assert {(t["state"], t["action"]) for r in adapt.history for t in r["trigger"]} <= {
        (state((13, 11)), LEFT), (state((14, 10)), UP)}


@pytest.mark.slow
def test_stationary_maze_never_adapts() -> None:
    model = TabularQ("TabularPolicy", MAZE, seed=3)
    adapt = IncrementalAdapt.paper()
    model.learn(200_000, callback=adapt)
    assert model.env_model.n_pairs > 900  # the maze was explored, so every reward was checked often
    assert adapt.history == [] and model.adaptation_history == [] and model.detector_timesteps == 0


SIMPLE_DRIFTS = {
    "two obstacles (7 -> 11 steps)": [{"at_episode": 2, "kind": "add_obstacle", "cell": [7, 4]},
                                      {"at_episode": 2, "kind": "add_obstacle", "cell": [8, 4]}],
    "remove obstacle (7 -> 5 steps)": [{"at_episode": 2, "kind": "remove_obstacle", "cell": [9, 3]}],
    "move goal (7 -> 11 steps)": [{"at_episode": 2, "kind": "move_goal", "cell": [2, 2]}],
}
SIMPLE_EXPECTED = {  # (optimal steps after, pairs the detector may mark, pairs it must mark)
    "two obstacles (7 -> 11 steps)": (11, {(76, DOWN), (87, RIGHT), (89, LEFT), (99, RIGHT), (101, LEFT), (112, UP)},
                                      {(112, UP)}),
    "remove obstacle (7 -> 5 steps)": (5, {(99, DOWN), (110, RIGHT), (112, LEFT)}, set()),
    "move goal (7 -> 11 steps)": (11, {(110, LEFT), (121, UP), (97, DOWN), (27, LEFT), (38, UP)}, {(110, LEFT)}),
}


@pytest.mark.parametrize("name", list(SIMPLE_DRIFTS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_simple_maze_drifts_are_detected_and_adapted(name: str, seed: int) -> None:
    drifts = SIMPLE_DRIFTS[name]
    optimal, may, must = SIMPLE_EXPECTED[name]
    table = after(SIMPLE, drifts)
    assert table.optimal_steps == optimal
    model = pretrained_model(drifting(SIMPLE, drifts), SIMPLE, seed)
    stop = StopOnOptimalPath(table, every=1)
    adapt = IncrementalAdapt.paper()
    model.learn(50_000, callback=[adapt, stop])
    (record,) = adapt.history
    assert stop.reached_at == record["timestep"]  # optimal right after adaptation
    found = {tuple(p) for p in record["drift_pair_list"]}
    assert must <= found <= may and found
    assert greedy_steps(model.q_table, table) == optimal


# ---------------------------------------------------------------- SB3 semantics
def check_bookkeeping(model: TabularQ) -> None:
    """Monitor saw every training step and none of the detector's; SB3's counters agree with it."""
    monitor = model.get_env().envs[0]
    lengths = monitor.get_episode_lengths()
    assert sum(lengths) + len(monitor.rewards) == model.num_timesteps
    assert model._episode_num == len(lengths)
    buffer = list(model.ep_info_buffer)
    assert [info["l"] for info in buffer] == lengths[-len(buffer):]
    assert [info["r"] for info in buffer] == pytest.approx(monitor.get_episode_rewards()[-len(buffer):])


def test_several_drifts_in_one_learn_keep_sb3_bookkeeping(tmp_path) -> None:
    # The second obstacle lies on the new 43-step path (45 steps then). The greedy policy right after
    # its adaptation loops between (15, 5) and (16, 5) for m <= 20 (stale old Q just outside E_dn^m);
    # m = 30 covers the states whose best route changed.
    drifts = [{"at_timestep": 10, "kind": "add_obstacle", "cell": [13, 10]},
              {"at_timestep": 200, "kind": "add_obstacle", "cell": [15, 13]}]
    env = drifting(MAZE, drifts)
    history_path = tmp_path / "history.json"
    model = pretrained_model(env, MAZE, tensorboard_log=str(tmp_path / "tb"))
    adapt = IncrementalAdapt(test="exact", detector="uniform", update=Neighbourhood(m=30), history_path=history_path)
    model.learn(3_000, callback=adapt, tb_log_name="drifts", log_interval=1)
    assert model.num_timesteps == 3_000
    check_bookkeeping(model)
    assert [r["drift"] for r in adapt.history] == [1, 2]
    first, second = adapt.history
    # The default detector copy has no DriftSchedule (a copied one would apply the second drift after
    # ~180 of its own steps): the first detection saw the first drift only.
    assert {tuple(p) for p in first["drift_pair_list"]} <= {(state((13, 11)), LEFT), (state((14, 10)), UP)}
    assert (state((15, 12)), RIGHT) in {tuple(p) for p in second["drift_pair_list"]}
    assert first["episode"] == 0 and 10 < first["timestep"] < 200 < second["timestep"]
    assert [d["timestep"] for d in env.applied] == [10, 200]
    assert model.detector_timesteps == first["detector_steps"] + second["detector_steps"]
    assert greedy_steps(model.q_table, after(MAZE, drifts)) == 45
    # The history: JSON-able, written beside the model, saved with it.
    assert json.loads(json.dumps(adapt.history)) == adapt.history
    assert json.loads(history_path.read_text()) == adapt.history
    assert model.adaptation_history == adapt.history
    model.save(tmp_path / "model.zip")
    loaded = TabularQ.load(tmp_path / "model.zip")
    assert loaded.adaptation_history == adapt.history
    assert loaded.detector_timesteps == model.detector_timesteps
    assert np.array_equal(loaded.q_table, model.q_table)
    # TensorBoard: every incremental/* scalar, at the timestep of each drift.
    (event_file,) = glob.glob(str(tmp_path / "tb" / "drifts_1" / "events.*"))
    events = EventAccumulator(event_file)
    events.Reload()
    names = ["drifts", "drift_pairs", "neighbourhood_pairs", "detector_steps", "detector_coverage", "sweeps",
             "sweep_backups", "sweep_delta_max", "adapt_seconds"]
    keys = {"drifts": "drift"}
    for name in names:
        scalars = events.Scalars(f"incremental/{name}")
        assert [e.step for e in scalars] == [r["timestep"] for r in adapt.history]
        assert [e.value for e in scalars] == pytest.approx([r[keys.get(name, name)] for r in adapt.history], rel=1e-6)


def test_drift_between_two_learn_calls(tmp_path) -> None:
    env = gym.make(MAZE)
    model = pretrained_model(env, MAZE)
    adapt = IncrementalAdapt.paper(history_path=tmp_path / "h.json")
    model.learn(500, callback=adapt)
    assert adapt.history == [] and model.detector_timesteps == 0
    env.unwrapped.add_obstacle((13, 10))
    model.learn(2_000, callback=adapt, reset_num_timesteps=False)
    assert model.num_timesteps == 2_500
    (record,) = adapt.history
    assert 500 < record["timestep"] <= 600
    check_bookkeeping(model)
    assert greedy_steps(model.q_table, after(MAZE, PAPER_DRIFT)) == 43
    assert json.loads((tmp_path / "h.json").read_text()) == adapt.history


def test_detector_env_can_be_given_as_env_or_factory() -> None:
    made = []

    def factory() -> gym.Env:
        made.append(drifted_env(MAZE))
        return made[-1]

    for detector_env in (factory, drifted_env(MAZE)):
        model = pretrained_model(drifting(MAZE, PAPER_DRIFT), MAZE)
        adapt = IncrementalAdapt.paper(detector_env=detector_env)
        model.learn(300, callback=adapt)
        assert len(adapt.history) == 1
        assert greedy_steps(model.q_table, after(MAZE, PAPER_DRIFT)) == 43
    assert len(made) == 1


# ---------------------------------------------------------------- invalid parameters
@pytest.mark.parametrize("make, match", [
    (lambda: Uniform(rho=0.0), r"rho=0.0 is outside the allowed range \(0.0, 1.0\]"),
    (lambda: Uniform(rho=1.5), r"rho=1.5 is outside"),
    (lambda: Uniform(rho=float("nan")), r"rho=nan"),
    (lambda: Neighbourhood(m=-1), r"m=-1 must be an integer >= 0"),
    (lambda: Neighbourhood(m=2.5), r"m=2.5 must be an integer"),
    (lambda: Neighbourhood(m=True), r"m=True must be an integer"),
    (lambda: Neighbourhood(theta=0.0), r"theta=0.0 is outside the allowed range \(0.0, inf\)"),
    (lambda: Neighbourhood(theta=-1.0), r"theta=-1.0"),
    (lambda: Neighbourhood(max_sweeps=0), r"max_sweeps=0 must be an integer >= 1"),
    (lambda: Uniform(max_steps=0), r"max_steps=0 must be an integer >= 1"),
    (lambda: Uniform(max_steps=1.5), r"max_steps=1.5"),
    (lambda: Uniform(episode_steps=0), r"episode_steps=0 must be an integer >= 1"),
    (lambda: Uniform(episode_steps=2.5), r"episode_steps=2.5 must be an integer >= 1"),
    (lambda: ExactTest(reward_tolerance=-0.1), r"reward_tolerance=-0.1 is outside the allowed range \[0.0, inf\)"),
])
def test_invalid_parameters_are_rejected_at_construction(make, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make()


@pytest.mark.parametrize("old, new", [
    ({"rho": 0.9}, r"rho=0.9: detector=Uniform\(rho=...\)"),
    ({"m": 30}, r"m=30: update=Neighbourhood\(m=...\)"),
    ({"change_test": "statistical"}, r"change_test='statistical': test=ExactTest\(\) / ChangeTest\(\)"),
    ({"check_every": 500}, r"check_every=500: check=Periodic\(every=...\)"),
])
def test_the_former_keywords_name_the_object_that_takes_them_now(old: dict, new: str) -> None:
    with pytest.raises(TypeError, match=new):
        IncrementalAdapt(**old)


def test_invalid_detector_env_and_model_type() -> None:
    with pytest.raises(TypeError, match="detector_env='Maze' must be a gymnasium.Env, a callable"):
        IncrementalAdapt(detector_env="Maze")
    ppo = PPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16, device="cpu")
    with pytest.raises(TypeError, match="IncrementalAdapt works with a TabularQ model, got PPO"):
        ppo.learn(16, callback=IncrementalAdapt.paper())
