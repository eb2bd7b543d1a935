"""Final returns per run, and scores normalised per task so that tasks can be aggregated.

Final return: the mean evaluation return over a run's last ``last_k`` evaluations (default 1,
the final evaluation; a larger k smooths evaluation noise).

Normalisation, per task, for the aggregates over tasks (the curves and tables need none):
- given on the command line (``hmp report --normalise TASK=LOW,HIGH``): (return - LOW) / (HIGH - LOW);
- families whose reward lies in [0, 1] per environment step (dmc, anymal): divided by the
  known maximum, the episode length in environment steps (1000 for the Control Suite);
- other families (gym, metaworld, your own): divided by the best variant's mean final return on
  that task, so that the best variant scores 1 (a relative score: it changes with the variants
  compared), where that return is > 0. Where it is not (Pendulum's returns are all negative) the
  task has no score (NaN) and stays out of the aggregates until a normalisation is given.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from hmp.analysis.runs import KEYS, Run

UNIT_REWARD_FAMILIES = ("dmc", "anymal")


def final_returns(metrics: pd.DataFrame, last_k: int = 1, column: str = "eval_return") -> pd.DataFrame:
    """One row per run: task, variant, seed, final_return (of ``column``: the deterministic return,
    or ``eval_return_sample``), env_steps (of its last evaluation)."""
    if last_k < 1:
        raise ValueError(f"last_k must be >= 1, got {last_k}")
    last = metrics.sort_values(KEYS + ["env_steps"]).groupby(KEYS, sort=True).tail(last_k)
    grouped = last.groupby(KEYS, sort=True)
    return pd.DataFrame({"final_return": grouped[column].mean(), "env_steps": grouped["env_steps"].max()}).reset_index()


def known_maxima(runs: list[Run]) -> dict[str, float | None]:
    """task -> its maximum return where the family's reward is in [0, 1] per step, else None."""
    return {
        r.task: float(r.env_spec["episode_steps"]) if r.task.partition(":")[0] in UNIT_REWARD_FAMILIES else None
        for r in runs
    }


def normalize(
    final: pd.DataFrame, maxima: dict[str, float | None], given: dict[str, tuple[float, float]] | None = None
) -> tuple[pd.DataFrame, dict[str, str]]:
    """Add a ``score`` column to ``final_returns``' frame (see the module docstring); ``given``:
    task -> (low, high) from ``--normalise``.

    Returns the frame and, per task, how it was normalised (for the report). A task that cannot
    be normalised has NaN scores, and its basis says why.
    """
    given = given or {}
    lows, divisors, basis = {}, {}, {}
    for task, rows in final.groupby("task"):
        means = rows.groupby("variant")["final_return"].mean()
        if task in given:
            low, high = given[task]
            lows[task], divisors[task], basis[task] = low, high - low, f"given: {low:g} to {high:g}"
        elif maxima.get(task) is not None:
            divisors[task], basis[task] = maxima[task], f"known maximum {maxima[task]:g}"
        elif means.max() > 0:
            divisors[task], basis[task] = float(means.max()), f"best variant {means.idxmax()} ({means.max():.1f})"
        else:
            divisors[task], basis[task] = (
                np.nan,
                (
                    f"none (no known maximum, and the best mean final return is "
                    f"{means.max():g} <= 0; give --normalise {task}=LOW,HIGH)"
                ),
            )
    low = final["task"].map(lambda task: lows.get(task, 0.0)).astype(np.float64)
    scores = final.assign(score=(final["final_return"] - low) / final["task"].map(divisors).astype(np.float64))
    return scores, basis


def parse_normalise(items: list[str], tasks) -> dict[str, tuple[float, float]]:
    """``["TASK=LOW,HIGH", ...]`` (``hmp report --normalise``) -> task -> (low, high); ValueError
    naming the item for a malformed one, a task not among ``tasks`` or LOW >= HIGH."""
    given = {}
    for item in items:
        task, _, bounds = item.rpartition("=")
        try:
            low, high = (float(x) for x in bounds.split(","))
        except ValueError:
            raise ValueError(f"--normalise {item!r}: expected TASK=LOW,HIGH, e.g. gym:Pendulum-v1=-1500,0") from None
        if task not in tasks:
            raise ValueError(f"--normalise {item!r}: no task {task!r} here; tasks: {', '.join(sorted(tasks))}")
        if not (np.isfinite(low) and np.isfinite(high) and low < high):
            raise ValueError(f"--normalise {item!r}: LOW must be below HIGH, both finite")
        given[task] = (low, high)
    return given
