"""What one local drift's adaptation costs as the world grows from 10^4 to 10^6 states.

    python benchmarks/bench_scale.py                    # sizes 100, 300, 1000 (~2-3 min on 2 cores)
    python benchmarks/bench_scale.py --sizes 100 300    # a quicker look

Worlds: ``sb3_incrl/LargeGrid-v0`` (envs/large.py) at size x size cells, started well-learned
without pre-training: Q from value iteration on the true table (``solve_table``) and a model
of every pair the agent can act in (``model_of_table``). Drifts: an obstacle in the middle of
the first-index greedy route (``warehouse/obstacle``), 5 cells of the aisle the route runs in
closed there (``warehouse/aisle``), and an obstacle on a maze's route bottleneck (``maze/obstacle``,
where every route must make a detour). The learner meets the drift as it would: the route's
step into the closed cell is the surprise.

Per detector (``uniform``: the paper's random walk until rho = 0.95 of all recorded pairs, with
a step budget; ``local``: the directed detector, radius 3; ``online``: the surprise alone):
detector steps, neighbourhood pairs, sweep backups, compute seconds of one adaptation
(newest model + neighbourhood + sweep, which is the fusion; the fastest of REPEATS
runs, each undone at the pairs it wrote; the predecessor index built once per world beforehand and reported apart), and
whether the greedy route is optimal afterwards (its discounted return equals V*(start) of
value iteration on the new table). Each world (size and drift) runs in its own process, so
``peak RSS`` is that run's own high-water mark (Python, torch, numba and all arrays included;
the RSS after imports and warm-up is printed beside it).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from sb3_incrl.core.detection import detect_drift_on_table
from sb3_incrl.core.local_detection import detect_local_on_table, detect_online
from sb3_incrl.core.model import ModelArrays
from sb3_incrl.core.neighbourhood import graph_index
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.scheme import LocalAdaptation, adapt_in_place, detector_pairs
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.envs import greedy_path
from sb3_incrl.envs.large import LargeGrid, detour_cell, model_of_table, solve_table
from sb3_incrl.jsonio import atomic_path, write_json_atomic

ROOT = Path(__file__).resolve().parent.parent
GAMMA = 0.99  # routes reach ~2000 steps at size 1000: 0.95**2000 would leave nothing to compare
THETA = 1e-12  # values near the drift are ~100 * 0.99**1000 = 4e-3 at size 1000: theta must sit far below
M, RADIUS, MAX_SWEEPS = 12, 3, 10_000
RHO, UNIFORM_BUDGET, EPISODE_CAP = 0.95, 2_000_000, 100_000
REPEATS = 5
DETECTORS = ("uniform", "local", "online")
DRIFTS = ("warehouse/obstacle", "warehouse/aisle", "maze/obstacle")


def route_optimal(q: np.ndarray, table: TransitionTable, v_new: np.ndarray) -> bool:
    """The greedy (first-index) route's discounted return is V*(start) of the new table.

    The route is followed for at most the optimal number of steps (read off V*: +100 at the
    goal after L steps is worth 100 * gamma**(L - 1)), so a looping route costs no more.
    """
    optimal_steps = int(round(1 + np.log(v_new[table.start] / 100.0) / np.log(GAMMA)))
    path = greedy_path(table.next_state, table.terminal, q, table.start, optimal_steps)
    last, action = path[-2], int(q[path[-2]].argmax())
    if not table.terminal[last, action]:
        return False
    steps = len(path) - 1
    return bool(np.isclose(GAMMA ** (steps - 1) * table.reward[last, action], v_new[table.start], rtol=1e-9, atol=0))


def apply_drift(env: LargeGrid, drift: str, route: list[int]) -> int:
    """Close the drift's cells; return the index in ``route`` of the first closed cell."""
    if drift == "maze/obstacle":
        at = route.index(env.cell_to_state(detour_cell(env)))
    else:
        at = len(route) // 2
    cell = env.state_to_cell(route[at])
    if drift.endswith("aisle"):
        direction = "right" if route[at + 1] - route[at] in (1, -1) else "down"
        free = 0
        step = (0, 1) if direction == "right" else (1, 0)
        while free < 5 and not env.walls[cell[0] + step[0] * free, cell[1] + step[1] * free]:
            free += 1
        env.close_segment(cell, free, direction)
    else:
        env.add_obstacle(cell)
    return at


def detect(detector: str, table: TransitionTable, model: ModelArrays, s: int, a: int):
    if detector == "online":
        return detect_online(model, s, a, table.reward[s, a], table.next_state[s, a], table.terminal[s, a])
    if detector == "local":
        return detect_local_on_table(table, model, np.array([s]), RADIUS, max_steps=10_000)
    return detect_drift_on_table(table, model, RHO, UNIFORM_BUDGET, EPISODE_CAP, 0.0, make_rng(0))


def adapt_and_undo(q: np.ndarray, q_old: np.ndarray, model: ModelArrays, found, index,
                   new_table: TransitionTable, v_new: np.ndarray) -> tuple[float, LocalAdaptation, bool]:
    """One adaptation in place on the run's own Q and model, timed, then undone at the pairs it wrote.

    Returns (seconds, the adaptation, whether the greedy route was optimal right after it);
    the undo is as sparse as the adaptation (no copy of Q or of the model per repeat).
    """
    taken = detector_pairs(found)
    states, actions = np.divmod(taken, q.shape[1])
    model_before = [a[states, actions].copy() for a in model]
    started = time.perf_counter()
    done = adapt_in_place(q, model, found, M, GAMMA, THETA, MAX_SWEEPS, index=index)
    seconds = time.perf_counter() - started
    optimal = route_optimal(q, new_table, v_new)
    swept = np.divmod(done.neighbourhood.pairs, q.shape[1])
    q[swept] = q_old[swept]
    for array, before in zip(done.model, model_before):
        array[states, actions] = before
    return seconds, done, optimal


def measure_world(size: int, drift: str) -> list[dict]:
    """Every detector on one world and one drift."""
    kind = drift.split("/")[0]
    env = LargeGrid(size=size, seed=0, kind=kind)
    table = env.table()
    model = model_of_table(table)
    q, _ = solve_table(table, GAMMA)
    route = greedy_path(table.next_state, table.terminal, q, table.start, 4 * size * size)
    del table  # the drift copies the env's arrays: let the old ones go
    at = apply_drift(env, drift, route)
    new_table = env.table()
    _, v_new = solve_table(new_table, GAMMA)
    started = time.perf_counter()
    index = graph_index(model)
    index_seconds = time.perf_counter() - started
    q_old = q.copy()
    s, a = route[at - 1], int(q[route[at - 1]].argmax())  # the learner's step into the closed cell
    rows = []
    for detector in DETECTORS:
        started = time.perf_counter()
        found = detect(detector, new_table, model, s, a)
        detect_seconds = time.perf_counter() - started
        runs = [adapt_and_undo(q, q_old, model, found, index, new_table, v_new) for _ in range(REPEATS)]
        seconds, done, optimal = min(runs, key=lambda run: run[0])
        rows.append({
            "size": size, "states": size * size, "drift": drift, "detector": detector,
            "detector_steps": found.steps, "detector_reached": found.reached, "drift_pairs": int(found.drift.sum()),
            "neighbourhood_pairs": done.neighbourhood_pairs, "sweeps": done.sweep.sweeps,
            "sweep_backups": done.sweep.backups, "sweep_converged": done.sweep.converged,
            "adapt_seconds": seconds, "detect_seconds": detect_seconds,
            "index_seconds": index_seconds, "route_optimal": optimal, "route_steps_before": len(route) - 1,
        })
        del found, runs, done
    return rows


def bytes_per_pair(size: int) -> dict:
    """Bytes per (state, action) pair of what a run keeps: Q, the model, the table, the predecessor index."""
    table = LargeGrid(size=size, seed=0).table()
    model = model_of_table(table)
    index = graph_index(model)
    pairs = table.next_state.size
    parts = {"q": 8 * pairs, "model": sum(a.nbytes for a in model),
             "table": table.next_state.nbytes + table.reward.nbytes + table.terminal.nbytes,
             "index": sum(a.nbytes for a in index)}
    return {name: round(n / pairs, 2) for name, n in parts.items()}


def warm_up() -> float:
    """Load every compiled function once (so that no timing includes numba's cache load); the RSS then, in MiB."""
    measure_world(21, "warehouse/obstacle")
    measure_world(21, "maze/obstacle")
    return peak_rss_mib()


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def run_in_own_process(script: str, *args: str) -> dict:
    """``script --one ARGS`` in a fresh Python process, so that its peak RSS is its own: the JSON it printed last."""
    out = subprocess.run([sys.executable, script, "--one", *args], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.splitlines()[-1])


def run_world(size: int, drift: str) -> dict:
    """One world and one drift in this process, so that the peak RSS is this run's own."""
    baseline = warm_up()
    rows = measure_world(size, drift)
    return {"rows": rows, "peak_rss_mib": peak_rss_mib(), "baseline_rss_mib": baseline,
            "bytes_per_pair": bytes_per_pair(size) if drift == DRIFTS[0] else None}


TABLE_HEADER = ["states", "drift", "detector", "detector steps", "drift pairs", "neighbourhood pairs", "sweep backups",
                "adapt ms", "detect s", "route optimal after", "peak RSS MiB"]


def table_rows(results: list[dict]) -> list[list[str]]:
    """The published table (docs/results/scale.csv, via scripts/tables.py) from ``scale.json``'s results."""
    rows = [TABLE_HEADER]
    for result in results:
        for r in result["rows"]:
            steps = f"{r['detector_steps']:,}" + ("" if r["detector_reached"] else " (budget; rho not reached)")
            rows.append([f"{r['states']:,}", r["drift"], r["detector"], steps, str(r["drift_pairs"]),
                         f"{r['neighbourhood_pairs']:,}", f"{r['sweep_backups']:,}", f"{1000 * r['adapt_seconds']:.2f}",
                         f"{r['detect_seconds']:.3f}", "yes" if r["route_optimal"] else "no",
                         f"{result['peak_rss_mib']:.0f}"])
    return rows


def figure(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for result in results for r in result["rows"] if r["drift"] == "warehouse/obstacle"]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for detector in DETECTORS:
        mine = [r for r in rows if r["detector"] == detector]
        states = [r["states"] for r in mine]
        left.plot(states, [r["adapt_seconds"] for r in mine], "o-", label=detector)
        if detector != "online":
            right.plot(states, [r["detector_steps"] for r in mine], "o-", label=detector)
    left.set(xscale="log", yscale="log", xlabel="states", ylabel="seconds of one adaptation",
             title="newest model + neighbourhood + sweep")
    right.set(xscale="log", yscale="log", xlabel="states", ylabel="detector steps",
              title=f"detector steps (uniform: budget {UNIFORM_BUDGET:,})")
    for ax in (left, right):
        ax.legend()
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle("LargeGrid-v0 warehouse, an obstacle on the optimal route")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 1000])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "figures")
    parser.add_argument("--one", nargs=2, help=argparse.SUPPRESS)  # SIZE DRIFT in this process: print its JSON
    args = parser.parse_args()
    if args.one is not None:
        print(json.dumps(run_world(int(args.one[0]), args.one[1])))
        return
    results = []
    for size in args.sizes:
        for drift in DRIFTS:
            results.append(run_in_own_process(__file__, str(size), drift))
            print(f"size {size} {drift}: peak RSS {results[-1]['peak_rss_mib']:.0f} MiB "
                  f"(after imports and warm-up {results[-1]['baseline_rss_mib']:.0f} MiB)"
                  + (f", bytes per pair {results[-1]['bytes_per_pair']}" if results[-1]["bytes_per_pair"] else ""),
                  flush=True)
    print("\n".join(" | ".join(row) for row in table_rows(results)))
    args.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out / "scale.json", results)
    figure(results, args.out / "scale.png")
    print(f"wrote {args.out / 'scale.json'} and {args.out / 'scale.png'}; python scripts/tables.py publishes the table")


if __name__ == "__main__":
    main()
