"""The package's learners as agents inside NS-Gym's own evaluation (``ns_gym.evaluate.run_experiment``).

NS-Gym (``scope-lab-vu/ns_gym``, ``pip install 'sb3-incrl[nsgym]'``) runs an agent episode by episode in
``ns_gym.evaluate.run_episode``: it resets a fresh env from ``make_env(config)``, strips the observation
dict to its ``"state"``, hands it through ``ns_gym.utils.neural_network_checker`` (which needs an array or
a tensor: an integer state fails there), calls ``agent.act(obs)``, keeps the action only if it is an
array or a tensor (``action_type_checker``: any other type becomes ``None``), steps the env and sums the
rewards. Two pieces make an SB3 learner an agent there without changing NS-Gym:

- :class:`NSGymTabular` wraps each env ``make_env`` builds: the state goes out as a one-element array,
  the action comes in as an array and reaches NS-Gym's env as an ``int``, and every transition is
  handed to the agent (with NS-Gym's change flag as ``info["drift"]`` when it notifies changes);
- :class:`LearnerAgent` is the agent: its SB3 model (and callback) runs ``model.learn`` in a thread on a
  relay env whose ``step`` returns the transitions of NS-Gym's loop, so the learner chooses every action
  NS-Gym takes and learns from every step, through ``model.learn`` with its callbacks (``IncrementalAdapt``
  included: a notified change is its ``notice_key="drift"``). Its detector explores a fresh NS-Gym world
  with the current slip frozen (:func:`frozen_world`); those steps are counted, as all detector steps are.

:class:`PlannerAgent` runs NS-Gym's own MCTS the way its examples do: at every step it plans in
``env.get_planning_env()``, a copy of the world NS-Gym hands the agent (with change notification, the
world as it is now; without, as it was at the start). That copy is an oracle a learner does not have.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import queue
import random
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

from sb3_incrl.jsonio import jsonable, write_json_atomic

#: the three tabular worlds: gymnasium id, NS-Gym wrapper, initial slip distribution, the slip after the change
WORLDS: dict[str, dict[str, Any]] = {
    "FrozenLake": {"id": "FrozenLake-v1", "wrapper": "NSFrozenLakeWrapper", "initial": [1.0, 0.0, 0.0]},
    "CliffWalking": {"id": "CliffWalking-v1", "wrapper": "NSCliffWalkingWrapper", "initial": [1.0, 0.0, 0.0, 0.0]},
    "Bridge": {"id": "ns_gym/Bridge-v0", "wrapper": "NSBridgeWrapper", "initial": [1.0, 0.0, 0.0]},
}


@dataclass(frozen=True)
class Schedule:
    """The slip schedule: NS-Gym's ``DiscreteScheduler({at})`` with ``DistributionDecrementUpdate(k)``
    (the intended move's probability drops by ``k`` at step ``at`` of every episode, the rest shared by the
    other outcomes), as in NS-Gym's tutorial."""

    at: int = 1
    k: float = 0.3


def make_world(
    world: str,
    schedule: Schedule | None,
    change_notification: bool,
    initial: list[float] | None = None,
    max_episode_steps: int = 100,
) -> gym.Env:
    """An NS-Gym world: its base env (non-slippery FrozenLake 4x4, CliffWalking, Bridge) in its NS-Gym wrapper,
    the slip ``initial`` (default: the world's deterministic one) changed by ``schedule`` (None: never)."""
    import ns_gym

    spec = WORLDS[world]
    kwargs: dict[str, Any] = {"max_episode_steps": max_episode_steps}
    if world == "FrozenLake":
        kwargs["is_slippery"] = False
    base = gym.make(spec["id"], **kwargs)
    if schedule is None:
        # a scheduler that never fires (a firing one makes the wrapper rebuild its whole P table at every step)
        update = ns_gym.update_functions.DistributionNoUpdate(ns_gym.schedulers.ContinuousScheduler(start=math.inf))
    else:
        update = ns_gym.update_functions.DistributionDecrementUpdate(
            ns_gym.schedulers.DiscreteScheduler({schedule.at}), k=schedule.k
        )
    wrapper = getattr(ns_gym.wrappers, spec["wrapper"])
    return wrapper(
        base,
        tunable_params={"P": update},
        change_notification=change_notification,
        delta_change_notification=change_notification,
        initial_prob_dist=list(spec["initial"] if initial is None else initial),
    )


def current_slip(env: gym.Env) -> list[float]:
    """The slip distribution an NS-Gym world has now."""
    world: Any = env  # an NS-Gym wrapper: its slip is an attribute gymnasium's Env does not declare
    if type(world).__name__ == "NSBridgeWrapper":
        return [float(p) for p in world.unwrapped.P]
    return [float(p) for p in world.transition_prob]


class IntegerWorld(gym.Wrapper):
    """An NS-Gym world as a plain gymnasium env: integer states, the scalar reward (for the learner's own use)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observation_space = env.unwrapped.observation_space
        self.action_space = env.unwrapped.action_space

    def reset(self, **kwargs: Any) -> tuple[int, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        return int(obs["state"]), info

    def step(self, action: Any) -> tuple[int, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(int(action))
        return int(obs["state"]), float(getattr(reward, "reward", reward)), terminated, truncated, info


def frozen_world(world: str, slip: list[float]) -> gym.Env:
    """A fresh world with the slip ``slip`` that never changes (what a detector explores: the world as it is now)."""
    return IntegerWorld(make_world(world, None, False, initial=slip))


class _Stop(Exception):
    """Raised in the learner's thread to end its ``model.learn``."""


class _Relay(gym.Env):
    """The env the learner's ``model.learn`` steps, in its own thread: ``step`` sends the chosen action to
    NS-Gym's loop and returns the transition that loop's env then made; ``reset`` waits for its next episode."""

    def __init__(self, observation_space: gym.Space, action_space: gym.Space, agent: LearnerAgent) -> None:
        self.observation_space = observation_space
        self.action_space = action_space
        self.agent = agent
        self._last = 0
        self._stopping = False

    def _receive(self) -> tuple[Any, ...]:
        return self.agent.inbox.get()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        message = self._receive()
        if message[0] == "stop":
            # the evaluation is over: this reset only lets model.learn finish the step that ended the last
            # episode (record and learn it); its next step ends learn
            self._stopping = True
            return self._last, {}
        self._last = message[1]
        return message[1], dict(message[2])

    def step(self, action: Any) -> tuple[int, float, bool, bool, dict[str, Any]]:
        if self._stopping:
            raise _Stop
        self.agent.outbox.put((self._last, int(action)))
        message = self._receive()
        if message[0] == "stop":
            raise _Stop
        if message[0] == "reset":  # NS-Gym's loop cut an episode the env had not ended: no true last step
            raise RuntimeError(
                "NS-Gym's run_episode ended an episode before its env did (config max_steps below the env's "
                "step limit): the learner has no last transition to learn; raise config['max_steps']"
            )
        _, state, reward, terminated, truncated, info = message
        self._last = state
        return state, reward, terminated, truncated, info


@dataclass
class LearnerAgent:
    """An SB3 learner (and callback) as an NS-Gym agent: ``act(obs)`` returns the action ``model.learn``
    chose for that state, as a one-element array (the only kind ``run_episode`` keeps)."""

    model: BaseAlgorithm
    callback: BaseCallback | None = None
    timeout: float = 600.0
    inbox: queue.Queue = field(default_factory=queue.Queue)
    outbox: queue.Queue = field(default_factory=queue.Queue)
    env: gym.Env | None = None
    steps: int = 0
    _thread: threading.Thread | None = None
    _error: BaseException | None = None

    def attach(self, env: gym.Env) -> None:
        """The env NS-Gym's next episode runs in (:class:`NSGymTabular` calls it)."""
        self.env = env

    def _start(self) -> None:
        assert self.env is not None
        space = self.env.unwrapped
        self.model.set_env(_Relay(space.observation_space, space.action_space, self))
        self.model._last_obs = None  # noqa: SLF001  (SB3's own trigger for a reset in learn)

        def learn() -> None:
            try:
                self.model.learn(10**12, callback=self.callback, reset_num_timesteps=False)
            except _Stop:
                pass
            except BaseException as err:  # handed to NS-Gym's loop by act()
                self._error = err
                self.outbox.put(None)

        self._thread = threading.Thread(target=learn, name="sb3-incrl learner", daemon=True)
        self._thread.start()

    def observe_reset(self, state: int, info: dict[str, Any]) -> None:
        if self._thread is None:
            self._start()
        self.inbox.put(("reset", state, info))

    def observe_step(self, state: int, reward: float, terminated: bool, truncated: bool, info: dict[str, Any]) -> None:
        self.steps += 1
        self.inbox.put(("step", state, reward, terminated, truncated, info))

    def act(self, obs: Any, *args: Any, **kwargs: Any) -> np.ndarray:
        """The learner's action for ``obs`` (NS-Gym's array or tensor of the state the learner is in)."""
        try:
            chosen = self.outbox.get(timeout=self.timeout)
        except queue.Empty:
            raise RuntimeError(f"the learner chose no action in {self.timeout} s") from None
        if chosen is None:
            raise RuntimeError(f"the learner's model.learn failed: {self._error!r}") from self._error
        state, action = chosen
        seen = int(np.asarray(obs).reshape(-1)[0])
        if seen != state:
            raise RuntimeError(f"NS-Gym asks for an action in state {seen}, the learner is in state {state}")
        return np.array([action], dtype=np.int64)

    def close(self) -> None:
        """End the learner's ``model.learn`` (its thread)."""
        if self._thread is not None:
            self.inbox.put(("stop",))
            self._thread.join(timeout=60)
            self._thread = None


class NSGymTabular(gym.Wrapper):
    """What NS-Gym's ``run_episode`` steps: an NS-Gym world whose state goes out as a one-element array and
    whose action comes in as an array, each transition handed to ``agent`` (if it learns).

    With ``notify`` (the world's change notification on), a step whose ``env_change`` flag is set carries
    ``info["drift"] = True`` to the learner (``IncrementalAdapt(notice_key="drift")``).
    """

    def __init__(self, env: gym.Env, agent: Any, notify: bool) -> None:
        super().__init__(env)
        self.agent = agent
        self.notify = notify
        if hasattr(agent, "attach"):
            agent.attach(env)

    @staticmethod
    def _array(obs: dict[str, Any]) -> dict[str, Any]:
        return {**obs, "state": np.array([int(obs["state"])], dtype=np.int64)}

    def reset(self, **kwargs: Any) -> tuple[dict[str, Any], dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        if hasattr(self.agent, "observe_reset"):
            self.agent.observe_reset(int(obs["state"]), {})
        return self._array(obs), info

    def step(self, action: Any) -> tuple[dict[str, Any], Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(int(np.asarray(action).reshape(-1)[0]))
        if hasattr(self.agent, "observe_step"):
            changed = self.notify and any(bool(v) for v in obs["env_change"].values())
            learner_info = {"drift": True} if changed else {}
            value = float(getattr(reward, "reward", reward))
            self.agent.observe_step(int(obs["state"]), value, bool(terminated), bool(truncated), learner_info)
        return self._array(obs), reward, terminated, truncated, info


@dataclass
class PlannerAgent:
    """NS-Gym's MCTS as its examples run it: a new search at every step in ``env.get_planning_env()``
    (an oracle copy of the world), the action as a one-element array."""

    depth: int = 50
    simulations: int = 100
    c: float = 1.44
    gamma: float = 0.99
    env: gym.Env | None = None

    def attach(self, env: gym.Env) -> None:
        self.env = env

    def act(self, obs: Any, *args: Any, **kwargs: Any) -> np.ndarray:
        from ns_gym.benchmark_algorithms import MCTS

        assert self.env is not None
        state = int(np.asarray(obs).reshape(-1)[0])
        world: Any = self.env  # an NS-Gym wrapper (its get_planning_env)
        planner = MCTS(world.get_planning_env(), state, self.depth, self.simulations, self.c, self.gamma)
        action, _ = planner.search()
        return np.array([int(action)], dtype=np.int64)


@dataclass
class RandomAgent:
    """Uniform actions (a floor for the table)."""

    n_actions: int
    rng: np.random.Generator

    def act(self, obs: Any, *args: Any, **kwargs: Any) -> np.ndarray:
        return np.array([int(self.rng.integers(self.n_actions))], dtype=np.int64)


def evaluate(
    agent: Any,
    world: str,
    schedule: Schedule,
    notify: bool,
    episodes: int,
    seed: int,
    folder: Path,
    name: str,
    max_steps: int = 1000,
) -> list[float]:
    """``ns_gym.evaluate.run_experiment`` of ``agent`` for ``episodes`` episodes of ``world`` (one process,
    so a learner carries what it learned from one episode to the next); the total reward of each episode,
    read back from the CSV NS-Gym writes."""
    import ns_gym.evaluate

    config = {
        "num_exp": episodes,
        "results_dir": str(folder),
        "experiment_name": name,
        "logs_dir": str(folder / "logs"),
        "device": "cpu",
        "max_steps": max_steps,
    }

    def make_env(config: dict[str, Any]) -> gym.Env:
        return NSGymTabular(make_world(world, schedule, notify), agent, notify)

    random.seed(seed)  # run_experiment draws the episodes' seeds from Python's generator
    ns_gym.evaluate.run_experiment(config, make_env, agent, multiprocess=False)
    with open(folder / f"{name}.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    if len(rows) != episodes:
        raise RuntimeError(f"NS-Gym's run_experiment wrote {len(rows)} of {episodes} episodes for {name}")
    return [float(r["total_reward"]) for r in rows]


#: the learners' settings (every method alike): alpha 0.1, gamma 0.99 (MCTS's), a constant epsilon 0.1
HYPERPARAMETERS: dict[str, Any] = {
    "learning_rate": 0.1,
    "gamma": 0.99,
    "exploration_fraction": 0.0,
    "exploration_initial_eps": 0.1,
    "exploration_final_eps": 0.1,
}


def _learner(name: str, env: gym.Env, seed: int, detector_world: Callable[[], gym.Env], notify: bool):
    """The model and callback of the method ``name`` (a key of :data:`LEARNERS`)."""
    from sb3_incrl.algorithm import TabularQ
    from sb3_incrl.callbacks import IncrementalAdapt
    from sb3_incrl.experiments.baselines import DEFAULTS as BASELINES
    from sb3_incrl.planners import DynaQ, DynaQPlus, PrioritizedSweepingQ

    planning = {"planning_steps": BASELINES.planning_steps}
    classes: dict[str, tuple[type[TabularQ], dict[str, Any]]] = {
        "tabular-q": (TabularQ, {}),
        "dyna-q": (DynaQ, planning),
        "dyna-q+": (DynaQPlus, {"kappa": BASELINES.kappa, **planning}),
        "prioritized-sweeping": (PrioritizedSweepingQ, {"theta": BASELINES.theta, **planning}),
        "incremental": (TabularQ, {}),
        "incremental-paper": (TabularQ, {}),
    }
    cls, options = classes[name]
    model = cls("TabularPolicy", env, seed=seed, **HYPERPARAMETERS, **options)
    callback: BaseCallback | None = None
    notice = "drift" if notify else None
    if name == "incremental":
        callback = IncrementalAdapt(detector_env=detector_world, notice_key=notice)
    elif name == "incremental-paper":
        callback = IncrementalAdapt.paper(detector_env=detector_world, notice_key=notice)
    return model, callback


#: the package's methods (label) as NS-Gym agents
LEARNERS: dict[str, str] = {
    "tabular-q": "TabularQ",
    "dyna-q": "DynaQ",
    "dyna-q+": "DynaQPlus",
    "prioritized-sweeping": "PrioritizedSweepingQ",
    "incremental": "TabularQ + IncrementalAdapt()",
    "incremental-paper": "TabularQ + IncrementalAdapt.paper()",
}
#: NS-Gym's agents that run here without training (label; whether it plans in NS-Gym's planning env)
BASELINES_RUN: dict[str, tuple[str, bool]] = {
    "mcts": ("NS-Gym MCTS (d 50, m 100, c 1.44)", True),
    "random": ("uniform random actions", False),
}

#: every method of the table, in its order
ALL_METHODS = [*LEARNERS, "random", "mcts"]


@dataclass(frozen=True)
class Settings:
    """One NS-Gym evaluation: pre-training steps in the unchanged world, NS-Gym episodes per cell."""

    schedule: Schedule = Schedule()
    pretrain_steps: int = 20_000
    episodes: int = 100
    planner_episodes: int = 5
    seed: int = 0


def listens(method: str) -> bool:
    """Whether ``method`` reads NS-Gym's change notification (IncrementalAdapt's notice; MCTS's planning env,
    which notification updates). For the others a notified cell is the same episodes as the unnotified one."""
    return method.startswith("incremental") or method == "mcts"


def run_cell(world: str, notify: bool, method: str, settings: Settings) -> dict[str, Any]:
    """One row's cell: ``method`` in ``world`` (change notification ``notify``) through NS-Gym's run_experiment."""
    started, cpu = time.perf_counter(), time.process_time()
    detector_steps = 0
    with tempfile.TemporaryDirectory() as folder:
        name = f"{world}_{method}_{'notified' if notify else 'unnotified'}"
        if method in LEARNERS:
            holder: dict[str, LearnerAgent] = {}

            def detector_world() -> gym.Env:  # the world as it is now (its slip frozen)
                env = holder["agent"].env if "agent" in holder else None
                return frozen_world(world, current_slip(env) if env is not None else WORLDS[world]["initial"])

            pretrain = IntegerWorld(make_world(world, None, False))
            model, callback = _learner(method, pretrain, settings.seed, detector_world, notify)
            model.learn(settings.pretrain_steps, callback=callback)
            agent = LearnerAgent(model, callback)
            holder["agent"] = agent
            before = int(getattr(model, "detector_timesteps", 0))
            try:
                returns = evaluate(
                    agent, world, settings.schedule, notify, settings.episodes, settings.seed, Path(folder), name
                )
            finally:
                agent.close()
            detector_steps = int(getattr(model, "detector_timesteps", 0)) - before
            steps = agent.steps
        else:
            episodes = settings.planner_episodes if method == "mcts" else settings.episodes
            if method == "mcts":
                baseline: Any = PlannerAgent()
            else:
                baseline = RandomAgent(4, np.random.default_rng(settings.seed))
            returns = evaluate(baseline, world, settings.schedule, notify, episodes, settings.seed, Path(folder), name)
            steps = 0
    return {
        "world": world,
        "notify": notify,
        "method": method,
        "returns": returns,
        "episodes": len(returns),
        "steps": steps,
        "detector_steps": detector_steps,
        "seconds": time.perf_counter() - started,
        "cpu_seconds": time.process_time() - cpu,
    }


def _cell(returns: list[float]) -> str:
    values = np.asarray(returns, dtype=np.float64)
    se = values.std(ddof=1) / np.sqrt(values.size) if values.size > 1 else 0.0
    return f"{values.mean():.3f} ± {se:.3f}"


def table_rows(report: dict[str, Any]) -> list[list[str]]:
    """Header and rows: each method's mean total reward per episode ± s.e. (NS-Gym's own statistic) per world,
    without and with change notification; whether it plans in NS-Gym's planning env (an oracle); episodes."""
    cells = {(c["world"], c["notify"], c["method"]): c for c in report["cells"]}
    worlds = report["worlds"]
    header = ["Agent", "Oracle planning env"]
    for world in worlds:
        header += [f"{world}, not notified", f"{world}, notified"]
    header += ["Episodes per cell", "Detector share of interaction"]
    rows = [header]
    labels = {**LEARNERS, **{k: v[0] for k, v in BASELINES_RUN.items()}}
    for method in report["methods"]:
        row = [labels[method], "yes" if BASELINES_RUN.get(method, ("", False))[1] else "no"]
        shares, counts = [], set()
        for world in worlds:
            for notify in (False, True):
                cell = cells.get((world, notify, method))
                row.append("-" if cell is None else _cell(cell["returns"]))
                if cell is not None:
                    counts.add(cell["episodes"])
                    if cell["steps"]:
                        shares.append(cell["detector_steps"] / (cell["detector_steps"] + cell["steps"]))
        row.append("/".join(str(c) for c in sorted(counts)))
        adapts = method.startswith("incremental")
        row.append(f"{100 * min(shares):.1f}-{100 * max(shares):.1f} %" if adapts and shares else "-")
        rows.append(row)
    return rows


def _report(key: dict[str, Any], methods: list[str], done: dict[tuple[str, bool, str], Any]) -> dict[str, Any]:
    """The results file's content; its methods are those run now and those whose cells an earlier call kept, in
    the table's order (a call with ``--methods`` measures its rows and keeps the others)."""
    present = set(methods) | {method for _, _, method in done}
    listed = [m for m in ALL_METHODS if m in present]
    return {**key, "worlds": list(WORLDS), "methods": listed, "cells": list(done.values())}


def run(args: argparse.Namespace) -> int:
    """``sb3-incrl reproduce nsgym``: every method and baseline on the three worlds, with and without
    change notification; ``<out>/nsgym/nsgym_eval.json`` (every episode's return) and ``<out>/nsgym_eval.csv``."""
    try:
        import ns_gym  # noqa: F401
    except ImportError:
        print("sb3-incrl reproduce nsgym: error: needs NS-Gym: pip install 'sb3-incrl[nsgym]'", file=sys.stderr)
        return 2
    settings = Settings(seed=args.seed)
    if args.runs is not None:
        settings = Settings(episodes=args.runs, planner_episodes=min(args.runs, 5), seed=args.seed)
    methods = args.methods.split(",") if getattr(args, "methods", None) else ALL_METHODS
    unknown = [m for m in methods if m not in LEARNERS and m not in BASELINES_RUN]
    if unknown:
        print(f"sb3-incrl reproduce nsgym: error: unknown methods {unknown}", file=sys.stderr)
        return 2
    out = args.out if args.out is not None else Path("results")
    raw = out / "nsgym" / "nsgym_eval.json"
    raw.parent.mkdir(parents=True, exist_ok=True)
    previous = json.loads(raw.read_text()) if raw.is_file() else {}
    key = {"settings": jsonable(asdict(settings))}
    kept = previous.get("cells", []) if previous.get("settings") == key["settings"] else []
    done = {(c["world"], c["notify"], c["method"]): c for c in kept}
    started = time.perf_counter()
    for method in methods:
        for world in WORLDS:
            for notify in (False, True):
                if (world, notify, method) in done:
                    continue
                if notify and not listens(method):  # the same episodes: nothing it runs reads the flag
                    cell = {**done[(world, False, method)], "notify": True, "same_as_not_notified": True}
                    done[(world, notify, method)] = cell
                    continue
                cell = run_cell(world, notify, method, settings)
                done[(world, notify, method)] = cell
                print(f"{method} {world} notify={notify}: {_cell(cell['returns'])} ({cell['seconds']:.0f} s)")
                write_json_atomic(raw, jsonable(_report(key, methods, done)))
    report = _report(key, methods, done)
    seconds = time.perf_counter() - started + (previous.get("seconds", 0.0) if kept else 0.0)
    write_json_atomic(raw, jsonable({**report, "seconds": seconds}))
    rows = table_rows(report)
    with open(out / "nsgym_eval.csv", "w", newline="") as handle:
        csv.writer(handle, lineterminator="\n").writerows(rows)
    for row in rows:
        print(" | ".join(row))
    return 0
