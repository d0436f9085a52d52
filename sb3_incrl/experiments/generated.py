"""``sb3-incrl benchmark --suite generated``: adaptation on generated worlds, through ``model.learn``.

Worlds come from :mod:`sb3_incrl.envs.generated` (families x drift kinds, from a seed). A cell is
(family, drift, pre-training level, exploration); per instance of a cell:

1. **pre-training** (once per world and exploration, shared by its drifts): ``TabularQ`` learns in
   the original world; if its greedy route (checked every ``check_every`` steps) is first optimal
   after T steps, the *well*-trained model is the one at the first optimal check after 2 T, the
   *under*-trained one the same seed stopped after 0.2 T. Both are saved as SB3 zips (``models/``).
2. **after the drift**: every method loads the same zip into the drifted world
   (``Class.load(zip, env)``, the planners as their own class) and learns with ``model.learn`` at a
   constant exploration until the greedy policy is optimal on the drifted world's exact tables
   (checked every ``check_every`` steps and after every adaptation) or the interaction (learning +
   detector steps) reaches ``budget``. A never-optimal run counts at the budget, and is counted.
3. **the limit**: the exact expected interaction until the learner's own pre-trained behaviour
   (its Q under the post-drift exploration) first takes a pair the drift changed: no agent that
   acts as it did before can know of the drift earlier, so a method that is optimal the moment it
   could first know scores 1. Computed on the exact chain (:mod:`~sb3_incrl.experiments.limits`'s
   behaviour policy and chain; episodes are i.i.d., so E[steps] = E[steps of an episode until the
   drift or its end] / P(the episode meets the drift)). Not computed for a slip change: every pair
   changes, the first step meets it. A limit beyond the budget (a softmax learner that almost never
   leaves its old route, for a route that opens off it) is *unreachable*: every run's interaction is
   at most the budget, so its ratio to such a limit is below 1 whatever the method did; a cell with
   an unreachable instance reports no limit and no ratios, its mean interaction instead.

Seed sets: :data:`SETS` names a TUNE set (seeds 0..., every family but :data:`HELD_OUT_FAMILIES`)
and a HELD-OUT set (other seeds, every family); the published table is the held-out one.
Every task's record is written as soon as it finishes (``runs/``), so the same command resumes.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_incrl.adapt import (
    AutoTest,
    ChangeTest,
    ExactTest,
    Local,
    Neighbourhood,
    NoDetector,
    Remeasure,
    Route,
    Strategy,
    Sweep,
)
from sb3_incrl.algorithm import TabularQ
from sb3_incrl.callbacks import IncrementalAdapt
from sb3_incrl.core.qlearning import EXPLORATIONS
from sb3_incrl.core.stochastic import StochasticTable, optimal_values
from sb3_incrl.envs.generated import DRIFTS, FAMILIES, GAMMA, STOCHASTIC_RTOL, Instance, exact_table, instances
from sb3_incrl.experiments.baselines import DEFAULTS as BASELINES
from sb3_incrl.experiments.baselines import reward_scale
from sb3_incrl.experiments.dispatch import BACKENDS, run_tasks
from sb3_incrl.experiments.engine import greedy_route_is_optimal
from sb3_incrl.experiments.limits import behaviour_policy, chain_matrix, outcomes, reachable_under
from sb3_incrl.experiments.results import publish_table, write_csv_atomic
from sb3_incrl.experiments.run_folder import jobs, name_list, out_dir, positive_int
from sb3_incrl.experiments.stochastic_methods import GreedyCheck
from sb3_incrl.jsonio import jsonable, write_json_atomic
from sb3_incrl.planners import DynaQ, DynaQPlus, PrioritizedSweepingQ

LEVELS = ("well", "under")
#: the under-trained model stops at this fraction of the steps the well-trained one took
UNDER_FRACTION = 0.2
#: the benchmark's seeds: tuning may look at TUNE only; the published table is HELD-OUT
HELD_OUT_FAMILIES = ("cliff",)
SETS: dict[str, tuple[range, tuple[str, ...]]] = {
    "tune": (range(0, 1000), tuple(f for f in FAMILIES if f not in HELD_OUT_FAMILIES)),
    "held-out": (range(100_000, 101_000), tuple(FAMILIES)),
}
#: bumped when the files change meaning, so that an old folder is not resumed by mistake
FORMAT = 1


@dataclass(frozen=True)
class Settings:
    """Every number of the protocol (``docs/generated_benchmark.md`` says why)."""

    alpha: float = 0.1
    gamma: float = GAMMA
    check_every: int = 10
    budget: int = 10_000
    stochastic_budget: int = 50_000
    episode_steps: int = 1000
    pretrain_budget: int = 200_000
    pretrain_fraction: float = 0.25
    pretrain_epsilon: tuple[float, float] = (1.0, 0.1)
    pretrain_temperature: tuple[float, float] = (10.0, 0.3)
    epsilon: float = 0.1
    temperature: float = 0.3

    def exploration_param(self, exploration: str) -> float:
        return self.epsilon if exploration == "epsilon_greedy" else self.temperature

    def budget_of(self, instance: Instance) -> int:
        return self.stochastic_budget if instance.stochastic else self.budget


# ------------------------------------------------------------------------------------------ methods
class Context(NamedTuple):
    """What a method's factory may read: the instance, its states, the pre-trained model's reward scale."""

    instance: Instance
    n_states: int
    reward_scale: float


class Method(NamedTuple):
    """A method after the drift: the class that loads the zip, its extra attributes, an optional callback."""

    label: str
    algorithm: type[TabularQ]
    options: Callable[[Context], dict[str, Any]]
    callback: Callable[[Context], BaseCallback] | None = None
    cells: str = "all"  # "all", "deterministic" or "stochastic"


def _none(ctx: Context) -> dict[str, Any]:
    return {}


def _planning(**options: Any) -> Callable[[Context], dict[str, Any]]:
    return lambda ctx: {"planning_steps": BASELINES.planning_steps, **options}


def _adapt(strategy: Strategy) -> Callable[[Context], BaseCallback]:
    """An ``IncrementalAdapt`` factory running ``strategy``."""
    return lambda ctx: IncrementalAdapt.of(strategy)


#: the methods of the benchmark (one line each: a new strategy object is a new entry)
METHODS: dict[str, Method] = {
    "q-learning": Method("Q-learning", TabularQ, _none),
    "dyna-q": Method("Dyna-Q", DynaQ, _planning()),
    "dyna-q+": Method("Dyna-Q+ (kappa 1e-3)", DynaQPlus, _planning(kappa=BASELINES.kappa)),
    "dyna-q+-scaled": Method(
        "Dyna-Q+ (kappa x reward scale)",
        DynaQPlus,
        lambda ctx: {**_planning()(ctx), "kappa": BASELINES.kappa * ctx.reward_scale},
    ),
    "prioritized-sweeping": Method("Prioritized sweeping", PrioritizedSweepingQ, _planning(theta=BASELINES.theta)),
    "incremental": Method("IncrementalAdapt.paper() (uniform, m=12)", TabularQ, _none, _adapt(Strategy.paper())),
    "incremental-default": Method("IncrementalAdapt() (the default)", TabularQ, _none, _adapt(Strategy.default())),
    "incremental-local": Method(
        "IncrementalAdapt local",
        TabularQ,
        _none,
        _adapt(Strategy(ExactTest(), Local(3), Neighbourhood())),
        cells="deterministic",
    ),
    "incremental-route": Method(
        "IncrementalAdapt route",
        TabularQ,
        _none,
        _adapt(Strategy(ExactTest(), Route(), Neighbourhood())),
        cells="deterministic",
    ),
    "incremental-local-route": Method(
        "IncrementalAdapt local-route",
        TabularQ,
        _none,
        _adapt(Strategy(ExactTest(), Local(1) >> Route(), Neighbourhood())),
        cells="deterministic",
    ),
    "incremental-local-route-mS": Method(
        "IncrementalAdapt local-route, m=S",
        TabularQ,
        _none,
        _adapt(Strategy(ExactTest(), Local(1) >> Route(), Neighbourhood(m=None))),
        cells="deterministic",
    ),
    "incremental-local-route-sweep": Method(
        "IncrementalAdapt local-route, Sweep()",
        TabularQ,
        _none,
        _adapt(Strategy(ExactTest(), Local(1) >> Route(), Sweep())),
        cells="deterministic",
    ),
    "incremental-auto-route-sweep": Method(
        "IncrementalAdapt auto, route, Sweep()", TabularQ, _none, _adapt(Strategy(AutoTest(), Route(), Sweep()))
    ),
    "incremental-auto-local-route-sweep": Method(
        "IncrementalAdapt auto, local-route, Sweep()",
        TabularQ,
        _none,
        _adapt(Strategy(AutoTest(), Local(1) >> Route(), Sweep())),
    ),
    "incremental-auto-route-continual": Method(
        "IncrementalAdapt auto, route, Sweep(continual), no optimism",
        TabularQ,
        _none,
        _adapt(Strategy(AutoTest(), Route(), Sweep(continual=True))),
    ),
    "incremental-optimism-3e-4": Method(
        "IncrementalAdapt() with optimism 3e-4",
        TabularQ,
        _none,
        _adapt(Strategy(AutoTest(), Route(), Sweep(continual=True, optimism=3e-4))),
    ),
    "incremental-optimism-1e-3": Method(
        "IncrementalAdapt() with optimism 1e-3",
        TabularQ,
        _none,
        _adapt(Strategy(AutoTest(), Route(), Sweep(continual=True, optimism=1e-3))),
    ),
    "incremental-optimism-1e-2": Method(
        "IncrementalAdapt() with optimism 1e-2",
        TabularQ,
        _none,
        _adapt(Strategy(AutoTest(), Route(), Sweep(continual=True, optimism=1e-2))),
    ),
    "incremental-statistical": Method(
        "IncrementalAdapt statistical, remeasure",
        TabularQ,
        _none,
        _adapt(Strategy(ChangeTest(), NoDetector(), Remeasure())),
        cells="stochastic",
    ),
}


def methods_for(instance: Instance, names: Sequence[str]) -> list[str]:
    """The methods of ``names`` that run on this instance's kind of cell."""
    kind = "stochastic" if instance.stochastic else "deterministic"
    return [m for m in names if METHODS[m].cells in ("all", kind)]


# ------------------------------------------------------------------------------------------ checks
def optimality_check(instance: Instance, gamma: float) -> Callable[[np.ndarray], bool]:
    """Whether a Q-table's greedy policy is optimal on the drifted world's exact tables: a deterministic
    world's greedy route returns V*(start); a stochastic one's greedy policy is within ``STOCHASTIC_RTOL`` of it."""
    table = exact_table(instance, True)
    v_star = float(optimal_values(table, gamma)[1][table.start])
    if instance.stochastic:
        return GreedyCheck(table, gamma, v_star, STOCHASTIC_RTOL)
    ns, r, t = table.next_state[..., 0], table.reward[..., 0], table.terminal[..., 0]
    return lambda q: bool(greedy_route_is_optimal(q, ns, r, t, table.start, gamma, v_star))


class UntilOptimal(BaseCallback):
    """Stop ``learn`` at the first check where the greedy policy is optimal, or when the interaction (learning +
    detector steps) reaches ``budget``. Checks every ``every`` learner steps (from step ``after`` on) and after every
    detector run; put it
    after ``IncrementalAdapt`` in the callback list, so that a check sees the step's adaptation."""

    model: TabularQ

    def __init__(self, is_optimal: Callable[[np.ndarray], bool], every: int, budget: int, after: int = 0) -> None:
        super().__init__()
        self.is_optimal, self.every, self.budget, self.after = is_optimal, every, budget, after
        self.reached: int | None = None
        self._last_check = 0
        self._last_detector = 0

    def interaction(self) -> int:
        return int(self.model.num_timesteps + self.model.detector_timesteps)

    def _on_training_start(self) -> None:
        self._last_detector = self.model.detector_timesteps
        if self.after == 0 and self.is_optimal(self.model.q_table):
            self.reached = 0

    def _on_step(self) -> bool:
        if self.reached is not None:
            return False
        detector = self.model.detector_timesteps
        due = self.model.num_timesteps - self._last_check >= self.every or detector != self._last_detector
        if due and self.model.num_timesteps >= self.after:
            self._last_check, self._last_detector = self.model.num_timesteps, detector
            if self.is_optimal(self.model.q_table):
                self.reached = self.interaction()
                return False
        return self.interaction() < self.budget


# ------------------------------------------------------------------------------------------ pre-training
def _pretrain_model(instance: Instance, exploration: str, settings: Settings, seed: int) -> TabularQ:
    start, end = settings.pretrain_epsilon if exploration == "epsilon_greedy" else settings.pretrain_temperature
    schedule: dict[str, Any] = (
        {"exploration_initial_eps": start, "exploration_final_eps": end}
        if exploration == "epsilon_greedy"
        else {"exploration_initial_temperature": start, "exploration_final_temperature": end}
    )
    return TabularQ(
        "TabularPolicy",
        instance.make_env(False, settings.episode_steps),
        learning_rate=settings.alpha,
        gamma=settings.gamma,
        exploration=exploration,
        exploration_fraction=settings.pretrain_fraction,
        seed=seed,
        **schedule,
    )


def _world_seed(instance: Instance, exploration: str) -> int:
    return int(np.random.SeedSequence([instance.world.seed, EXPLORATIONS[exploration], 17]).generate_state(1)[0])


def pretrain(instance: Instance, exploration: str, settings: Settings, folder: Path) -> dict[str, Any]:
    """Pre-train on the original world: ``under.zip`` after 20 % of the steps T the greedy route took to first be
    optimal, ``well.zip`` at the first check after 2 T where it is optimal (the same seed, the same trajectory)."""
    seed = _world_seed(instance, exploration)
    started = time.perf_counter()
    check = optimality_check(_undrifted(instance), settings.gamma)
    model = _pretrain_model(instance, exploration, settings, seed)
    first = UntilOptimal(check, settings.check_every, settings.pretrain_budget)
    model.learn(settings.pretrain_budget, callback=first)
    record: dict[str, Any] = {"world": instance.world.family, "seed": instance.world.seed, "exploration": exploration}
    record["steps_to_optimal"] = first.reached
    if first.reached is not None:
        folder.mkdir(parents=True, exist_ok=True)
        for level, callback in (
            ("under", _StopAt(max(1, int(round(UNDER_FRACTION * first.reached))))),
            ("well", UntilOptimal(check, settings.check_every, settings.pretrain_budget, after=2 * first.reached)),
        ):
            model = _pretrain_model(instance, exploration, settings, seed)
            model.learn(settings.pretrain_budget, callback=callback)
            model.save(folder / f"{level}.zip")
            record[f"{level}_steps"] = int(model.num_timesteps)
            record[f"{level}_optimal"] = check(model.q_table)
        if not record["well_optimal"]:
            record["steps_to_optimal"] = None  # never optimal again within the budget: the world is not used
    record["seconds"] = time.perf_counter() - started
    return record


class _StopAt(BaseCallback):
    """Stop ``learn`` after ``steps`` steps (the same schedule as the longer run: same seed, same prefix)."""

    def __init__(self, steps: int) -> None:
        super().__init__()
        self.steps = steps

    def _on_step(self) -> bool:
        return self.model.num_timesteps < self.steps


def _undrifted(instance: Instance) -> Instance:
    return Instance(instance.world, "none", ())


# ------------------------------------------------------------------------------------------ the limit
def _outcome_distribution(table: StochasticTable) -> np.ndarray:
    """(S, A, 2 S + 1): the probability of each (successor, ends) outcome, then the expected reward."""
    n_states, n_actions, _ = table.next_state.shape
    dist = np.zeros((n_states, n_actions, 2 * n_states + 1))
    s, a, k = np.indices(table.next_state.shape)
    np.add.at(dist, (s, a, table.next_state + n_states * table.terminal), table.probability)
    dist[..., -1] = (table.probability * table.reward).sum(axis=2)
    return dist


def changed_pairs(instance: Instance) -> np.ndarray:
    """bool[S, A]: pairs whose outcome distribution (successor, end, expected reward) the drift changed."""
    old, new = (_outcome_distribution(exact_table(instance, drifted)) for drifted in (False, True))
    return ~np.isclose(old, new, rtol=0.0, atol=1e-12).all(axis=2)


def surprise_limit(instance: Instance, q_old: np.ndarray, exploration: str, settings: Settings) -> float | None:
    """Expected interaction until the pre-trained behaviour (``q_old`` under the post-drift exploration) first takes
    a changed pair, exactly, episodes capped at ``episode_steps``; None for a slip change (the first step meets it)."""
    if instance.stochastic:
        return None
    changed = changed_pairs(instance)
    table = exact_table(instance, True)
    stopped = table._replace(terminal=table.terminal | changed[..., None])  # meeting the drift ends the chain
    pi = behaviour_policy(q_old, exploration, settings.exploration_param(exploration))
    world = outcomes(stopped)
    states = reachable_under(world, pi, table.start)
    p = chain_matrix(world, pi, states)
    meets = (pi[states] * changed[states]).sum(axis=1)
    alive = np.zeros(states.size)
    alive[int(np.searchsorted(states, table.start))] = 1.0
    steps = met = 0.0
    for _ in range(settings.episode_steps):
        steps += alive.sum()
        met += alive @ meets
        alive = alive @ p
        if alive.sum() < 1e-15:
            break
    return steps / met if met > 0 else float("inf")


# ------------------------------------------------------------------------------------------ after the drift
def after_drift(
    method: str, instance: Instance, zip_path: Path, exploration: str, settings: Settings, seed: int
) -> dict[str, Any]:
    """One method from the saved model in the drifted world, through ``model.learn``, until optimal or the budget."""
    entry = METHODS[method]
    env = instance.make_env(True, settings.episode_steps)
    param = settings.exploration_param(exploration)
    constant: dict[str, Any] = (
        {"exploration_initial_eps": param, "exploration_final_eps": param}
        if exploration == "epsilon_greedy"
        else {"exploration_initial_temperature": param, "exploration_final_temperature": param}
    )
    probe = TabularQ.load(zip_path)
    ctx = Context(instance, int(probe.observation_space.n), reward_scale(probe.env_model.arrays))
    model = entry.algorithm.load(zip_path, env=env, **constant, **entry.options(ctx))
    model.set_random_seed(seed)
    budget = settings.budget_of(instance)
    until = UntilOptimal(optimality_check(instance, settings.gamma), settings.check_every, budget)
    callbacks = ([entry.callback(ctx)] if entry.callback else []) + [until]
    started = time.perf_counter()
    error = None
    try:
        with warnings.catch_warnings():  # IncrementalAdapt's exact test warns once per run on a slippery world
            warnings.simplefilter("ignore", UserWarning)
            model.learn(budget, callback=callbacks)
    except (ValueError, RuntimeError) as err:  # a method that refuses the world counts as never optimal
        error = f"{type(err).__name__}: {err}"
        until.reached = None
    seconds = time.perf_counter() - started
    history = model.adaptation_history
    backups = sum(int(getattr(c, "planning_backups", 0)) for c in (model, *callbacks)) + sum(
        int(h.get("sweep_backups", 0)) for h in history
    )
    return {
        "method": method,
        "optimal": until.reached is not None,
        "interaction": until.reached if until.reached is not None else budget,
        "learning_steps": int(model.num_timesteps),
        "detector_steps": int(model.detector_timesteps),
        "planning_backups": int(backups),
        "adaptations": len(history),
        "seconds": seconds,
        "error": error,
    }


def run_cell_instance(
    instance: Instance, level: str, exploration: str, methods: Sequence[str], settings: Settings, models: Path
) -> dict[str, Any]:
    """Every method on one instance from its saved pre-trained model (a task of ``run_tasks``)."""
    zip_path = models / f"{level}.zip"
    q_old = TabularQ.load(zip_path).q_table.copy()
    seed = int(
        np.random.SeedSequence([instance.world.seed, EXPLORATIONS[exploration], LEVELS.index(level)]).generate_state(1)[
            0
        ]
    )
    return {
        "instance": instance.to_dict(),
        "level": level,
        "exploration": exploration,
        "limit": surprise_limit(instance, q_old, exploration, settings),
        "budget": settings.budget_of(instance),
        "methods": {m: after_drift(m, instance, zip_path, exploration, settings, seed) for m in methods},
    }


# ------------------------------------------------------------------------------------------ the plan
class Cell(NamedTuple):
    family: str
    drift: str
    level: str
    exploration: str

    @property
    def name(self) -> str:
        return f"{self.family}/{self.drift}/{self.level}/{self.exploration}"


class Plan(NamedTuple):
    """The cells, each (family, drift)'s candidate instances (spares after the first ``n``), and the methods."""

    cells: list[Cell]
    instances: dict[tuple[str, str], list[Instance]]
    methods: list[str]
    n: int


#: candidates drawn per cell beyond ``n``, for worlds whose pre-training never reaches the optimum (on the held-out
#: lakes about 2 in 3 do not: with 0.5, 10 of 30 candidates made the cells of `hole-on-route`)
SPARE_FRACTION = 3.0


def make_plan(
    seed_set: str,
    n: int,
    families: Sequence[str] | None,
    drifts: Sequence[str] | None,
    levels: Sequence[str],
    explorations: Sequence[str],
    methods: Sequence[str],
) -> Plan:
    """Every cell of the set's families (or ``families``) x their drift kinds (or those of ``drifts``)."""
    if seed_set not in SETS:
        raise ValueError(f"set {seed_set!r} is unknown; allowed: {', '.join(SETS)}")
    seeds, set_families = SETS[seed_set]
    chosen = list(set_families if families is None else families)
    outside = [f for f in chosen if f not in set_families]
    if outside:
        raise ValueError(f"family {outside[0]!r} is not in the {seed_set} set ({', '.join(set_families)})")
    pairs = [(f, d) for f in chosen for d in FAMILIES[f].drifts if drifts is None or d in drifts]
    if not pairs:
        raise ValueError(f"no family of {chosen} has a drift of {list(drifts or [])}")
    found = {(f, d): instances(f, d, seeds, n + max(2, int(SPARE_FRACTION * n))) for f, d in pairs}
    short = [f"{f}/{d} ({len(v)})" for (f, d), v in found.items() if len(v) < n]
    if short:
        raise ValueError(f"the {seed_set} seeds give fewer than {n} instances of {', '.join(short)}")
    cells = [Cell(f, d, lv, e) for f, d in pairs for lv in levels for e in explorations]
    return Plan(cells, found, list(methods), n)


def _pretrain_folder(out: Path, instance: Instance, exploration: str) -> Path:
    return out / "models" / instance.world.family / str(instance.world.seed) / exploration


def _run_path(out: Path, cell: Cell, instance: Instance) -> Path:
    return out / "runs" / cell.family / cell.drift / cell.level / cell.exploration / f"{instance.world.seed}.json"


def _pretrain_task(instance: Instance, exploration: str, settings: Settings, folder: Path) -> tuple[Path, dict]:
    record = pretrain(instance, exploration, settings, folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_json_atomic(folder / "pretrain.json", jsonable(record))
    return folder, record


def _missing(path: Path, instance: Instance, methods: Sequence[str]) -> list[str]:
    """The methods of ``methods`` that this instance runs and its record file does not hold yet."""
    present = _read(path)["methods"] if path.is_file() else {}
    return [m for m in methods_for(instance, methods) if m not in present]


def _cell_task(
    cell: Cell, instance: Instance, methods: Sequence[str], settings: Settings, models: Path, path: Path
) -> Path:
    """Run the instance's missing methods and write its record (merged with the methods already there)."""
    record = run_cell_instance(instance, cell.level, cell.exploration, methods, settings, models)
    if path.is_file():
        record["methods"] = {**_read(path)["methods"], **record["methods"]}
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, jsonable(record), indent=None)
    return path


def _read(path: Path) -> dict[str, Any]:
    with open(path) as handle:
        return json.load(handle)


def _pretrained(out: Path, instance: Instance, exploration: str) -> bool | None:
    """Whether the world's pre-training reached the optimum (None: not run yet)."""
    path = _pretrain_folder(out, instance, exploration) / "pretrain.json"
    return _read(path).get("steps_to_optimal") is not None if path.is_file() else None


def cell_instances(plan: Plan, cell: Cell, out: Path) -> list[Instance]:
    """The cell's first ``n`` candidates whose pre-training reached the optimum, and the candidates before them
    not pre-trained yet (what must run before the cell's instances are known)."""
    chosen = []
    for instance in plan.instances[cell.family, cell.drift]:
        state = _pretrained(out, instance, cell.exploration)
        if state is not False:
            chosen.append(instance)
            if len(chosen) == plan.n:
                break
    return chosen


def pretrain_all(plan: Plan, settings: Settings, out: Path, n_jobs: int, backend: str) -> None:
    """Pre-train every world the cells need, in rounds: a world that never becomes optimal is replaced by the
    cell's next candidate."""
    while True:
        todo: dict[Path, tuple[Instance, str, Settings, Path]] = {}
        for cell in plan.cells:
            for instance in cell_instances(plan, cell, out):
                folder = _pretrain_folder(out, instance, cell.exploration)
                if _pretrained(out, instance, cell.exploration) is None:
                    todo.setdefault(folder, (instance, cell.exploration, settings, folder))
        if not todo:
            return
        for folder, record in run_tasks(_pretrain_task, list(todo.values()), n_jobs, backend):
            print(f"pre-trained {folder.relative_to(out)}: {record.get('steps_to_optimal')} steps", file=sys.stderr)


def execute(plan: Plan, settings: Settings, out: Path, n_jobs: int, backend: str = "loky") -> dict[Cell, list]:
    """Pre-train what is missing, run every cell's instances (the methods their records do not hold yet); the
    records per cell. Any set of cells and methods resumes in the same folder (the settings must be the same)."""
    pretrain_all(plan, settings, out, n_jobs, backend)
    chosen = {cell: cell_instances(plan, cell, out) for cell in plan.cells}
    tasks = []
    for cell in plan.cells:
        for i in chosen[cell]:
            path = _run_path(out, cell, i)
            missing = _missing(path, i, plan.methods)
            if missing:
                tasks.append((cell, i, missing, settings, _pretrain_folder(out, i, cell.exploration), path))
    for done, path in enumerate(run_tasks(_cell_task, tasks, n_jobs, backend), start=1):
        print(f"[{done}/{len(tasks)}] {path.relative_to(out)}", file=sys.stderr)
    return {cell: [_read(_run_path(out, cell, i)) for i in chosen[cell]] for cell in plan.cells}


# ------------------------------------------------------------------------------------------ summaries
def beyond_budget(record: Mapping[str, Any]) -> bool:
    """Whether an instance's limit (not None) is unreachable: above its budget (or not finite), where every run,
    counted at most at the budget, would score a ratio below 1 whatever it did."""
    return record["limit"] is not None and not record["limit"] <= record["budget"]


def cell_summary(cell: Cell, records: Sequence[Mapping[str, Any]], methods: Sequence[str]) -> dict[str, Any]:
    """Per method over the cell's instances: mean interaction, mean ratio to the limit (only if every instance
    has a limit within its budget), never-optimal runs, mean planning backups, mean wall seconds."""
    limits = [r["limit"] for r in records]
    beyond = sum(map(beyond_budget, records))
    summary: dict[str, Any] = {
        **cell._asdict(),
        "instances": len(records),
        "limit_mean": float(np.mean(limits)) if records and None not in limits and not beyond else None,
        "limit_beyond_budget": beyond,
        "budget": records[0]["budget"] if records else None,
        "methods": {},
    }
    for method in methods:
        runs = [r["methods"][method] for r in records if method in r["methods"]]
        if not runs:
            continue
        interaction = np.array([run["interaction"] for run in runs], float)
        ratio = None if summary["limit_mean"] is None else float(np.mean(interaction / np.array(limits, float)))
        summary["methods"][method] = {
            "interaction_mean": float(interaction.mean()),
            "interaction_median": float(np.median(interaction)),
            "ratio_mean": ratio,
            "never_optimal": int(sum(not run["optimal"] for run in runs)),
            "backups_mean": float(np.mean([run["planning_backups"] for run in runs])),
            "detector_steps_mean": float(np.mean([run["detector_steps"] for run in runs])),
            "seconds_mean": float(np.mean([run["seconds"] for run in runs])),
        }
    return summary


def _number(value: float) -> str:
    if value >= 10_000:
        return f"{value / 1000:.0f}k"
    if value >= 1000:
        return f"{value / 1000:.1f}k"
    return f"{value:.0f}"


def cell_text(stats: Mapping[str, Any]) -> str:
    """A table cell: the mean ratio to the limit (or the mean interaction), never-optimal runs, mean backups."""
    ratio = stats["ratio_mean"]
    if ratio is None:
        head = _number(stats["interaction_mean"])
    else:
        head = f"{ratio:.0f}x" if ratio >= 100 else f"{ratio:.1f}x" if ratio >= 10 else f"{ratio:.2f}x"
    return f"{head} ({stats['never_optimal']}) {_number(stats['backups_mean'])}b"


def limit_text(summary: Mapping[str, Any]) -> str:
    """The Limit column: the cell's mean limit; "-" without one (a slip change); "k/n > budget" when k of its n
    instances' limits are beyond the budget (unreachable: the cell shows mean interactions, no ratios)."""
    if summary["limit_beyond_budget"]:
        return f"{summary['limit_beyond_budget']}/{summary['instances']} > {_number(summary['budget'])}"
    return "-" if summary["limit_mean"] is None else _number(summary["limit_mean"])


def table_rows(summaries: Sequence[Mapping[str, Any]], methods: Sequence[str]) -> list[list[str]]:
    """The published table: a header row, then one row per cell and one column per method."""
    header = ["Family", "Drift", "Level", "Exploration", "n", "Limit", *(METHODS[m].label for m in methods)]
    rows = [header]
    for s in summaries:
        cells = [cell_text(s["methods"][m]) if m in s["methods"] else "" for m in methods]
        rows.append([s["family"], s["drift"], s["level"], s["exploration"], str(s["instances"]), limit_text(s), *cells])
    return rows


def best_methods(summaries: Sequence[Mapping[str, Any]], methods: Sequence[str]) -> dict[str, Any]:
    """Per cell the method with the fewest never-optimal runs, then the least mean interaction; and overall,
    each method's geometric-mean interaction relative to the cell's best (1 = best everywhere)."""
    per_cell = {}
    relative: dict[str, list[float]] = {m: [] for m in methods}
    for s in summaries:
        ranked = sorted(s["methods"].items(), key=lambda kv: (kv[1]["never_optimal"], kv[1]["interaction_mean"]))
        if not ranked:
            continue
        per_cell[Cell(s["family"], s["drift"], s["level"], s["exploration"]).name] = ranked[0][0]
        best = max(ranked[0][1]["interaction_mean"], 1.0)
        for m, stats in s["methods"].items():
            relative[m].append(max(stats["interaction_mean"], 1.0) / best)
    overall = {m: float(np.exp(np.mean(np.log(v)))) for m, v in relative.items() if v}
    return {"per_cell": per_cell, "geometric_mean_relative_to_best": overall}


#: the peers issue 17's "Done when" compares the default with
PEERS = ("dyna-q", "dyna-q+", "dyna-q+-scaled", "prioritized-sweeping")


def done_when_rows(summaries: Sequence[Mapping[str, Any]], candidate: str) -> list[list[str]]:
    """Per cell, ``candidate`` against the peers: its never-optimal runs at most the fewest of any peer, and its
    mean interaction at most 1.05 x the best peer's mean or within 100 steps of it."""
    header = ["Family", "Drift", "Level", "Exploration", "n", "Best peer", "Peer mean", "Fewest never (peers)"]
    rows = [[*header, f"{METHODS[candidate].label} mean", "never", "x best peer", "Met"]]
    for s in summaries:
        peers = {m: s["methods"][m] for m in PEERS if m in s["methods"]}
        if candidate not in s["methods"] or not peers:
            continue
        best = min(peers, key=lambda m: peers[m]["interaction_mean"])
        fewest = min(p["never_optimal"] for p in peers.values())
        mine, theirs = s["methods"][candidate], peers[best]["interaction_mean"]
        met = mine["never_optimal"] <= fewest and (
            mine["interaction_mean"] <= 1.05 * theirs or mine["interaction_mean"] - theirs <= 100
        )
        rows.append(
            [
                s["family"],
                s["drift"],
                s["level"],
                s["exploration"],
                str(s["instances"]),
                METHODS[best].label,
                _number(theirs),
                str(fewest),
                _number(mine["interaction_mean"]),
                str(mine["never_optimal"]),
                f"{mine['interaction_mean'] / max(theirs, 1.0):.2f}",
                "yes" if met else "no",
            ]
        )
    return rows


def plot_ratios(summaries: Sequence[Mapping[str, Any]], methods: Sequence[str], path: Path) -> None:
    """Mean interaction relative to the cell's limit (log scale), one group of bars per cell; the cells without a
    limit (a slip change) or with one beyond the budget are counted in the title, not shown."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [s for s in summaries if s["limit_mean"] is not None]
    fig, ax = plt.subplots(figsize=(max(8.0, 0.45 * len(shown) * len(methods) / 4), 5))
    width = 0.8 / max(len(methods), 1)
    for k, method in enumerate(methods):
        values = [s["methods"].get(method, {}).get("ratio_mean") or np.nan for s in shown]
        ax.bar(np.arange(len(shown)) + k * width, values, width, label=METHODS[method].label)
    ax.set_yscale("log")
    ax.axhline(1.0, color="black", lw=0.8)
    ax.set_xticks(np.arange(len(shown)) + 0.4 - width / 2)
    ax.set_xticklabels([f"{s['family']}\n{s['drift']}\n{s['level']} {s['exploration'][:4]}" for s in shown], fontsize=6)
    ax.set_ylabel("interaction until optimal / limit (mean)")
    if len(shown) < len(summaries):
        ax.set_title(
            f"{len(summaries) - len(shown)} of {len(summaries)} cells without a limit within the budget not shown",
            fontsize=8,
        )
    ax.legend(fontsize=6, ncol=3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------ command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--suite", choices=["matrix", "generated"], default="generated", help="generated worlds")
    parser.add_argument("--set", dest="seed_set", choices=list(SETS), default="held-out", help="seed set")
    parser.add_argument("--instances", type=positive_int, default=20, help="instances per cell (default 20)")
    parser.add_argument("--families", type=name_list(list(FAMILIES), "family"), default=None, help="default: the set's")
    parser.add_argument("--drifts", type=name_list(list(DRIFTS), "drift"), default=None, help="default: every one")
    parser.add_argument("--levels", type=name_list(list(LEVELS), "level"), default=list(LEVELS))
    parser.add_argument("--exploration", type=name_list(list(EXPLORATIONS), "exploration"), default=list(EXPLORATIONS))
    parser.add_argument("--methods", type=name_list(list(METHODS), "method"), default=list(METHODS))
    parser.add_argument("--budget", type=positive_int, default=Settings.budget, help="interaction budget")
    parser.add_argument("--jobs", type=jobs, default=1, help="worker processes (default 1; -1: all cores)")
    parser.add_argument("--backend", choices=BACKENDS, default="loky")
    parser.add_argument("--out", type=out_dir, default=Path("results") / "generated", help="output folder")
    parser.add_argument(
        "--candidate",
        choices=list(METHODS),
        default="incremental",
        help="the method the 'done when' table compares with the peers (default incremental: IncrementalAdapt())",
    )
    parser.add_argument(
        "--publish", type=Path, default=None, help="also write <dir>/generated.{json,csv} and the figure (docs/results)"
    )
    parser.add_argument(
        "--publish-name",
        default=None,
        help="the published tables' name (default generated, generated_<set> for another set): a run of some "
        "families beside the published one, e.g. generated_lake",
    )


def run(args: argparse.Namespace) -> int:
    if args.publish_name is not None and not re.fullmatch(r"[A-Za-z0-9_]+", args.publish_name):
        print(
            f"sb3-incrl benchmark --suite generated: error: --publish-name {args.publish_name!r} must be letters, "
            "digits and underscores (it names docs/results/<name>.csv and a page's table block)",
            file=sys.stderr,
        )
        return 2
    settings = Settings(budget=args.budget)
    try:
        plan = make_plan(
            args.seed_set, args.instances, args.families, args.drifts, args.levels, args.exploration, args.methods
        )
    except ValueError as err:
        print(f"sb3-incrl benchmark --suite generated: error: {err}", file=sys.stderr)
        return 2
    config = {"format": FORMAT, "settings": asdict(settings)}  # what every record of the folder shares
    out: Path = args.out
    config_path = out / "config.json"
    if config_path.is_file() and _read(config_path) != jsonable(config):
        print(
            f"sb3-incrl benchmark --suite generated: error: {out} holds runs of other settings ({config_path}); "
            "use another --out",
            file=sys.stderr,
        )
        return 2
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(config_path, jsonable(config))
    started = time.perf_counter()
    records = execute(plan, settings, out, args.jobs, args.backend)
    seconds = time.perf_counter() - started
    summaries = [cell_summary(cell, records[cell], plan.methods) for cell in plan.cells]
    rows = table_rows(summaries, plan.methods)
    results = {
        "config": {**config, "set": args.seed_set, "instances": args.instances, "methods": plan.methods},
        "seconds": seconds,
        "jobs": args.jobs,
        "cells": summaries,
        "best": best_methods(summaries, plan.methods),
    }
    write_json_atomic(out / "summary.json", jsonable(results))
    write_csv_atomic(out / "table.csv", rows)
    if args.publish is not None:
        args.publish.mkdir(parents=True, exist_ok=True)
        name = args.publish_name or ("generated" if args.seed_set == "held-out" else f"generated_{args.seed_set}")
        write_json_atomic(args.publish / f"{name}.json", jsonable(results))
        publish_table(name, rows, args.publish)
        if args.candidate in plan.methods:
            publish_table(f"{name}_done", done_when_rows(summaries, args.candidate), args.publish)
        plot_ratios(summaries, plan.methods, args.publish.parent / "figures" / f"{name}.png")
    for row in rows:
        print(" | ".join(row))
    print(f"\n{sum(map(len, records.values()))} cell instances in {seconds:.0f} s; results in {out}/")
    return 0
