"""False alarms of the change test's two reward modes on one pair whose successor pays -100 or -1.

One state-action pair with one successor, paying -100 with probability p and -1 otherwise, plus
Gaussian noise of sd ``noise`` (0: the slot stays categorical, at most two values; 0.01: every
value is new, so the slot goes to Hawkins' self-starting CUSUM). The change test
(``sb3_incrl.core.change_test.change_test``) judges each outcome before the model records it; an
alarm replaces the record (``replace_record``), as the scheme does, and the stream goes on. Counts
the alarms in ``--steps`` outcomes per seed, at ``--rate`` (the default false-alarm rate, 1e-8).

    python benchmarks/bench_reward_modes.py [--seeds 5] [--steps 1000000] [--publish]

It also measures how many visits a deterministic reward change takes to be found: a record of N
rewards -1, then -100 at every visit (:data:`RECORDS`, at most ``LIMIT`` visits).

``--publish`` writes the counts to ``docs/results/drift_tests_reward_modes/drift_tests_reward_modes.json``
and the two tables (:func:`table_rows`, :func:`record_rows`) to ``docs/results/drift_tests_reward_modes.csv``
and ``drift_tests_record_visits.csv``, which ``scripts/tables.py`` also writes from the JSON.
"""

from __future__ import annotations

import argparse
import time
from fractions import Fraction
from pathlib import Path
from typing import Any

import numba as nb
from sb3_incrl.core.change_test import (
    DEFAULT_FALSE_ALARM_RATE,
    NO_CHANGE,
    change_test,
    empty_stats,
    replace_record,
    threshold,
)
from sb3_incrl.core.model import empty_model, record_transition
from sb3_incrl.core.rng import make_rng, random_uniform
from sb3_incrl.core.stochastic import gaussian
from sb3_incrl.experiments.results import publish_results

ROOT = Path(__file__).resolve().parent.parent
NAME = "drift_tests_reward_modes"
RAW = ROOT / "docs" / "results" / NAME / f"{NAME}.json"
#: (p(-100), noise sd) of each row
CASES = [
    (Fraction(1, 3), 0.0),
    (Fraction(1, 3), 0.01),
    (Fraction(1, 9), 0.0),
    (Fraction(1, 9), 0.01),
    (Fraction(1, 20), 0.0),
    (Fraction(1, 20), 0.01),
]


@nb.njit(cache=True)
def count_alarms(model, stats, p_rare, noise, n, h, rng):
    """Alarms in ``n`` outcomes of the pair (0, 0): successor 0, reward -100 with probability ``p_rare`` else -1,
    plus noise; each alarm replaces the record. Returns (alarms, whether the slot went to Hawkins' test)."""
    alarms = 0
    for _ in range(n):
        r = (-100.0 if random_uniform(rng) < p_rare else -1.0) + (noise * gaussian(rng) if noise > 0.0 else 0.0)
        verdict = change_test(model, stats, 0, 0, r, 0, False, h)
        record_transition(model, 0, 0, r, 0, False)
        if verdict != NO_CHANGE:
            replace_record(model, stats, 0, 0, verdict, 0, False)
            alarms += 1
    return alarms, stats.reward_varied[0, 0, 0]


#: the record lengths N of the visits-until-found measurement, and its most visits
RECORDS = (2, 5, 10, 20, 50, 100, 1000, 10000)
LIMIT = 100_000


@nb.njit(cache=True)
def visits_until_found(model, stats, record, limit, h):
    """Visits of -100 until the alarm after a record of ``record`` rewards -1 (-1: none in ``limit`` visits)."""
    for _ in range(record):
        change_test(model, stats, 0, 0, -1.0, 0, False, h)
        record_transition(model, 0, 0, -1.0, 0, False)
    for visit in range(limit):
        verdict = change_test(model, stats, 0, 0, -100.0, 0, False, h)
        record_transition(model, 0, 0, -100.0, 0, False)
        if verdict != NO_CHANGE:
            return visit + 1
    return -1


def record_rows(raw: dict[str, Any]) -> list[list[str]]:
    """The visits-until-found table (one row of record lengths, one of visits), header first."""
    found = raw["record_visits"]
    never = f"none in 10^{len(str(raw['record_limit'])) - 1}"
    return [
        ["record N", *(str(n) for n in found["records"])],
        ["visits of -100 until the alarm", *(never if v < 0 else str(v) for v in found["visits"])],
    ]


def measure(seeds: int, steps: int, rate: float) -> list[dict[str, Any]]:
    """One row per case: its alarms per seed and the test that judged the slot."""
    h = threshold(rate)
    rows = []
    for p, noise in CASES:
        started = time.perf_counter()
        counts, hawkins = [], []
        for seed in range(seeds):
            model, stats = empty_model(1, 1, 4), empty_stats(1, 1, 4)
            alarms, varied = count_alarms(model, stats, float(p), noise, steps, h, make_rng(seed))
            counts.append(int(alarms))
            hawkins.append(bool(varied))
        rows.append(
            {
                "p": str(p),
                "noise": noise,
                "counts": counts,
                "hawkins": hawkins,
                "seconds": time.perf_counter() - started,
            }
        )
        print(f"p(-100) {p}, noise sd {noise:g}: {counts} ({time.perf_counter() - started:.1f} s)", flush=True)
    return rows


def table_rows(raw: dict[str, Any]) -> list[list[str]]:
    """The published table from the raw counts, header first."""
    steps = raw["steps"]
    power = len(str(steps)) - 1
    said = f"10^{power}" if steps == 10**power else f"{steps:,}"
    header = ["p(-100)", "noise sd", "test", f"false alarms in {said} steps, {raw['seeds']} seeds"]
    rows = [header]
    for r in raw["rows"]:
        modes = set(r["hawkins"])
        test = "Hawkins" if modes == {True} else "categorical" if modes == {False} else "mixed"
        rows.append([r["p"], f"{r['noise']:g}", test, str(r["counts"])])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--rate", type=float, default=DEFAULT_FALSE_ALARM_RATE)
    parser.add_argument("--publish", action="store_true", help="write the raw counts and the docs' table")
    args = parser.parse_args()
    raw = {
        "seeds": args.seeds,
        "steps": args.steps,
        "false_alarm_rate": args.rate,
        "rows": measure(args.seeds, args.steps, args.rate),
    }
    h = threshold(args.rate)
    visits = [int(visits_until_found(empty_model(1, 1, 4), empty_stats(1, 1, 4), n, LIMIT, h)) for n in RECORDS]
    raw["record_limit"] = LIMIT
    raw["record_visits"] = {"records": list(RECORDS), "visits": visits}
    for row in record_rows(raw):
        print(" | ".join(row))
    for row in table_rows(raw):
        print(" | ".join(row))
    if args.publish:
        written = publish_results(RAW, raw, {NAME: table_rows(raw), "drift_tests_record_visits": record_rows(raw)})
        print("wrote " + ", ".join(str(path.relative_to(ROOT)) for path in written))


if __name__ == "__main__":
    main()
