"""Speed of the batch engine next to a plain C loop, and the wall time of the full maze reproduction.

    python benchmarks/bench_engine.py            # everything (~2-4 min on 2 cores)
    python benchmarks/bench_engine.py --quick    # no full reproduction

Rows: environment steps per second of one Q-learning run on Maze-v0 (one core), for the
engine (``run_episodes``, the code TabularQ runs) and for ``qlearning_reference.c`` compiled
with ``cc -O3`` and fed the same table and the same random stream (so both take exactly the
same steps: the table checks it), each the best of REPEATS runs taken in turn; whole runs of the protocol on all cores; and the wall time
of ``sb3-incrl reproduce maze`` with its defaults (100 runs x 2 explorations x 3 methods,
pre-training included), once with an empty numba cache (compile time included) and once warm.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

from sb3_incrl.core.model import empty_model
from sb3_incrl.core.qlearning import EPSILON_GREEDY, SOFTMAX, run_episodes
from sb3_incrl.core.rng import make_rng
from sb3_incrl.experiments.dispatch import run_tasks
from sb3_incrl.experiments.engine import Protocol
from sb3_incrl.experiments.methods import run_one
from sb3_incrl.experiments.problems import PROBLEMS
from sb3_incrl.experiments.results import publish_table

HERE = Path(__file__).resolve().parent
#: the C loop's steps/s by epsilon, measured on this project's 2-core machine; used when no C compiler is found
DOCUMENTED_C_STEPS_PER_S = {1.0: 112e6, 0.1: 49e6}
REPEATS = 5


def write_table(path: Path) -> None:
    """The maze table in the C program's text format."""
    t = PROBLEMS["maze"].tables(drifted=False)
    n_states, n_actions = t.next_state.shape
    lines = [f"{n_states} {n_actions} {t.start}"]
    lines += [f"{int(t.next_state[s, a])} {float(t.reward[s, a])!r} {int(t.terminal[s, a])}"
              for s in range(n_states) for a in range(n_actions)]
    path.write_text("\n".join(lines) + "\n")


def c_run(binary: Path, table: Path, episodes: int, epsilon: float, seed: int) -> tuple[int, float]:
    """(steps, steps/s) of one run of the C reference; its stream starts where make_rng(seed) does."""
    out = subprocess.run([str(binary), str(table), str(episodes), repr(epsilon), str(int(make_rng(seed)[0]))],
                         check=True, capture_output=True, text=True).stdout.split()
    return int(out[0]), int(out[0]) / float(out[1])


def engine_run(episodes: int, exploration: int, param: float, seed: int) -> tuple[int, float]:
    """(steps, steps/s) of one run_episodes call from Q = 0 on Maze-v0."""
    t = PROBLEMS["maze"].tables(drifted=False)
    q = np.zeros(t.next_state.shape)
    model = empty_model(*q.shape)
    started = time.perf_counter()
    per_episode = run_episodes(q, model, t.table, exploration,
                               np.full(episodes, param), 0.01, 0.95, 10_000, make_rng(seed))
    seconds = time.perf_counter() - started
    return int(per_episode.sum()), per_episode.sum() / seconds


def best_of(runs: list[Callable[[], tuple[int, float]]]) -> list[tuple[int, float]]:
    """(steps, best steps/s of REPEATS) of each run, the runs taken in turn REPEATS times.

    In turn, so that a burst of load from other jobs on the shared cores slows both the
    engine and the C loop instead of biasing their ratio.
    """
    best = [(0, 0.0)] * len(runs)
    for _ in range(REPEATS):
        for i, run in enumerate(runs):
            steps, speed = run()
            best[i] = (steps, max(best[i][1], speed))
    return best


def run_steps(record: dict) -> int:
    return record["pretrain"]["learning_steps"] + sum(m["total_steps"] for m in record["methods"].values())


def many_runs(runs: int, jobs: int) -> tuple[int, float]:
    """(steps, steps/s) of whole protocol runs (both explorations) on ``jobs`` processes."""
    problem, protocol = PROBLEMS["maze"], Protocol()
    tasks = [(problem, protocol, e, 1, i) for e in ("epsilon_greedy", "softmax") for i in range(runs)]
    list(run_tasks(run_one, tasks[:jobs], jobs))  # start the workers, load the compiled code
    started = time.perf_counter()
    steps = sum(run_steps(r) for r in run_tasks(run_one, tasks, jobs))
    return steps, steps / (time.perf_counter() - started)


def full_reproduction(cold: bool) -> float:
    """Wall seconds of ``sb3-incrl reproduce maze`` with defaults, in a fresh process and folder."""
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ)
        if cold:
            env["NUMBA_CACHE_DIR"] = str(Path(tmp) / "numba-cache")
        started = time.perf_counter()
        subprocess.run([sys.executable, "-m", "sb3_incrl", "reproduce", "maze", "--out", str(Path(tmp) / "out"),
                        "--no-progress"], check=True, env=env, stdout=subprocess.DEVNULL)
        return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="skip the full reproduction")
    parser.add_argument("--runs", type=int, default=20, help="runs per exploration for the all-cores row")
    parser.add_argument("--publish", action="store_true", help="write docs/results/engine_speed.csv")
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        table = Path(tmp) / "maze.txt"
        write_table(table)
        compiler = shutil.which("cc") or shutil.which("gcc")
        binary = Path(tmp) / "qlearning_reference"
        if compiler:
            subprocess.run([compiler, "-O3", "-o", str(binary), str(HERE / "qlearning_reference.c")], check=True)
        engine_run(1, EPSILON_GREEDY, 1.0, seed=3)  # load the compiled code outside the timings
        for label, episodes, epsilon in (("epsilon 1.0 (random walk), 200 episodes", 200, 1.0),
                                         ("epsilon 0.1 from Q = 0, 3000 episodes", 3000, 0.1)):
            runs = [partial(engine_run, episodes, EPSILON_GREEDY, epsilon, 3)]
            if compiler:
                runs.append(partial(c_run, binary, table, episodes, epsilon, 3))
            (steps, speed), *c_best = best_of(runs)
            if c_best:
                (c_steps, c_speed), = c_best
                assert c_steps == steps, f"the C loop took {c_steps} steps, the engine {steps}: not the same work"
                c_text = f"{c_speed / 1e6:.1f}"
            else:
                c_speed = DOCUMENTED_C_STEPS_PER_S[epsilon]
                c_text = f"{c_speed / 1e6:.0f} (documented)"
            rows.append((f"one run, 1 core: {label}", f"{steps:,}", f"{speed / 1e6:.1f}", c_text,
                         f"{speed / c_speed:.2f}"))
        (steps, speed), = best_of([partial(engine_run, 200, SOFTMAX, 1.0, 3)])
        rows.append(("one run, 1 core: softmax T = 1 from Q = 0, 200 episodes", f"{steps:,}", f"{speed / 1e6:.1f}",
                     "-", "-"))
    steps, speed = many_runs(args.runs, cores)
    rows.append((f"{2 * args.runs} protocol runs (both explorations), {cores} cores", f"{steps:,}",
                 f"{speed / 1e6:.1f}", "-", "-"))
    rows.insert(0, ("workload", "steps", "engine Msteps/s", "C -O3 Msteps/s", "engine / C"))
    for row in rows:
        print(" | ".join(row))
    if args.publish:
        print(f"wrote {publish_table('engine_speed', rows, HERE.parent / 'docs' / 'results')}; "
              "python scripts/tables.py publishes it")
    if not args.quick:
        cold, warm = full_reproduction(cold=True), full_reproduction(cold=False)
        print(f"\nfull `sb3-incrl reproduce maze` (defaults: 100 runs x 2 explorations x 3 methods, "
              f"pre-training included), {cores} cores: {cold:.1f} s with an empty numba cache "
              f"(compile included), {warm:.1f} s warm")


if __name__ == "__main__":
    main()
