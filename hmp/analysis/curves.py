"""Learning curves: evaluation return against environment steps, mean +- std over seeds.

The std is numpy's default (ddof=0, the population std), as ``hmp eval`` reports it. Seeds that
stopped early leave the later points to the seeds that went on: ``seeds`` counts them.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from hmp.analysis.plotting import component_colors, plt, save
from hmp.run_dir import slug


def curve_stats(metrics: pd.DataFrame) -> pd.DataFrame:
    """One row per task, variant and env_steps: mean, std and seeds of eval_return."""
    grouped = metrics.groupby(["task", "variant", "env_steps"], sort=True)["eval_return"]
    return pd.DataFrame({"mean": grouped.mean(), "std": grouped.std(ddof=0), "seeds": grouped.count()}).reset_index()


def draw_curves(ax, rows: pd.DataFrame, title: str, colors: dict | None = None) -> None:
    """On ``ax``, one task's ``curve_stats`` rows: a line and a +- std band per variant, labelled
    with its seeds; ``colors``: variant -> colour, in the order to draw them (default: by name,
    matplotlib's cycle)."""
    colors = colors or {}
    groups = dict(list(rows.groupby("variant")))
    for variant in [v for v in colors if v in groups] + [v for v in groups if v not in colors]:
        curve = groups[variant]
        (line,) = ax.plot(
            curve["env_steps"], curve["mean"], label=f"{variant} (n={curve['seeds'].max()})", color=colors.get(variant)
        )
        ax.fill_between(
            curve["env_steps"],
            curve["mean"] - curve["std"],
            curve["mean"] + curve["std"],
            color=line.get_color(),
            alpha=0.2,
        )
    ax.set(xlabel="environment steps", ylabel="evaluation return", title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def plot_curves(metrics: pd.DataFrame, out: Path) -> dict[str, Path]:
    """One PNG per task, ``curves_<task>.png``. Returns task -> path."""
    paths = {}
    for task, rows in curve_stats(metrics).groupby("task"):
        fig, ax = plt.subplots(figsize=(6, 4))
        draw_curves(ax, rows, f"{task}: mean ± std over seeds")
        paths[task] = save(fig, out / f"curves_{slug(task)}.png")
    return paths


def plot_panels(metrics: pd.DataFrame, path: Path, title: str, variants: list[str]) -> Path:
    """One PNG with a panel per task, as the paper draws a figure: every variant in the same colour
    in every panel, ``variants`` first in their order."""
    stats = curve_stats(metrics).groupby("task")
    names = variants + sorted(set(metrics["variant"]) - set(variants))
    colors = dict(zip(names, component_colors(len(names))))
    fig, axes = plt.subplots(1, len(stats), figsize=(max(5 * len(stats), 9), 4.2), squeeze=False)
    for ax, (task, rows) in zip(axes[0], stats):
        draw_curves(ax, rows, task, colors)
    fig.suptitle(f"{title} (mean ± std over seeds)", fontsize=10)
    return save(fig, path)
