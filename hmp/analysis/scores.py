"""Final returns per run, and scores normalised per task so that tasks can be aggregated.

Final return: the mean evaluation return over a run's last ``last_k`` evaluations (default 1,
the final evaluation; a larger k smooths evaluation noise).

Normalisation, per task:
- families whose reward lies in [0, 1] per environment step (dmc, anymal): divided by the
  known maximum, the episode length in environment steps (1000 for the Control Suite);
- other families (gym, metaworld): divided by the best variant's mean final return on that task,
  so that the best variant scores 1 (a relative score: it changes with the variants compared).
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
    return pd.DataFrame({"final_return": grouped[column].mean(),
                         "env_steps": grouped["env_steps"].max()}).reset_index()


def known_maxima(runs: list[Run]) -> dict[str, float | None]:
    """task -> its maximum return where the family's reward is in [0, 1] per step, else None."""
    return {r.task: float(r.env_spec["episode_steps"]) if r.task.partition(":")[0] in UNIT_REWARD_FAMILIES
            else None for r in runs}


def normalize(final: pd.DataFrame, maxima: dict[str, float | None]) -> tuple[pd.DataFrame, dict[str, str]]:
    """Add a ``score`` column to ``final_returns``' frame (see the module docstring).

    Returns the frame and, per task, how it was normalised (for the report). A task without a
    known maximum whose best variant's mean final return is <= 0 cannot be normalised: ValueError.
    """
    divisors, basis = {}, {}
    for task, rows in final.groupby("task"):
        if maxima.get(task) is not None:
            divisors[task], basis[task] = maxima[task], f"known maximum {maxima[task]:g}"
            continue
        means = rows.groupby("variant")["final_return"].mean()
        if not means.max() > 0:
            raise ValueError(f"cannot normalise {task}: no known maximum and the best mean final return is "
                             f"{means.max():g} <= 0")
        divisors[task], basis[task] = float(means.max()), f"best variant {means.idxmax()} ({means.max():.1f})"
    scores = final.assign(score=final["final_return"] / final["task"].map(divisors).astype(np.float64))
    return scores, basis
