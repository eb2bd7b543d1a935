"""Across tasks, per variant: interquartile mean (IQM), median and mean of normalised scores
(scores.py), with stratified-bootstrap confidence intervals as rliable draws them (Agarwal et al.,
2021).

- IQM: the mean of the middle 50% of all the variant's run scores, pooled over tasks (the 25%
  trimmed mean, ``rliable.metrics.aggregate_iqm``);
- median and mean: of the per-task mean scores (as rliable's aggregate_median / aggregate_mean).

The bootstrap resamples runs (seeds) within each task, independently per task (stratified by
task), so tasks may hold different numbers of seeds. A variant is aggregated over the tasks it
was run on: ``tasks`` says how many.

``improvement``: the probability that a run of one variant scores above a run of another on the
same task (ties count half), averaged over tasks, with a bootstrap CI that resamples each
variant's runs within each task independently (rliable's probability_of_improvement, which takes
equal run counts; this one takes any).

The bootstrap is arch's IndependentSamplesBootstrap, the class rliable's stratified bootstrap
builds on, called directly: rliable's draws its indices from NumPy's global random state and
ignores the one it is handed, so its intervals changed from one call to the next. Here each
variant (or pair) draws from its own generator, seeded by ``seed`` and its name, on its scores
sorted within each task: an interval depends only on that variant's scores, not on the other
variants in a report, the order its runs were found, or what ran before in the process.
"""

from __future__ import annotations

import zlib

import numpy as np
import pandas as pd
from arch.bootstrap import IndependentSamplesBootstrap
from rliable import metrics

STATISTICS = ("iqm", "median", "mean")


def _interval_estimates(score_dict: dict, statistic, reps: int, confidence: float, seed: int):
    """``score_dict``: key -> score arrays, one per task [runs_k]. Point estimates of
    ``statistic`` and their percentile-bootstrap ``confidence`` intervals [2, ...] per key,
    resampling runs within each task."""
    points, intervals = {}, {}
    for key, tasks in score_dict.items():
        tasks = [np.sort(t) for t in tasks]  # the statistic ignores order; the resample then does too
        generator = np.random.default_rng([seed, zlib.crc32(key.encode())])
        bootstrap = IndependentSamplesBootstrap(*tasks, seed=generator)
        points[key] = statistic(*tasks)
        intervals[key] = bootstrap.conf_int(statistic, reps=reps, method="percentile", size=confidence)
    return points, intervals


def _statistics(*tasks: np.ndarray) -> np.ndarray:
    """Score arrays, one per task [runs_k] -> [IQM, median, mean]."""
    task_means = [t.mean() for t in tasks]
    return np.array([metrics.aggregate_iqm(np.concatenate(tasks)), np.median(task_means), np.mean(task_means)])


def aggregate(scores: pd.DataFrame, reps: int = 10_000, confidence: float = 0.95, seed: int = 0) -> pd.DataFrame:
    """``scores``: one row per run with task, variant, score (scores.normalize).

    Returns one row per variant: tasks, runs, and for each statistic its point estimate and the
    ``confidence`` interval, e.g. iqm, iqm_low, iqm_high.
    """
    by_variant = {
        variant: [task["score"].to_numpy(np.float64) for _, task in rows.groupby("task")]
        for variant, rows in scores.groupby("variant")
    }
    points, intervals = _interval_estimates(by_variant, _statistics, reps, confidence, seed)
    table = []
    for variant, tasks in by_variant.items():
        row = {"variant": variant, "tasks": len(tasks), "runs": sum(len(t) for t in tasks)}
        for k, name in enumerate(STATISTICS):
            row |= {
                name: points[variant][k],
                f"{name}_low": intervals[variant][0, k],
                f"{name}_high": intervals[variant][1, k],
            }
        table.append(row)
    return pd.DataFrame(table).set_index("variant")


def _improvement(*tasks: np.ndarray) -> float:
    """Score arrays, the first half x's tasks and the second half y's in the same order ->
    P(X > Y) averaged over tasks (the Mann-Whitney U statistic over the pairs, ties half)."""
    half = len(tasks) // 2
    probabilities = [
        np.mean((x[:, None] > y[None, :]) + 0.5 * (x[:, None] == y[None, :]))
        for x, y in zip(tasks[:half], tasks[half:])
    ]
    return float(np.mean(probabilities))


def improvement(
    scores: pd.DataFrame, x: str, y: str, reps: int = 10_000, confidence: float = 0.95, seed: int = 0
) -> dict:
    """P(variant ``x`` > variant ``y``) on the tasks both have rows for: point, low, high."""
    tasks = sorted(set(scores.loc[scores["variant"] == x, "task"]) & set(scores.loc[scores["variant"] == y, "task"]))
    if not tasks:
        raise ValueError(f"{x} and {y} share no task")
    arrays = [
        scores.loc[(scores["variant"] == v) & (scores["task"] == t), "score"].to_numpy(np.float64)
        for v in (x, y)
        for t in tasks
    ]
    points, intervals = _interval_estimates({"pair": arrays}, _improvement, reps, confidence, seed)
    low, high = np.ravel(intervals["pair"])  # [2, 1]: the interval of the one statistic
    return {"point": float(points["pair"]), "low": float(low), "high": float(high), "tasks": len(tasks)}
