"""Across tasks, per variant: interquartile mean (IQM), median and mean of normalised scores
(scores.py), with stratified-bootstrap confidence intervals from rliable (Agarwal et al., 2021).

- IQM: the mean of the middle 50% of all the variant's run scores, pooled over tasks (the 25%
  trimmed mean, ``rliable.metrics.aggregate_iqm``);
- median and mean: of the per-task mean scores (as rliable's aggregate_median / aggregate_mean).

The bootstrap resamples runs (seeds) within each task, independently per task (stratified by
task), so tasks may hold different numbers of seeds. A variant is aggregated over the tasks it
was run on: ``tasks`` says how many.
"""
from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
from rliable import library, metrics

STATISTICS = ("iqm", "median", "mean")


def _statistics(*tasks: np.ndarray) -> np.ndarray:
    """Score arrays, one per task [runs_k] -> [IQM, median, mean]."""
    task_means = [t.mean() for t in tasks]
    return np.array([metrics.aggregate_iqm(np.concatenate(tasks)), np.median(task_means), np.mean(task_means)])


def aggregate(scores: pd.DataFrame, reps: int = 10_000, confidence: float = 0.95, seed: int = 0) -> pd.DataFrame:
    """``scores``: one row per run with task, variant, score (scores.normalize).

    Returns one row per variant: tasks, runs, and for each statistic its point estimate and the
    ``confidence`` interval, e.g. iqm, iqm_low, iqm_high.
    """
    by_variant = {variant: [task["score"].to_numpy(np.float64) for _, task in rows.groupby("task")]
                  for variant, rows in scores.groupby("variant")}
    with warnings.catch_warnings():  # rliable hands arch a RandomState, which arch now deprecates
        warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
        points, intervals = library.get_interval_estimates(
            by_variant, _statistics, reps=reps, confidence_interval_size=confidence,
            random_state=np.random.RandomState(seed))
    table = []
    for variant, tasks in by_variant.items():
        row = {"variant": variant, "tasks": len(tasks), "runs": sum(len(t) for t in tasks)}
        for k, name in enumerate(STATISTICS):
            row |= {name: points[variant][k], f"{name}_low": intervals[variant][0, k],
                    f"{name}_high": intervals[variant][1, k]}
        table.append(row)
    return pd.DataFrame(table).set_index("variant")
