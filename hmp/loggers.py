"""Optional metric sinks beside metrics.csv (which stays the source of truth): TensorBoard event
files and Weights & Biases, chosen with ``RunConfig.log`` (``hmp train --log tensorboard wandb``).

Each gets every evaluation row of metrics.csv at its ``env_steps``: every numeric column as a
scalar, and TensorBoard also the selector usage as a histogram over component indices. W&B runs
offline unless ``WANDB_MODE`` says otherwise, in ``<run>/wandb``, with the run's config. After a
resume the rows from the checkpoint on are sent again (TensorBoard then shows those steps twice;
the CSV is rewritten to hold each once).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from hmp.extras import require


def _scalars(row: dict) -> dict[str, float]:
    return {
        k: float(v)
        for k, v in row.items()
        if k != "env_steps" and isinstance(v, (int, float, np.number)) and math.isfinite(float(v))
    }


def _import(name: str):
    """The package of sink ``name``, or one line naming the pip install of its extra (named as the sink)."""
    return require(SINKS[name].PACKAGE, name, f"--log {name}")


def check_installed(names) -> None:
    """Fail before anything is written when a sink's extra is missing."""
    for name in names:
        _import(name)


class TensorBoard:
    """Event files in ``<run>/tensorboard``."""

    PACKAGE = "tensorboardX"

    def __init__(self, run: Path, config):
        self._writer = _import("tensorboard").SummaryWriter(str(Path(run) / "tensorboard"))

    def write(self, row: dict) -> None:
        step = int(row["env_steps"])
        for name, value in _scalars(row).items():
            self._writer.add_scalar(name, value, step)
        for measure in ("eval_usage", "train_usage", "train_resp"):
            usage = [row[f"{measure}_{i}"] for i in range(len(row)) if f"{measure}_{i}" in row]
            if usage and all(math.isfinite(u) for u in usage):  # one bucket per component
                counts = np.asarray(usage, np.float64)
                index = np.arange(len(counts), dtype=np.float64)
                self._writer.add_histogram_raw(
                    measure,
                    min=0.0,
                    max=float(len(counts) - 1),
                    num=float(counts.sum()),
                    sum=float(index @ counts),
                    sum_squares=float(index**2 @ counts),
                    bucket_limits=(index + 0.5).tolist(),
                    bucket_counts=counts.tolist(),
                    global_step=step,
                )
        self._writer.flush()  # evaluations are rare: nothing waits in a buffer when the run stops

    def close(self) -> None:
        self._writer.close()


class WandB:
    """A W&B run in ``<run>/wandb``, offline by default, with the config as the run's config."""

    PACKAGE = "wandb"

    def __init__(self, run: Path, config):
        from hmp.config import to_dict

        wandb = _import("wandb")
        self._run = wandb.init(
            project=os.environ.get("WANDB_PROJECT", "hmp"),
            dir=str(run),
            name=f"{Path(run).name}",
            config=to_dict(config),
            mode=os.environ.get("WANDB_MODE", "offline"),
            reinit="create_new",
        )

    def write(self, row: dict) -> None:
        self._run.log(_scalars(row), step=int(row["env_steps"]))

    def close(self) -> None:
        self._run.finish()


# The sinks by the name RunConfig.log and ``hmp train --log`` give them.
SINKS = {"tensorboard": TensorBoard, "wandb": WandB}
LOGGERS = tuple(SINKS)


def open_loggers(names, run: Path, config) -> list:
    """The sinks named in ``names`` (each of LOGGERS), opened for the run folder ``run``."""
    return [SINKS[name](Path(run), config) for name in names]
