"""What ``IncrementalAdapt`` adds to ``TabularQ.learn``'s per-step cost, counted in instructions.

    python benchmarks/bench_instructions.py [--worlds "Maze-v0" ...] [--steps 10000] [--jobs 2]

``bench_callback``'s ratios move by several points between runs on a shared machine (its plain
``learn`` on Maze-v0 read 9 us a step in one run and 18 us in another). An instruction count does not.
Each (world, variant) of ``bench_callback`` runs in its own process under valgrind's callgrind with
instrumentation off: it builds ``bench_callback``'s well-learned model, learns 1,000 steps, then turns
counting on (``callgrind_control -i on``), learns ``--steps`` steps and turns it off. The count over
``--steps`` is the variant's instructions per step; imports, pre-training and compiling are not counted
(two runs of the same variant agreed to 0.06 %).

An instruction is not a unit of time: a cache miss costs more than an add, and the slippery lake's
plans touch more memory than a quiet step. So this table is the yardstick for a change of code, and
``bench_callback`` is the one for time. Needs valgrind. Writes ``docs/results/callback_instructions.csv``.
"""

from __future__ import annotations

import argparse
import csv
import os
import re
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
#: steps learned before the counted ones (so that they start from a warm callback, its kernels compiled)
WARM_STEPS = 1_000
#: what runs on each world by default: plain learn, the default, and the paper's scheme (the slippery lake: the
#: default without its continual sweep instead, as in bench_callback)
WORLDS = ("Maze-v0", "generated corridor maze", "FrozenLake 8x8, slippery")


def variants_of(world: str) -> list[str]:
    """bench_callback's variants of ``world`` but the callback doing nothing (SB3's share: see its table)."""
    from bench_callback import WORLD_VARIANTS

    return [v for v in WORLD_VARIANTS[world] if v != "+ a callback doing nothing"]


def learn_in_child(world: str, variant: str, steps: int) -> None:
    """The child: bench_callback's well-learned model of ``world``, a copy learning ``WARM_STEPS`` steps with
    ``variant``'s callbacks, then ``steps`` steps counted (callgrind's instrumentation on for them only)."""
    from bench_callback import VARIANTS, copy_of, well_learned

    learner = copy_of(world, well_learned(world))
    callbacks = VARIANTS[variant]()
    learner.learn(WARM_STEPS, callback=callbacks, reset_num_timesteps=False)
    _count(True)
    learner.learn(steps, callback=callbacks, reset_num_timesteps=False)
    _count(False)


def _count(on: bool) -> None:
    """Turn callgrind's counting of this process on or off."""
    subprocess.run(["callgrind_control", "-i", "on" if on else "off", str(os.getpid())], check=True,
                   capture_output=True)  # fmt: skip


def per_step(world: str, variant: str, steps: int) -> float:
    """Instructions per step of ``variant``'s learn on ``world`` (one process under callgrind)."""
    command = ["valgrind", "--tool=callgrind", "--instr-atstart=no", "--callgrind-out-file=/dev/null"]
    child = [sys.executable, str(Path(__file__).resolve()), "--child", world, variant, str(steps)]
    env = {**os.environ, "PYTHONHASHSEED": "0", "PYTHONPATH": os.pathsep.join([str(HERE), str(ROOT)])}
    done = subprocess.run([*command, *child], capture_output=True, text=True, env=env)
    found = re.search(r"Collected\s*:\s*(\d+)", done.stderr)
    if done.returncode != 0 or found is None:
        raise RuntimeError(f"{world} / {variant} failed under valgrind:\n{done.stderr[-2000:]}")
    return int(found.group(1)) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", nargs="+", default=list(WORLDS), help="bench_callback worlds")
    parser.add_argument("--steps", type=int, default=10_000, help="steps counted per variant")
    parser.add_argument("--jobs", type=int, default=2, help="variants counted at once (a process each)")
    parser.add_argument("--child", nargs=3, metavar=("WORLD", "VARIANT", "STEPS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    sys.path.insert(0, str(HERE))  # bench_callback's worlds and variants
    if args.child:
        learn_in_child(args.child[0], args.child[1], int(args.child[2]))
        return
    if shutil.which("valgrind") is None or shutil.which("callgrind_control") is None:
        raise SystemExit("bench_instructions needs valgrind (apt install valgrind); bench_callback measures time")
    if args.steps < 1:
        raise SystemExit(f"--steps {args.steps} must be >= 1")
    from bench_callback import WORLD_VARIANTS

    worlds = args.worlds
    unknown = [w for w in worlds if w not in WORLD_VARIANTS]
    if unknown:
        raise SystemExit(f"unknown worlds {unknown}; allowed: {sorted(WORLD_VARIANTS)}")
    pairs = [(world, variant) for world in worlds for variant in variants_of(world)]
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        counts = dict(zip(pairs, pool.map(lambda p: per_step(*p, args.steps), pairs)))
    rows = [["world", "learn", "instructions per step", "over TabularQ.learn"]]
    for world, variant in pairs:
        plain, count = counts[(world, "TabularQ.learn")], counts[(world, variant)]
        over = "" if variant == "TabularQ.learn" else f"{100 * (count / plain - 1):+.1f} %"
        rows.append([world, variant, f"{count:,.0f}", over])
    out = ROOT / "docs" / "results" / "callback_instructions.csv"
    with out.open("w", newline="") as f:
        csv.writer(f).writerows(rows)
    print(f"{args.steps} counted steps a variant, instructions per step (valgrind callgrind)\n")
    for row in rows:
        print(" | ".join(row))
    print(f"\nwrote {out}; python scripts/tables.py publishes it")


if __name__ == "__main__":
    main()
