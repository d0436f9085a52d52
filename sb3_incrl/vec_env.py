"""``TabularVecEnv``: SB3's ``DummyVecEnv`` without the per-step deep copies.

``DummyVecEnv`` deep-copies its observation buffer and its info dicts on every step so that
an environment mutating its own arrays cannot change what the algorithm already holds. With
Discrete observations (one integer per env) that costs more than the whole tabular update
(docs/design.md).
Here the observation buffer is copied as an array and each info dict shallowly (so a key
added later by a wrapper does not leak into an earlier step's dict); nested values are shared,
which is safe for envs that build a new info dict per step, as gymnasium's envs and ours do.
An observation that is not an integer (a float 1.7 would become state 1 in the int64
buffer) is refused. Everything else (auto-reset, ``terminal_observation``, ``TimeLimit.truncated``, seeding,
``env_method``/``get_attr``) is ``DummyVecEnv``'s own code.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs

from sb3_incrl.validation import check_integer_observation


class _ShallowCopiedInfos(list):
    """The info buffer: ``DummyVecEnv.step_wait`` deep-copies it; this makes that a shallow copy.

    The copy is of this class too, so that a deep copy of the whole env (``copy.deepcopy(model)``)
    keeps the shallow copies per step (a plain list there made every later step deep-copy its infos).
    """

    def __deepcopy__(self, memo: dict) -> _ShallowCopiedInfos:
        return _ShallowCopiedInfos(dict(info) for info in self)


class TabularVecEnv(DummyVecEnv):
    """A ``DummyVecEnv`` for Discrete observation spaces (the only kind ``TabularQ`` takes).

    Use it with SB3's helper: ``make_vec_env(env_id, n_envs=4, vec_env_cls=TabularVecEnv)``.
    ``TabularQ`` uses it itself when given an env id or a single gymnasium env.
    """

    def __init__(self, env_fns: list[Callable[[], gym.Env]]) -> None:
        super().__init__(env_fns)
        if not isinstance(self.observation_space, spaces.Discrete):
            raise ValueError(
                f"TabularVecEnv needs a Discrete observation space, got {self.observation_space}; "
                "use SB3's DummyVecEnv for other spaces"
            )
        self.buf_infos = _ShallowCopiedInfos(self.buf_infos)

    def _save_obs(self, env_idx: int, obs: VecEnvObs) -> None:
        # The int64 buffer would silently turn an observation 1.7 into state 1: refuse it here.
        if type(obs) is not int:
            check_integer_observation(obs)
        self.buf_obs[None][env_idx] = obs  # type: ignore[index]  # DummyVecEnv keys a non-Dict space's buffer by None

    def _obs_from_buf(self) -> VecEnvObs:
        return self.buf_obs[None].copy()  # type: ignore[index]  # as above
