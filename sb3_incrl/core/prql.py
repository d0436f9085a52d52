"""PRQ-learning: Q-learning of a new task that reuses an old policy, compiled (the transfer baseline).

Follows Fernandez, Garcia & Veloso, "Probabilistic Policy Reuse for inter-task transfer learning",
Robotics and Autonomous Systems 58(7), 2010 (Table 4, PRQ-Learning; pi-reuse from Fernandez &
Veloso, AAMAS 2006), as the journal version of the paper runs it (Wang et al. 2019, whose code
starts psi at 1.0 and decays it by nu = 0.99 per episode):

- at the start of each episode the agent picks the old policy or the new one, with probability
  ``exp(tau W_j) / sum_p exp(tau W_p)`` over their average gains ``W`` (the discounted return of
  the episodes each was picked for); ``tau`` starts at 0 and rises by ``delta_tau`` per episode;
- an episode of the new policy is epsilon-greedy (or softmax) on the new Q;
- an episode of the old policy is pi-reuse: each step follows the old greedy policy with
  probability psi, else the new policy's exploration; psi decays by ``upsilon`` per step within
  the episode (pi-reuse) and its value at the episode start by ``nu`` per episode (Wang et al.);
- every step, whichever policy chose it, is one Q-learning update of the new Q (``q_update``).

The state lives in one :class:`Reuse` tuple of arrays, with a slot per environment for the
episode in progress, so that ``sb3_incrl.planners.PRQL`` (one VecEnv step at a time) and the
batch engine (:func:`prql_episode`) run the same functions in the same order.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba as nb
import numpy as np

from sb3_incrl.core.model import ModelArrays
from sb3_incrl.core.qlearning import greedy_action, select_action, table_step
from sb3_incrl.core.rng import random_uniform
from sb3_incrl.core.table import TransitionTable

#: indices of ``Reuse.gains`` / ``Reuse.uses``: the old (reused) policy, the new one
OLD, NEW = 0, 1
#: indices of ``Reuse.schedule``: psi at the next episode's start, the softmax's tau
PSI_START, TAU = 0, 1


class Reuse(NamedTuple):
    """PRQ-learning's parameters and state.

    ``q_old`` is the old task's Q (its greedy policy is reused); ``nu`` / ``upsilon`` / ``delta_tau``
    as in the module docstring. ``gains[j]`` / ``uses[j]`` the average gain W of policy j and how many
    episodes it was picked for; ``schedule`` [psi at the next start, tau]. Per environment:
    ``reusing`` (the episode follows pi-reuse), ``psi`` now, the ``gain`` so far and its ``discount``,
    ``starting`` (the next step begins an episode).
    """

    q_old: np.ndarray
    nu: float
    upsilon: float
    delta_tau: float
    gains: np.ndarray
    uses: np.ndarray
    schedule: np.ndarray
    reusing: np.ndarray
    psi: np.ndarray
    gain: np.ndarray
    discount: np.ndarray
    starting: np.ndarray


def new_reuse(
    q_old: np.ndarray,
    n_envs: int = 1,
    psi: float = 1.0,
    nu: float = 0.99,
    upsilon: float = 0.95,
    tau: float = 0.0,
    delta_tau: float = 0.05,
) -> Reuse:
    """A fresh PRQ-learning state: no episode yet, both gains 0."""
    return Reuse(
        q_old=np.ascontiguousarray(q_old, dtype=np.float64),
        nu=float(nu),
        upsilon=float(upsilon),
        delta_tau=float(delta_tau),
        gains=np.zeros(2),
        uses=np.zeros(2, np.int64),
        schedule=np.array([float(psi), float(tau)]),
        reusing=np.zeros(n_envs, np.bool_),
        psi=np.zeros(n_envs),
        gain=np.zeros(n_envs),
        discount=np.ones(n_envs),
        starting=np.ones(n_envs, np.bool_),
    )


@nb.njit(cache=True)
def choose_policy(reuse: Reuse, rng: np.ndarray) -> bool:
    """Softmax over the gains with temperature tau: True picks the old policy (pi-reuse)."""
    tau = reuse.schedule[TAU]
    top = max(reuse.gains[OLD], reuse.gains[NEW])
    old = math.exp(tau * (reuse.gains[OLD] - top))
    new = math.exp(tau * (reuse.gains[NEW] - top))
    return random_uniform(rng) * (old + new) < old


@nb.njit(cache=True)
def start_episode(reuse: Reuse, i: int, rng: np.ndarray) -> None:
    """Environment ``i`` begins an episode: pick the policy, reset psi and the gain."""
    reuse.reusing[i] = choose_policy(reuse, rng)
    reuse.psi[i] = reuse.schedule[PSI_START]
    reuse.gain[i] = 0.0
    reuse.discount[i] = 1.0
    reuse.starting[i] = False


@nb.njit(cache=True)
def reuse_action(q: np.ndarray, reuse: Reuse, i: int, s: int, exploration: int, param: float, rng: np.ndarray) -> int:
    """The step's action: in a pi-reuse episode the old greedy one with probability psi (then psi *= upsilon),
    else the new policy's exploration on the new Q."""
    if reuse.reusing[i]:
        follow_old = random_uniform(rng) < reuse.psi[i]
        reuse.psi[i] *= reuse.upsilon
        if follow_old:
            return greedy_action(reuse.q_old[s], rng)
    return select_action(q, s, exploration, param, rng)


@nb.njit(cache=True)
def note_reward(reuse: Reuse, i: int, r: float, gamma: float) -> None:
    """Add the step's discounted reward to the episode's gain."""
    reuse.gain[i] += reuse.discount[i] * r
    reuse.discount[i] *= gamma


@nb.njit(cache=True)
def end_episode(reuse: Reuse, i: int) -> None:
    """Environment ``i`` ended an episode: average its gain into the picked policy's W, advance psi and tau."""
    j = OLD if reuse.reusing[i] else NEW
    reuse.gains[j] = (reuse.gains[j] * reuse.uses[j] + reuse.gain[i]) / (reuse.uses[j] + 1)
    reuse.uses[j] += 1
    reuse.schedule[PSI_START] *= reuse.nu
    reuse.schedule[TAU] += reuse.delta_tau
    reuse.starting[i] = True


@nb.njit(cache=True)
def reuse_actions(
    q, q_old, nu, upsilon, delta_tau, gains, uses, schedule, reusing, psi, gain, discount, starting, obs, exploration,
    param, rng,
):  # fmt: skip
    """``reuse_action`` for each environment of a VecEnv step, starting the episodes that begin. The reuse state
    comes field by field (``*reuse``): numba types a named tuple in Python at every call (about 2 us for this one),
    and this runs at every step."""
    reuse = Reuse(q_old, nu, upsilon, delta_tau, gains, uses, schedule, reusing, psi, gain, discount, starting)
    actions = np.empty(obs.shape[0], np.int64)
    for i in range(obs.shape[0]):
        if reuse.starting[i]:
            start_episode(reuse, i, rng)
        actions[i] = reuse_action(q, reuse, i, obs[i], exploration, param, rng)
    return actions


@nb.njit(cache=True)
def reuse_after_step(
    q_old, nu, upsilon, delta_tau, gains, uses, schedule, reusing, psi, gain, discount, starting, rewards, dones, gamma
):  # fmt: skip
    """After a VecEnv step: each environment's gain, and the end of the episodes that ended (the reuse state field
    by field, as :func:`reuse_actions` takes it)."""
    reuse = Reuse(q_old, nu, upsilon, delta_tau, gains, uses, schedule, reusing, psi, gain, discount, starting)
    for i in range(rewards.shape[0]):
        note_reward(reuse, i, rewards[i], gamma)
        if dones[i]:
            end_episode(reuse, i)


@nb.njit(cache=True)
def prql_episode(
    q: np.ndarray,
    model: ModelArrays,
    table: TransitionTable,
    exploration: int,
    param: float,
    alpha: float,
    gamma: float,
    max_episode_steps: int,
    rng: np.ndarray,
    reuse: Reuse,
) -> int:
    """One PRQ-learning episode over ``table`` (environment slot 0); returns its steps.

    The step is ``TabularQ``'s (``table_step``: record, ``q_update``) with ``reuse_action`` choosing.
    """
    start_episode(reuse, 0, rng)
    s = table.start
    steps = max_episode_steps
    for t in range(max_episode_steps):
        a = reuse_action(q, reuse, 0, s, exploration, param, rng)
        s_next, r, done = table_step(q, model, table, s, a, alpha, gamma)
        note_reward(reuse, 0, r, gamma)
        s = s_next
        if done:
            steps = t + 1
            break
    end_episode(reuse, 0)
    return steps
