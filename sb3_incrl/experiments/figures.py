"""Figures in the style of the paper's Fig. 2: learning steps of each episode after the drift."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display needed (CI, servers)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sb3_incrl.experiments.engine import METHOD_LABELS  # noqa: E402

#: episodes per point of the curves (the paper plots bins of 10 episodes)
BIN = 10
_STYLES = {"without": ("tab:red", "-"), "with": ("tab:blue", "--"), "incremental": ("tab:green", "-")}


def binned_means(steps: np.ndarray, bin_size: int = BIN) -> tuple[np.ndarray, np.ndarray]:
    """(last episode of each bin, mean steps per episode over runs and the bin's episodes)."""
    per_episode = steps.mean(axis=0)
    starts = np.arange(0, per_episode.size, bin_size)
    ends = np.minimum(starts + bin_size, per_episode.size)
    return ends, np.array([per_episode[a:b].mean() for a, b in zip(starts, ends)])


def plot_learning_steps(steps_by_method: Mapping[str, np.ndarray], optimal_steps: int, title: str,
                        path: Path) -> None:
    """Log-scale steps per episode vs episodes, one line per method, the new optimum dotted."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    for method, steps in steps_by_method.items():
        x, y = binned_means(steps)
        color, style = _STYLES[method]
        ax.plot(x, y, style, color=color, label=METHOD_LABELS[method], linewidth=1.6)
    ax.axhline(optimal_steps, color="grey", linestyle=":", linewidth=1, label=f"optimal path ({optimal_steps} steps)")
    ax.set_yscale("log")
    ax.set_xlabel(f"episodes after the drift (means over bins of {BIN})")
    ax.set_ylabel("learning steps per episode")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
