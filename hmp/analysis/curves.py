"""Learning curves: evaluation return against environment steps, mean +- std over seeds.

The std is numpy's default (ddof=0, the population std), as ``hmp eval`` reports it. Seeds that
stopped early leave the later points to the seeds that went on: ``seeds`` counts them.
"""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from hmp.analysis.plotting import plt, save
from hmp.run_dir import slug


def curve_stats(metrics: pd.DataFrame) -> pd.DataFrame:
    """One row per task, variant and env_steps: mean, std and seeds of eval_return."""
    grouped = metrics.groupby(["task", "variant", "env_steps"], sort=True)["eval_return"]
    return pd.DataFrame({"mean": grouped.mean(), "std": grouped.std(ddof=0),
                         "seeds": grouped.count()}).reset_index()


def plot_curves(metrics: pd.DataFrame, out: Path) -> dict[str, Path]:
    """One PNG per task, ``curves_<task>.png``: a line and a +- std band per variant. Returns
    task -> path."""
    paths = {}
    for task, rows in curve_stats(metrics).groupby("task"):
        fig, ax = plt.subplots(figsize=(6, 4))
        for variant, curve in rows.groupby("variant"):
            line, = ax.plot(curve["env_steps"], curve["mean"], label=f"{variant} (n={curve['seeds'].max()})")
            ax.fill_between(curve["env_steps"], curve["mean"] - curve["std"], curve["mean"] + curve["std"],
                            color=line.get_color(), alpha=0.2)
        ax.set(xlabel="environment steps", ylabel="evaluation return", title=f"{task}: mean ± std over seeds")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        paths[task] = save(fig, out / f"curves_{slug(task)}.png")
    return paths
