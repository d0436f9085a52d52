"""After a slip change made through NS-Gym: steps until the greedy policy is within 5 % of the new optimum.

FrozenLake 8x8 in NS-Gym (``sb3_incrl.envs.nsgym.ns_frozen_lake``); Q-learning (epsilon 0.1,
alpha 0.1, gamma 0.99) in the batch engine (``sb3_incrl.core.stochastic.learn_steps``) for the
pre-training, then the slip distribution changes through NS-Gym's update function, and four
methods learn on: from scratch (Q = 0), continuing (the old Q, no change test), adapted (the
old Q; each pair the change test flags gets its record replaced and its neighbourhood swept:
``adapt_after_change``), and re-measured (adapted, but at a change every other record is
forgotten and re-learned from the new world, with a re-plan each time a pair's new evidence
doubles: ``remeasure_after_change``, ``learn_steps(..., measure_until)``). The greedy policy's
value is evaluated exactly on the true new P (``policy_values``) every ``--check`` steps. Prints
a table per change (both directions by default); run:
``python benchmarks/bench_slip_change.py [--seeds 10] [--publish]`` (``--publish``: the two default
changes' tables into ``docs/results/slip_change_to_uniform.csv`` / ``slip_change_from_uniform.csv``).

``--after-alarm`` compares what to do after an alarm (:data:`AFTER_ALARM`) on the change 1/3 -> 0.8
(and the longest doubling also on 0.8 -> 1/3); with ``--publish`` its steps per seed go to
``docs/results/slip_change/after_alarm.json`` and its table (:func:`after_alarm_rows`) to
``docs/results/slip_change_after_alarm.csv``, which ``scripts/tables.py`` also writes from the JSON.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from sb3_incrl.core.change_test import (
    DEFAULT_FALSE_ALARM_RATE, REMEASURED, empty_stats, estimator_window, threshold,
)
from sb3_incrl.core.model import ModelArrays, empty_model
from sb3_incrl.core.qlearning import EPSILON_GREEDY
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.stochastic import (
    adapt_after_change, greedy_policy, learn_steps, new_cursor, optimal_values, policy_values, remeasure_after_change,
)
from sb3_incrl.core.neighbourhood import OUTSIDE
from sb3_incrl.core.sweeping import sweep_in_place
from sb3_incrl.envs.nsgym import slip_change_tables
from sb3_incrl.experiments.results import publish_results, publish_table

ROOT = Path(__file__).resolve().parent.parent

GAMMA, ALPHA, EPSILON, EPISODE_STEPS, THETA = 0.99, 0.1, 0.1, 200, 1e-4
M = 12
PEAKED, UNIFORM = [0.8, 0.1, 0.1], [1 / 3, 1 / 3, 1 / 3]
#: the methods after the change, and how each adapts (None: plain Q-learning, no change test)
METHODS = {"scratch": None, "continue": None, "adapted": "adapted", "re-measured": "re-measured"}
#: the published table of each default change
TABLES = {(tuple(PEAKED), tuple(UNIFORM)): "slip_change_to_uniform", (tuple(UNIFORM), tuple(PEAKED)): "slip_change_from_uniform"}
#: ``--after-alarm``: what each variant does after an alarm (the row labels of its table); "flagged" backs up
#: only the pairs of the alarm's m-neighbourhood that the test has flagged (re-measured) so far, "forget" forgets every other record as
#: "re-measured" does but re-plans at later alarms only, "re-measured-1024" doubles up to 1024 outcomes
AFTER_ALARM = {
    "adapted": "adapted (sweep the neighbourhood, stale records included)",
    "flagged": "sweep only the pairs the test re-measured",
    "forget": "forget every other record, sweep at later alarms only",
    "re-measured": "forget every other record, re-plan when a record's count doubles, up to {window}",
    "re-measured-1024": "the same, doubling up to 1024",
    "continue": "continue (no adaptation)",
}
AFTER_ALARM_RAW = ROOT / "docs" / "results" / "slip_change" / "after_alarm.json"
#: the re-measuring variants: how far a record's count doubles into re-plans (None: the test's window)
MEASURE_UNTIL = {"re-measured": None, "re-measured-1024": 1024, "forget": 0}


def run(table, q, model, stats, h, steps, rng, target, check, method):
    """Learn ``steps`` steps; return (first step at which V^greedy(start) >= target or -1, alarms, re-plans, model).

    ``method``: None learns on; "adapted" adapts each flagged pair (``adapt_after_change``);
    "re-measured" also forgets every other record at a change and re-plans as the new records
    double (``remeasure_after_change``, ``learn_steps(..., measure_until)``).
    """
    cursor = new_cursor(table)
    alarms, replans, reached, remeasuring = 0, 0, -1, False
    until = estimator_window(h) if MEASURE_UNTIL.get(method) is None else MEASURE_UNTIL[method]
    flagged: list[int] = []
    while cursor[3] < steps:
        chunk = min(check - cursor[3] % check, steps - cursor[3])
        verdict, s, a = learn_steps(q, model, stats, table, EPSILON_GREEDY, EPSILON, ALPHA, GAMMA, EPISODE_STEPS, h,
                                    chunk, cursor, rng, False, until if remeasuring else 0)
        if verdict:
            alarms += verdict != REMEASURED
            replans += verdict == REMEASURED
            if method == "adapted":
                adaptation = adapt_after_change(q, model, s, a, M, GAMMA, THETA, 10_000)
            elif method in MEASURE_UNTIL:
                adaptation = remeasure_after_change(q, model, stats, verdict, s, a, M, GAMMA, THETA, 10_000)
                remeasuring = True
            elif method == "flagged":  # the neighbourhood's flagged pairs alone, swept in its order (NEI)
                flagged += [] if s * q.shape[1] + a in flagged else [s * q.shape[1] + a]
                nei = adapt_after_change(q, model, s, a, M, GAMMA, THETA, 10_000).nei.reshape(-1)
                order = [i for i in np.argsort(nei, kind="stable") if nei[i] != OUTSIDE and i in flagged]
                sweep_in_place(q, model, np.array(order, np.int64), GAMMA, THETA, 10_000)
            if method is not None and method != "flagged":
                q[:] = adaptation.q
                model = adaptation.model
        if cursor[3] % check == 0 and reached < 0 and target is not None:
            if policy_values(table, greedy_policy(q), GAMMA)[table.start] >= target:
                reached = int(cursor[3])
                break
    return reached, alarms, replans, model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--m", type=int, default=M)
    parser.add_argument("--pretrain", type=int, default=1_000_000)
    parser.add_argument("--budget", type=int, default=3_000_000)
    parser.add_argument("--check", type=int, default=1000)
    parser.add_argument("--rate", type=float, default=DEFAULT_FALSE_ALARM_RATE)
    parser.add_argument("--old", type=float, nargs=3, help="one change old -> new (default: both below)")
    parser.add_argument("--new", type=float, nargs=3)
    parser.add_argument("--publish", action="store_true", help="write the default changes' tables to docs/results")
    parser.add_argument("--after-alarm", action="store_true", help="compare what to do after an alarm (1/3 -> 0.8)")
    args = parser.parse_args()
    globals()["M"] = args.m
    if args.after_alarm:
        raw = {"seeds": args.seeds, "m": M, "window": int(estimator_window(threshold(args.rate))),
               "up": compare(args, UNIFORM, PEAKED, list(AFTER_ALARM), steps_only=True),
               "down": compare(args, PEAKED, UNIFORM, ["re-measured-1024"], steps_only=True)}
        for row in after_alarm_rows(raw):
            print(" | ".join(row))
        if args.publish:
            written = publish_results(AFTER_ALARM_RAW, raw, {"slip_change_after_alarm": after_alarm_rows(raw)})
            print("wrote " + ", ".join(str(path.relative_to(ROOT)) for path in written))
        return
    changes = [(args.old, args.new)] if args.old and args.new else [(PEAKED, UNIFORM), (UNIFORM, PEAKED)]
    for old, new in changes:
        rows = compare(args, old, new)
        name = TABLES.get((tuple(old), tuple(new)))
        if args.publish and name is not None:
            print(f"wrote {publish_table(name, rows, ROOT / 'docs' / 'results')}; python scripts/tables.py publishes it")


def after_alarm_rows(raw: dict[str, Any]) -> list[list[str]]:
    """The after-an-alarm table (``docs/results/slip_change_after_alarm.csv``) from its steps per seed: mean and
    median steps to 95 % on 1/3 -> 0.8 per variant (bold: the re-measuring default), header first."""
    rows = [["after an alarm", "mean", "median"]]
    for name, label in AFTER_ALARM.items():
        values = raw["up"][name]
        mean, median = f"{np.mean(values):,.0f}", f"{np.median(values):,.0f}"
        label = label.format(window=raw["window"])
        if name == "re-measured":
            mean, median = f"**{mean}**", f"**{median}**"
        if name == "re-measured-1024":
            down = raw["down"][name]
            label += (f" (0.8 -> 1/3: {np.mean(down):,.0f} / {np.median(down):,.0f}, its slowest seed "
                      f"{max(down):,})")
        rows.append([label, mean, median])
    return rows


def compare(
    args: argparse.Namespace, old: list[float], new: list[float], methods: list[str] | None = None,
    steps_only: bool = False,
) -> Any:
    """The table of one slip change: steps to 95 % of the new optimum per method, over the seeds (printed, and
    returned as rows, header first; ``steps_only``: the steps per method and seed). ``methods``: the
    :data:`METHODS` by default."""
    before, after = slip_change_tables("frozen_lake", old, new)
    _, v_new = optimal_values(after, GAMMA)
    _, v_old = optimal_values(before, GAMMA)
    target = 0.95 * v_new[after.start]
    print(f"V*(start): old {v_old[before.start]:.4f}, new {v_new[after.start]:.4f}; target {target:.4f}")
    h = threshold(args.rate)
    S, A, K = after.next_state.shape
    methods = list(METHODS) if methods is None else methods
    steps: dict[str, list[int]] = {name: [] for name in methods}
    for seed in range(args.seeds):
        rng = make_rng(seed)
        q0 = np.zeros((S, A)); m0 = empty_model(S, A, K + 2); s0 = empty_stats(S, A, K + 2)
        _, pre_alarms, _, m0 = run(before, q0, m0, s0, h, args.pretrain, rng, None, args.check, "adapted")
        v_old_greedy = policy_values(after, greedy_policy(q0), GAMMA)[after.start]
        print(f"seed {seed}: {pre_alarms} false drifts in pre-training; old greedy policy at "
              f"{v_old_greedy / v_new[after.start]:.2f} of the new optimum")
        for name in methods:
            method = METHODS.get(name, name)
            t0 = time.perf_counter()
            if name == "scratch":
                q, m, st = np.zeros((S, A)), empty_model(S, A, K + 2), empty_stats(S, A, K + 2)
            else:
                q, m, st = q0.copy(), ModelArrays(*(x.copy() for x in m0)), type(s0)(*(x.copy() for x in s0))
            reached, alarms, replans, _ = run(after, q, m, st, h if method else np.inf, args.budget, make_rng([seed, 1]),
                                     target, args.check, method)
            steps[name].append(reached if reached >= 0 else args.budget)
            print(f"  {name}: {reached:,} steps ({alarms} changes found, {replans} re-plans, "
                  f"{time.perf_counter() - t0:.1f} s)")
    if steps_only:
        return steps
    return print_table(f"slip {fmt(old)} -> {fmt(new)}, m = {M}", steps)


def summary_rows(title: str, steps: dict[str, list[int]], budget: int | None = None) -> list[list[str]]:
    """Mean and median steps per method, and in how many seeds re-measuring was faster; the rows, header first.
    ``budget``: the steps a run that did not reach 95 % counts as, said beside the mean when a run did not."""
    rows = [[title, "mean steps to 95 %", "median", "seeds re-measured is faster (ties)"]]
    for name, values in steps.items():
        wins = sum(r < v for v, r in zip(values, steps["re-measured"]))
        ties = sum(r == v for v, r in zip(values, steps["re-measured"]))
        versus = f"{wins}/{len(values)} ({ties})" if name != "re-measured" else ""
        mean = f"{np.mean(values):,.0f}"
        missed = 0 if budget is None else sum(v >= budget for v in values)
        if missed:
            mean += " (one seed not reached)" if missed == 1 else f" ({missed} seeds not reached)"
        rows.append([name, mean, f"{np.median(values):,.0f}", versus])
    return rows


def print_table(title: str, steps: dict[str, list[int]], budget: int | None = None) -> list[list[str]]:
    """:func:`summary_rows`, printed as a Markdown table; the rows, header first."""
    rows = summary_rows(title, steps, budget)
    print(f"\n| {' | '.join(rows[0])} |")
    print("|---|---:|---:|---:|")
    for row in rows[1:]:
        print(f"| {' | '.join(row)} |")
    print()
    return rows


def fmt(slip: list[float]) -> str:
    return "/".join(f"{p:.2g}" for p in slip)


if __name__ == "__main__":
    main()
