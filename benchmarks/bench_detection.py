"""The paper's detector with and without the stall rule: steps, coverage, drift pairs.

    python benchmarks/bench_detection.py            # ~1 min on 2 cores

The uniform detector-agent (Algorithm 1) walks at random until it has retaken rho of the recorded
pairs or its budget runs out; with the stall rule (``stall_factor=10``; the drivers' default 0 is the paper's rule) it also stops once
``stall_factor`` x c ln c steps (c: the pairs it has taken) bring no new pair. Cases, each over
``SEEDS`` seeds on the compiled table driver:

- LoCA phase 2 (4 x 25): a model of every pair under task A; the detector starts in the last column,
  from which only that column's 16 of the 400 pairs can be reached (rho = 0.95 is out of reach);
- Maze-v0 with the paper's obstacle, the authors' pre-training, rho = 0.95 (reached: the rule must
  change nothing) and rho = 1 (out of reach: three cells are sealed off).

Columns: mean detector steps, mean coverage N_e / N_sum, mean drift pairs found, runs stopped by the
stall rule. Writes ``docs/results/detection_stall.json`` (raw) and ``detection_stall.csv`` (the table).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import gymnasium as gym
import numpy as np

from sb3_incrl.core.detection import DetectionResult, detect_drift_on_table
from sb3_incrl.core.model import ModelArrays, empty_model
from sb3_incrl.core.qlearning import EPSILON_GREEDY, run_episodes
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.table import TransitionTable, transition_table
from sb3_incrl.envs.large import model_of_table
from sb3_incrl.envs.loca import TASK_REWARDS, loca_table
from sb3_incrl.jsonio import write_json_atomic

ROOT = Path(__file__).resolve().parent.parent
SEEDS = range(10)
BUDGET, EPISODE_CAP = 200_000, 10_000
#: the authors' pre-training schedule: epsilon 1 for 300 episodes, then to 0 over 600
PRETRAIN_EPSILONS = np.concatenate([np.ones(300), np.linspace(1.0, 0.0, 600), np.zeros(300)])


def loca_case() -> tuple[TransitionTable, ModelArrays]:
    a, b = (loca_table(25, 4, TASK_REWARDS[task]) for task in "AB")
    model = model_of_table(TransitionTable(a.next_state, a.reward, a.terminal, 12))
    return TransitionTable(b.next_state, b.reward, b.terminal, 24), model


def maze_case(episodes: int) -> tuple[TransitionTable, ModelArrays]:
    """Maze-v0 after ``episodes`` of the authors' pre-training (alpha 0.01), then the paper's obstacle."""
    env = gym.make("sb3_incrl/Maze-v0").unwrapped
    start = env.cell_to_state(env.start)
    before = transition_table(*env.transition_table(), start)
    q, model = np.zeros(before.next_state.shape), empty_model(*before.next_state.shape)
    run_episodes(q, model, before, EPSILON_GREEDY, PRETRAIN_EPSILONS[:episodes], 0.01, 0.95, 10_000, make_rng(0))
    env.add_obstacle((13, 10))
    return transition_table(*env.transition_table(), start), model


def detect(table: TransitionTable, model: ModelArrays, rho: float, seed: int, stall_factor: float) -> DetectionResult:
    return detect_drift_on_table(table, model, rho, BUDGET, EPISODE_CAP, 0.0, make_rng(seed), stall_factor=stall_factor)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results", help="folder of the results files")
    args = parser.parse_args()
    cases = {
        "LoCA phase 2 (start in the last column), rho 0.95": (*loca_case(), 0.95),
        "Maze-v0 paper obstacle, well-trained, rho 0.95": (*maze_case(1200), 0.95),
        "Maze-v0 paper obstacle, well-trained, rho 1": (*maze_case(1200), 1.0),
    }
    rows = []
    for name, (table, model, rho) in cases.items():
        for rule, factor in (("off (paper)", 0.0), ("on (stall_factor 10)", 10.0)):
            found = [detect(table, model, rho, seed, factor) for seed in SEEDS]
            row = {
                "case": name,
                "stall_rule": rule,
                "recorded_pairs": found[0].n_sum,
                "steps": float(np.mean([f.steps for f in found])),
                "coverage": float(np.mean([f.coverage for f in found])),
                "drift_pairs": float(np.mean([f.drift.sum() for f in found])),
                "stalled": int(sum(f.stalled for f in found)),
                "runs": len(found),
            }
            rows.append(row)
            print(
                f"{name[:60]:60s} {rule:21s} steps {row['steps']:>10,.0f} coverage {row['coverage']:.3f} "
                f"drift pairs {row['drift_pairs']:.1f} stalled {row['stalled']}/{row['runs']}",
                flush=True,
            )
    args.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out / "detection_stall.json", rows, indent=2)
    with open(args.out / "detection_stall.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            ["Case", "Stall rule", "Recorded pairs", "Detector steps", "Coverage", "Drift pairs", "Stalled"]
        )
        for r in rows:
            writer.writerow(
                [
                    r["case"],
                    r["stall_rule"],
                    f"{r['recorded_pairs']:,}",
                    f"{r['steps']:,.0f}",
                    f"{r['coverage']:.3f}",
                    f"{r['drift_pairs']:.1f}",
                    f"{r['stalled']}/{r['runs']}",
                ]
            )
    print(f"wrote {args.out / 'detection_stall.csv'}")


if __name__ == "__main__":
    main()
