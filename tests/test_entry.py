"""A per-step kernel called through its compiled entry point (no numba dispatch) gives what numba's dispatch gives,
for every step a VecEnv may return: rewards of another dtype, strided views; and what it cannot take goes back to
numba's dispatch, which types or refuses it."""

from __future__ import annotations

import gymnasium as gym
import numba
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper

import sb3_incrl.envs  # noqa: F401  (registers Maze-v0)
from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.core.entry import StepKernel, entry_point
from sb3_incrl.core.model import ModelArrays
from sb3_incrl.core.step_test import NOTED, judge_and_learn


def _learned() -> TabularQ:
    return TabularQ("TabularPolicy", gym.make("sb3_incrl/Maze-v0"), gamma=0.95, seed=0).learn(3_000)


def _judge_args(model: TabularQ, record: ModelArrays, step: tuple[np.ndarray, ...], note: bool = False) -> tuple:
    """A judgement of ``step`` that learns it (alpha 0.5), with ``note`` after noting its pairs in a raised copy of
    Q (the walls' raised values ask for a plan: then it is not learned)."""
    q = model.q_table.copy()
    behaviour, last = (q + 1.0, np.zeros(q.shape, np.int64)) if note else (np.zeros((0, 0)), np.zeros((0, 0), np.int64))
    noted = np.full(len(step[0]) * q.shape[1] + 1, -7, np.int64)
    edges = np.full(len(step[0]), -1, np.int64)
    return (*record, *step, 1e-9, edges, behaviour, last, 3_000, 0.95, noted, q, 0.5)


def _copied(record: ModelArrays) -> ModelArrays:
    return ModelArrays(*(x.copy() for x in record))


def _maze_step(model: TabularQ, n: int) -> tuple[np.ndarray, ...]:
    """``n`` steps the record holds (each pair's first successor), so that the judgement learns them."""
    arrays = model.env_model.arrays
    states, actions = np.nonzero(arrays.count)
    states, actions = states[:n].astype(np.int64), actions[:n].astype(np.int64)
    rewards = (arrays.reward_sum[states, actions] / arrays.count[states, actions]).astype(np.float32)
    return states, actions, rewards, arrays.successor[states, actions, 0].copy(), np.zeros(n, np.bool_)


@pytest.mark.parametrize("note", [False, True])
def test_a_step_of_another_dtype_or_layout_gives_what_numba_dispatch_gives(note: bool) -> None:
    model = _learned()
    step = _maze_step(model, 4)
    expected_record = _copied(model.env_model.arrays)
    expected_args = _judge_args(model, expected_record, step, note)
    expected = judge_and_learn(*expected_args)
    assert (expected[0], expected[1] > 0) == ((NOTED, False) if note else (0, True))  # noted, or quiet and learned

    strided = tuple(np.repeat(x, 2)[::2] for x in step)  # views with a stride of two elements
    as_float64 = (*step[:2], step[2].astype(np.float64), *step[3:])
    kernel = StepKernel(judge_and_learn, at=6)
    record = _copied(model.env_model.arrays)  # one record: the entry point is kept while it is the same
    for variant, dtype in ((step, np.float32), (strided, np.float32), (as_float64, np.float64), (step, np.float32)):
        for ours, before in zip(record, model.env_model.arrays):
            ours[...] = before  # as it was before the judgement learned the last variant
        args = _judge_args(model, record, variant, note)
        assert kernel.run(record, args) == expected
        assert kernel.reward_dtype == dtype  # resolved again for the new dtype
        for ours, theirs in zip((*record, args[13], args[14], args[17], args[18]),
                                (*expected_record, *expected_args[13:15], *expected_args[17:19])):  # fmt: skip
            np.testing.assert_array_equal(ours, theirs)


def test_a_step_that_is_not_one_dimensional_goes_to_numba_dispatch() -> None:
    model = _learned()
    step = _maze_step(model, 2)
    record = _copied(model.env_model.arrays)
    kernel = StepKernel(judge_and_learn, at=6)
    kernel.run(record, _judge_args(model, record, step))  # resolved for this record and step
    flat = (*step[:4], step[4].reshape(2, 1))  # terminals of shape (n, 1): the entry point would misread them
    with pytest.raises(numba.core.errors.TypingError):
        kernel.run(record, _judge_args(model, record, flat))
    assert kernel.reward_dtype == np.float32  # the entry point it had is kept


def test_entry_point_refuses_a_float_where_the_kernel_takes_an_int() -> None:
    model = _learned()
    record = model.env_model.arrays
    args = list(_judge_args(model, record, _maze_step(model, 1)))
    args[15] = 1.5  # now: a learner step
    with pytest.raises(TypeError, match="argument now is float"):
        entry_point(judge_and_learn, args)
    with pytest.raises(TypeError, match="takes 20 arguments, not 19"):
        entry_point(judge_and_learn, args[:-1])


class _Rewards(VecEnvWrapper):
    """A user's VecEnv wrapper whose rewards come as float64 at every other step, and at the others as a strided
    view of float32: what each step's kernel is called with changes under it."""

    def __init__(self, venv) -> None:
        super().__init__(venv)
        self.steps = 0

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self.steps += 1
        rewards = rewards.astype(np.float64) if self.steps % 2 else np.repeat(rewards, 2)[::2]
        return obs, rewards, dones, infos


def test_learning_on_rewards_whose_dtype_and_layout_change_is_learning_on_sb3s_rewards() -> None:
    def run(wrap: bool) -> tuple[TabularQ, IncrementalAdapt]:
        env = DummyVecEnv([lambda: gym.make("sb3_incrl/Maze-v0")])
        model = TabularQ("TabularPolicy", _Rewards(env) if wrap else env, gamma=0.95, seed=3)
        callback = IncrementalAdapt()
        return model.learn(2_000, callback=callback), callback

    (ours, our_callback), (theirs, their_callback) = run(True), run(False)
    np.testing.assert_array_equal(ours.q_table, theirs.q_table)  # Maze-v0's rewards are exact in float32
    for x, y in zip(ours.env_model.arrays, theirs.env_model.arrays):
        np.testing.assert_array_equal(x, y)
    assert our_callback.planning_backups == their_callback.planning_backups > 0


def test_rewards_that_are_not_one_dimensional_go_to_numba_dispatch() -> None:
    model = _learned()
    step = _maze_step(model, 2)
    record = _copied(model.env_model.arrays)
    kernel = StepKernel(judge_and_learn, at=6)
    kernel.run(record, _judge_args(model, record, step))
    rewards = (*step[:2], step[2].reshape(2, 1), *step[3:])  # same dtype, one more dimension
    with pytest.raises(numba.core.errors.TypingError):
        kernel.run(record, _judge_args(model, record, rewards))
