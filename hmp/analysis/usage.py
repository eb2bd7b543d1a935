"""Selector usage and responsibilities over training, per component, mean over seeds.

Four measures from metrics.csv: ``eval_usage_i``, the share of evaluation steps on which
component i acted (by the run's ``eval_action`` rule: the most probable component, or the critic's
pick); ``train_usage_i``, the mean selector probability of component
i in the learner's batch; ``train_resp_i``, its responsibility, the share of the E-step weight
that the M-step attributes to it; and ``train_self_i``, the share of its own samples it is
credited with (drawn as lines: the shares do not add up). A variant gets one panel per measure
its rows have: the learner columns are absent or empty before learning starts (a short run may
have none), and runs older than the responsibilities have no ``train_resp`` columns.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from hmp.analysis.plotting import component_colors, plt, save
from hmp.analysis.runs import Run, by_variant
from hmp.run_dir import slug

MEASURES = {
    "eval_usage": "acting in evaluation (the eval_action rule's pick)",
    "train_usage": "mean selector probability (training)",
    "train_resp": "responsibility: share of the M-step's weight (training)",
    "train_self": "own-sample share: credit for its own samples (training)",
}
STACKED = ("eval_usage", "train_usage", "train_resp")  # shares that add up to 1 over components


def mean_usage(metrics: pd.DataFrame, task: str, variant: str, measure: str, components: int) -> pd.DataFrame:
    """[env_steps x components]: ``<measure>_i`` averaged over seeds; steps with no value dropped."""
    rows = metrics[(metrics["task"] == task) & (metrics["variant"] == variant)]
    columns = [f"{measure}_{i}" for i in range(components)]
    missing = [c for c in columns if c not in rows.columns]
    if missing:
        raise ValueError(f"{variant} on {task}: metrics have no {missing[0]} column")
    return rows.groupby("env_steps", sort=True)[columns].mean().dropna(how="all")


def usage_stem(task: str, variant: str) -> str:
    """The file name, without ``.png``, of a task and variant's usage figure."""
    return f"usage_{slug(task)}_{slug(variant)}"


def plot_usage(
    metrics: pd.DataFrame, runs: list[Run], out: Path, suffixes: dict[tuple[str, str], str] | None = None
) -> dict[tuple[str, str], Path]:
    """One PNG per task and variant with more than one component, ``usage_<task>_<variant>.png``
    (``suffixes[task, variant]`` added before ``.png`` where given): stacked usage per measure,
    components labelled by index and kind. Returns (task, variant) -> path."""
    paths, suffixes = {}, suffixes or {}
    for (task, variant), group in by_variant(runs).items():
        labels = group[0].labels
        if len(labels) < 2:
            continue
        rows = metrics[(metrics["task"] == task) & (metrics["variant"] == variant)]
        measures = {m: t for m, t in MEASURES.items() if f"{m}_0" in rows and rows[f"{m}_0"].notna().any()}
        fig, axes = plt.subplots(len(measures), 1, figsize=(8, 2.5 * len(measures)), sharex=True, squeeze=False)
        axes = axes[:, 0]
        for ax, (measure, title) in zip(axes, measures.items()):
            usage = mean_usage(metrics, task, variant, measure, len(labels))
            if measure in STACKED:
                ax.stackplot(usage.index, usage.to_numpy().T, labels=labels, colors=component_colors(len(labels)))
            else:
                for values, label, color in zip(usage.to_numpy().T, labels, component_colors(len(labels))):
                    ax.plot(usage.index, values, label=label, color=color)
            ax.set(ylabel="share", ylim=(0, 1 if measure in STACKED else 1.05), title=title)
        axes[0].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1))
        axes[-1].set_xlabel("environment steps")
        fig.suptitle(f"{variant} on {task}: selector usage and responsibilities, mean over seeds")
        paths[task, variant] = save(fig, out / f"{usage_stem(task, variant)}{suffixes.get((task, variant), '')}.png")
    return paths
