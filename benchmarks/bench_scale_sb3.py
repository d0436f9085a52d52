"""One local drift at up to 10^6 states, adapted to through ``model.learn`` (``IncrementalAdapt`` in place).

    python benchmarks/bench_scale_sb3.py                  # sizes 100, 300, 1000 (a process each)
    python benchmarks/bench_scale_sb3.py --sizes 300
    python benchmarks/bench_scale_sb3.py --memory 1000    # where the default's memory goes (Linux)

The counterpart of ``bench_scale.py`` on SB3's loop: a ``TabularQ`` on ``LargeGrid`` (warehouse)
at size x size cells, well-learned without pre-training (Q of value iteration, a model of every
pair: ``solve_table``, ``model_of_table``; its route's Q-values raised by one ulp, so that ties
among equally short routes do not move it), greedy (epsilon 0); an obstacle appears in the middle
of its route at step 1, so its first step into it is the surprise. ``IncrementalAdapt`` with the
exact test (the model records each pair once, so the automatic test would read the departure as
a sign of a stochastic world) and four strategies: no detector and ``local-route``, each with the
neighbourhood update (gamma 0.99, theta 1e-12, as in ``bench_scale.py``), ``default``, the
detector and update of ``IncrementalAdapt()`` as they come (``Route()``, ``Sweep(continual=True, optimism=3e-3)``:
theta 1e-3 or rtol 1e-3 of the value where that is smaller, Q swept to the record's values when
learning starts, not counted in the change's time), and the same with theta 1e-3 alone (``rtol=inf``,
the former default: rewards 100 and gamma 0.99 make values far from the goal smaller than 1e-3).
Each adapts in place with its kept predecessor index; a detector explores a second env with the same
drift (``detector_env``).
Per size: the change's ``adapt_seconds`` (what ``IncrementalAdapt.adapt`` spent: detection,
newest model, neighbourhood, sweep), the CPU time of the callback's step at the change (``adapt CPU
ms``: the same work and the step's judgement, as CPU time), its pairs and backups, whether the greedy route is optimal
afterwards, and the process's peak RSS up to the end of ``learn`` (the check afterwards solves the
new table, which the SB3 path does not). Writes ``docs/results/scale_sb3.csv`` and ``.json``.

``--memory SIZE`` runs the default once at that size and writes where its memory goes: the process's
RSS and peak after each step of the set-up and of ``learn`` (``scale_sb3_steps.csv``), and each large
array alive at the end of ``learn`` with its size and the part of it that is resident, read from
``/proc/self/pagemap`` (``scale_sb3_memory.csv``; a page never written is not resident).
"""

from __future__ import annotations

import argparse
import csv
import json
import resource
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import ExactTest, Local, Neighbourhood, NoDetector, Route, Strategy, Sweep
from sb3_incrl.envs import greedy_path
from sb3_incrl.envs.large import LargeGrid, model_of_table, solve_table
from sb3_incrl.experiments.results import publish_table
from sb3_incrl.jsonio import write_json_atomic

from bench_scale import peak_rss_mib, run_in_own_process

ROOT = Path(__file__).resolve().parent.parent
GAMMA, THETA = 0.99, 1e-12
#: (detector, update) per row; "default" is IncrementalAdapt()'s (Route(), Sweep(continual=True, optimism=3e-3)) as it comes
STRATEGIES = {
    "none": (NoDetector(), Neighbourhood(theta=THETA)),
    "local-route": (Local(1) >> Route(max_steps=10_000), Neighbourhood(theta=THETA)),
    "default": (Strategy.default().detector, Strategy.default().update),
    "default, theta alone": (Strategy.default().detector, Sweep(rtol=float("inf"), continual=True)),
}


class StopAfterChange(BaseCallback):
    """Stops learning at the step after the first change was adapted to."""

    def __init__(self, adapt: IncrementalAdapt) -> None:
        super().__init__()
        self.adapt = adapt

    def _on_step(self) -> bool:
        return not self.adapt.history


class CpuClock(BaseCallback):
    """The process's CPU time at each step; one before and one after ``IncrementalAdapt`` in the callback list
    give the CPU time of its step (at the change: the adaptation), which other jobs on the machine do not inflate."""

    def __init__(self) -> None:
        super().__init__()
        self.seconds = 0.0

    def _on_step(self) -> bool:
        self.seconds = time.process_time()
        return True


class DriftAtFirstStep(gym.Wrapper):
    """Puts an obstacle at ``cell`` before the first step (no info key: only a surprise can find it)."""

    def __init__(self, env: gym.Env, cell: tuple[int, int]) -> None:
        super().__init__(env)
        self.cell, self.done = cell, False

    def step(self, action):
        if not self.done:
            self.env.unwrapped.add_obstacle(self.cell)
            self.done = True
        return self.env.step(action)


def status_mib() -> tuple[float, float]:
    """The process's (RSS, peak RSS) in MiB now, from /proc/self/status."""
    fields = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines() if ":" in line)
    return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024


def resident_mib(array: np.ndarray) -> float:
    """How much of ``array``'s memory is resident: its pages present and mapped by this process alone in
    /proc/self/pagemap (bits 63 and 56; a page read but never written maps the OS's shared zero page: not counted)."""
    page = resource.getpagesize()
    address = array.__array_interface__["data"][0]
    first, last = address // page, (address + max(array.nbytes, 1) - 1) // page
    with open("/proc/self/pagemap", "rb") as f:
        f.seek(first * 8)
        entries = np.frombuffer(f.read((last - first + 1) * 8), np.uint64)
    own = (entries >> np.uint64(63)) & (entries >> np.uint64(56)) & np.uint64(1)
    return int(own.sum()) * page / 2**20


class Steps:
    """RSS after each named step (``mark``), for ``--memory``; a no-op without ``rows``."""

    def __init__(self, rows: list | None = None) -> None:
        self.rows, self.last = rows, 0.0

    def mark(self, step: str) -> None:
        if self.rows is None:
            return
        rss, peak = status_mib()
        self.rows.append({"step": step, "rss_mib": rss, "added_mib": rss - self.last, "peak_mib": peak})
        self.last = rss


class StepsInLearn(BaseCallback):
    """Marks the end of ``learn``'s set-up (the callback's index, scratch and first sweep) and the change's step."""

    def __init__(self, steps: Steps, adapt: IncrementalAdapt) -> None:
        super().__init__()
        self.steps, self.adapt = steps, adapt

    def _on_training_start(self) -> None:
        self.steps.mark("learn starts: IncrementalAdapt's predecessor index, scratch model, first sweep")

    def _on_step(self) -> bool:
        if self.adapt.history:
            self.steps.mark("the step that met the obstacle (put in at the first step), adapted to")
        return True


def arrays_alive(env: LargeGrid, detector_env: LargeGrid | None, model: TabularQ, adapt: IncrementalAdapt) -> list:
    """Every array of 1 MiB or more that the set-up and ``learn`` leave alive, with its owner and resident part."""
    owners = [("training LargeGrid", {name: getattr(env, name) for name in ("_next_state", "_reward", "_terminal", "_walls")})]
    if detector_env is not None:
        owners.append(("detector LargeGrid", {name: getattr(detector_env, name) for name in ("_next_state", "_reward", "_terminal", "_walls")}))
    owners += [("TabularQ", {"Q": model.q_table}), ("model", model.env_model.arrays._asdict())]
    if adapt._index is not None:
        owners.append(("predecessor index", adapt._index._asdict()))
    if adapt._observed is not None:
        owners.append(("detector scratch model", {**adapt._observed._asdict(), "drift mask": adapt._drift}))
    if adapt._q_plus is not None and adapt._last is not None:  # the default's optimism
        owners.append(("optimism", {"raised Q (the learner acts on it)": adapt._q_plus, "wait times": adapt._last}))
    pairs = model.q_table.size
    return [{"owner": owner, "array": name, "dtype": str(array.dtype), "bytes_per_pair": array.nbytes / pairs,
             "mib": array.nbytes / 2**20, "resident_mib": resident_mib(array)}
            for owner, arrays in owners for name, array in arrays.items() if array.nbytes >= 2**20]


def measure(size: int, detector: str, memory: dict | None = None) -> dict:
    marks = Steps(None if memory is None else memory.setdefault("steps", []))
    marks.mark("before the world: Python, torch, SB3 and numba's compiled code (after a 31 x 31 run)")
    env = LargeGrid(size=size, seed=0)
    marks.mark("training LargeGrid")
    table = env.table()
    q = solve_table(table, GAMMA)[0]
    route = greedy_path(table.next_state, table.terminal, q, table.start, 4 * size * size)
    steps = np.array(route[:-1])
    q[steps, q[steps].argmax(axis=1)] = np.nextafter(q[steps, q[steps].argmax(axis=1)], np.inf)  # ties: this route
    cell = env.state_to_cell(route[len(route) // 2])
    marks.mark("the bench's solved Q (solve_table) and route (greedy_path)")
    model = TabularQ("TabularPolicy", gym.wrappers.TimeLimit(DriftAtFirstStep(env, cell), 10 * size * size),
                     gamma=GAMMA, exploration_initial_eps=0.0, exploration_final_eps=0.0, seed=0)
    model.q_table[:] = q
    marks.mark("TabularQ (an empty model), its Q set to the solved one")
    model.env_model.arrays = model_of_table(table)
    del table, q
    marks.mark("its model replaced by model_of_table's (every pair, one slot), the solved Q dropped")
    detector_env = None
    if detector != "none":
        detector_env = LargeGrid(size=size, seed=0)
        detector_env.add_obstacle(cell)
        marks.mark("detector LargeGrid, with the obstacle")
    detector_of, update = STRATEGIES[detector]
    adapt = IncrementalAdapt(test=ExactTest(), detector=detector_of, update=update, detector_env=detector_env)
    before, after = CpuClock(), CpuClock()
    started = time.perf_counter()
    in_learn = [] if memory is None else [StepsInLearn(marks, adapt)]
    model.learn(4 * size * size, callback=[before, adapt, after, *in_learn, StopAfterChange(adapt)])
    seconds = time.perf_counter() - started
    rss = peak_rss_mib()  # before the check below, which solves the new table (not part of the SB3 path)
    if memory is not None:
        memory["arrays"] = arrays_alive(env, detector_env, model, adapt)
    record = adapt.history[0]
    new_table = env.table()
    _, v_new = solve_table(new_table, GAMMA)
    path = greedy_path(new_table.next_state, new_table.terminal, model.q_table, new_table.start, 4 * size * size)
    last = path[-2]
    optimal = bool(new_table.terminal[last, model.q_table[last].argmax()]) and bool(
        np.isclose(100.0 * GAMMA ** (len(path) - 2), v_new[new_table.start], rtol=1e-9))
    return {"size": size, "states": size * size, "detector": detector, "adapt_seconds": record["adapt_seconds"],
            "adapt_cpu_seconds": after.seconds - before.seconds,
            "detector_steps": record["detector_steps"], "drift_pairs": record["drift_pairs"],
            "neighbourhood_pairs": record["neighbourhood_pairs"], "sweep_backups": record["sweep_backups"],
            "route_optimal": optimal, "learn_seconds": seconds, "peak_rss_mib": rss}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 1000])
    parser.add_argument("--memory", type=int, metavar="SIZE", help="where the default's memory goes at SIZE")
    parser.add_argument("--one", nargs=2, help=argparse.SUPPRESS)  # SIZE DETECTOR in this process
    args = parser.parse_args()
    if args.one is not None:
        measure(31, args.one[1])  # load every compiled function once, so no timing includes numba's cache
        print(json.dumps(measure(int(args.one[0]), args.one[1])))
        return
    if args.memory is not None:
        write_memory(args.memory)
        return
    results = []
    for size in args.sizes:
        for detector in STRATEGIES:
            results.append(run_in_own_process(__file__, str(size), detector))
            print(results[-1], flush=True)
    rows = [["states", "detector", "detector steps", "drift pairs", "neighbourhood pairs", "sweep backups",
             "adapt ms", "adapt CPU ms", "route optimal after", "peak RSS MiB"]]
    for r in results:
        rows.append([f"{r['states']:,}", r["detector"], f"{r['detector_steps']:,}", str(r["drift_pairs"]),
                     f"{r['neighbourhood_pairs']:,}", f"{r['sweep_backups']:,}", f"{1000 * r['adapt_seconds']:.1f}",
                     f"{1000 * r['adapt_cpu_seconds']:.1f}", "yes" if r["route_optimal"] else "no", f"{r['peak_rss_mib']:.0f}"])
    print("\n".join(" | ".join(row) for row in rows))
    out = ROOT / "docs" / "results"
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "scale_sb3.json", results)
    with open(out / "scale_sb3.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)


def write_memory(size: int) -> None:
    """``--memory``: the default's steps and arrays at ``size`` (this process, after the same warm-up as a row)."""
    measure(31, "default")
    memory: dict = {}
    result = measure(size, "default", memory)
    steps = [["step", "RSS MiB", "added MiB", "peak RSS MiB"]]
    steps += [[r["step"], f"{r['rss_mib']:.0f}", f"{r['added_mib']:+.0f}", f"{r['peak_mib']:.0f}"] for r in memory["steps"]]
    arrays = [["owner", "array", "dtype", "bytes per pair", "MiB", "resident MiB"]]
    arrays += [[r["owner"], r["array"], r["dtype"], f"{r['bytes_per_pair']:.2f}", f"{r['mib']:.1f}", f"{r['resident_mib']:.1f}"]
               for r in memory["arrays"]]
    arrays.append(["all of them", "", "", f"{sum(r['bytes_per_pair'] for r in memory['arrays']):.2f}",
                   f"{sum(r['mib'] for r in memory['arrays']):.1f}", f"{sum(r['resident_mib'] for r in memory['arrays']):.1f}"])
    print("\n".join(" | ".join(row) for row in steps + arrays))
    print(f"states {result['states']:,}: peak RSS {result['peak_rss_mib']:.0f} MiB, the change {1000 * result['adapt_cpu_seconds']:.1f} ms CPU")
    out = ROOT / "docs" / "results"
    write_json_atomic(out / "scale_sb3_memory.json", {"size": size, "result": result, **memory})
    publish_table("scale_sb3_steps", steps, out)
    publish_table("scale_sb3_memory", arrays, out)


if __name__ == "__main__":
    main()
