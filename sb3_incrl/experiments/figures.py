"""Figures in the style of the paper's Fig. 2 (learning steps of each episode after the drift),
and pictures of learned routes before and after the drift."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import matplotlib

matplotlib.use("Agg")  # files only: no display needed (CI, servers)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sb3_incrl.experiments.registry import method_label  # noqa: E402
from sb3_incrl.jsonio import atomic_path  # noqa: E402

#: episodes per point of the curves (the paper plots bins of 10 episodes)
BIN = 10
_STYLES = {"without": ("tab:red", "-"), "with": ("tab:blue", "--"), "incremental": ("tab:green", "-")}


def binned_means(steps: np.ndarray, bin_size: int = BIN) -> tuple[np.ndarray, np.ndarray]:
    """(last episode of each bin, mean steps per episode over runs and the bin's episodes)."""
    per_episode = steps.mean(axis=0)
    starts = np.arange(0, per_episode.size, bin_size)
    ends = np.minimum(starts + bin_size, per_episode.size)
    return ends, np.array([per_episode[a:b].mean() for a, b in zip(starts, ends)])


class Panel(NamedTuple):
    """One plot of learning curves: steps ``(runs, episodes)`` per method, the optimum, a title."""

    steps_by_method: Mapping[str, np.ndarray]
    optimal_steps: float
    title: str
    limit: np.ndarray | None = None  # expected steps per episode of the physical limit (benchmark)
    optimal_label: str | None = None  # what the optimum's line is called (default: the optimal path's length)


def _draw_panel(ax: plt.Axes, panel: Panel) -> None:
    """Log-scale steps per episode vs episodes, one line per method, the new optimum dotted."""
    for method, steps in panel.steps_by_method.items():
        x, y = binned_means(steps)
        color, style = _STYLES.get(method, (None, "-."))  # other methods: matplotlib's next colour
        ax.plot(x, y, style, color=color, label=method_label(method), linewidth=1.6)
    label = panel.optimal_label or (
        f"optimal path ({panel.optimal_steps:g} steps)"
        if float(panel.optimal_steps).is_integer()
        else f"optimal path (mean over robots: {panel.optimal_steps:.1f} steps)"
    )
    ax.axhline(panel.optimal_steps, color="grey", linestyle=":", linewidth=1, label=label)
    if panel.limit is not None:
        x, y = binned_means(panel.limit[None, :])
        ax.plot(x, y, color="black", linewidth=1, label="physical limit (Q* under the same exploration)")
    ax.set_yscale("log")
    ax.set_xlabel(f"episodes after the drift (means over bins of {BIN})")
    ax.set_ylabel("learning steps per episode")
    ax.set_title(panel.title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def _save(fig: plt.Figure, path: Path) -> None:
    """Write the figure under a temporary name, then rename: ``path`` is whole or absent."""
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)


def plot_learning_steps(
    steps_by_method: Mapping[str, np.ndarray], optimal_steps: float, title: str, path: Path
) -> None:
    """One panel of learning curves (the maze's figure per exploration)."""
    plot_panels([Panel(steps_by_method, optimal_steps, title)], path)


def plot_panels(panels: Sequence[Panel], path: Path) -> None:
    """Panels of learning curves side by side (the warehouse's figure per drift type: one per exploration)."""
    fig, axes = plt.subplots(1, len(panels), figsize=(6.4 * len(panels), 4.0), dpi=100, squeeze=False)
    for ax, panel in zip(axes[0], panels):
        _draw_panel(ax, panel)
    _save(fig, path)


def plot_pictures(rows: Sequence[Sequence[tuple[str, np.ndarray]]], title: str, path: Path) -> None:
    """A grid of RGB pictures (e.g. a layout with routes before and after the drift), each with its caption."""
    n_cols = max(len(row) for row in rows)
    fig, axes = plt.subplots(len(rows), n_cols, figsize=(2.6 * n_cols, 2.2 * len(rows) + 0.4), dpi=100, squeeze=False)
    for ax_row, row in zip(axes, rows):
        for ax in ax_row:
            ax.axis("off")
        for ax, (caption, image) in zip(ax_row, row):
            ax.imshow(image, interpolation="nearest")
            ax.set_title(caption, fontsize=8)
    fig.suptitle(title, fontsize=10)
    _save(fig, path)


def plot_ratios(ratios: Mapping[tuple[str, str], float], title: str, path: Path) -> None:
    """Grouped bars, log scale: a method's total interaction / the physical limit, per problem (1 = the limit)."""
    problems = list(dict.fromkeys(p for p, _ in ratios))
    methods = list(dict.fromkeys(m for _, m in ratios))
    width = 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(max(6.4, 1.4 * len(problems) * max(1, len(methods) / 3)), 4.0), dpi=100)
    for k, method in enumerate(methods):
        x = np.arange(len(problems)) + (k - (len(methods) - 1) / 2) * width
        ax.bar(
            x,
            [ratios.get((p, method), np.nan) for p in problems],
            width,
            label=method_label(method),
            color=_STYLES.get(method, (None,))[0],
        )
    ax.axhline(1.0, color="grey", linestyle=":", linewidth=1, label="physical limit")
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(problems)), problems, rotation=20, fontsize=8)
    ax.set_ylabel("total interaction / physical limit")
    ax.set_title(title, fontsize=10)
    ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.legend(fontsize=7)
    _save(fig, path)
