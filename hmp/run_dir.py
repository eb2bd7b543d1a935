"""The run folder: resolved config, metrics CSVs, learning-curve plot, parameters.

    config.json      the full resolved RunConfig plus the environment spec
    metrics.csv      one row per evaluation (env_steps, eval_return, usage, losses, duals, ...)
    learning_curve.png
    params.msgpack   final target policy and critic (what `hmp eval` loads)
    checkpoint.msgpack  everything needed to continue the run (hmp/checkpoint.py)
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import re
from pathlib import Path

import flax.serialization

from hmp.config import RunConfig, from_dict, to_dict

CONFIG, METRICS, CURVE, PARAMS = "config.json", "metrics.csv", "learning_curve.png", "params.msgpack"
CHECKPOINT = "checkpoint.msgpack"


def slug(name: str) -> str:
    """A name as a file or folder name part: "dmc:cartpole-swingup" -> "dmc-cartpole-swingup"."""
    return re.sub(r"[^A-Za-z0-9._-]", "-", name)


def atomic_write(path: Path, data: bytes) -> None:
    """Write to a temporary file beside ``path``, fsync it and rename it into place: ``path`` holds
    either its old or its new contents, whenever the process dies."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if hasattr(os, "O_DIRECTORY"):  # make the rename itself durable (POSIX)
        fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


RUN_FILES = (CONFIG, METRICS, CURVE, PARAMS, CHECKPOINT)


def holds_run(run: Path) -> bool:
    return any((Path(run) / name).exists() for name in RUN_FILES)


def clear(run: Path) -> None:
    """Remove an earlier run's files, so that none of them is taken for the new run's."""
    for name in RUN_FILES:
        (Path(run) / name).unlink(missing_ok=True)


def write_config(run: Path, config: RunConfig, spec) -> None:
    data = {"run": to_dict(config), "env_spec": dataclasses.asdict(spec)}
    atomic_write(run / CONFIG, json.dumps(data, indent=2).encode())


def read_config(run: Path) -> tuple[RunConfig, dict]:
    path = Path(run) / CONFIG
    if not path.is_file():
        raise ValueError(f"{run} is not a run folder (no {CONFIG})")
    try:
        data = json.loads(path.read_text())
        return from_dict(RunConfig, data["run"]), data["env_spec"]
    except (json.JSONDecodeError, KeyError, TypeError) as error:
        raise ValueError(f"{path} is not a readable run config ({type(error).__name__}: {error})") from None


class MetricsWriter:
    """Writes rows to a CSV. Columns that appear later (training metrics start after the first
    evaluation) widen the header; the file is then rewritten atomically, empty cells for the past."""

    def __init__(self, path: Path, rows: list[dict] | None = None, loggers: list | None = None):
        """``rows``: those of a resumed run's checkpoint. The file is rewritten to hold exactly them
        (rows written after that checkpoint are dropped: the resumed run writes them again).
        ``loggers``: further sinks (hmp/loggers.py) that get every row written from now on."""
        self.path, self.fields, self.rows, self.loggers = path, [], [], list(loggers or [])
        for row in rows or []:
            self.rows.append(row)
            self.fields += [k for k in row if k not in self.fields]
        if self.rows:
            self._rewrite()
        elif rows is not None:
            path.unlink(missing_ok=True)

    def _rewrite(self) -> None:
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, self.fields)
        writer.writeheader()
        writer.writerows(self.rows)
        atomic_write(self.path, buffer.getvalue().encode())

    def write(self, row: dict) -> None:
        self.rows.append(row)
        widened = [k for k in row if k not in self.fields]
        self.fields += widened
        if widened or len(self.rows) == 1:
            self._rewrite()
        else:
            with open(self.path, "a", newline="") as f:
                csv.DictWriter(f, self.fields).writerow(row)
        for logger in self.loggers:
            logger.write(row)

    def close(self) -> None:
        for logger in self.loggers:
            logger.close()


def save_params(run: Path, policy, critic) -> None:
    atomic_write(run / PARAMS, flax.serialization.msgpack_serialize(
        {"policy": flax.serialization.to_state_dict(policy), "critic": flax.serialization.to_state_dict(critic)}))


def load_params(run: Path) -> dict:
    path = Path(run) / PARAMS
    if not path.is_file():
        raise ValueError(f"{run} has no saved parameters ({PARAMS})")
    return flax.serialization.msgpack_restore(path.read_bytes())


def plot_curve(run: Path, rows: list[dict], title: str) -> None:
    """learning_curve.png, where matplotlib (the report extra) is installed; without it the run
    has no PNG, and metrics.csv holds the same numbers."""
    try:
        import matplotlib
    except ImportError:
        return
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    steps = [r["env_steps"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(steps, [r["eval_return"] for r in rows], marker="o")
    ax.fill_between(steps, [r["eval_return"] - r["eval_return_std"] for r in rows],
                    [r["eval_return"] + r["eval_return_std"] for r in rows], alpha=0.2)
    ax.set(xlabel="environment steps", ylabel="evaluation return", title=title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(run / CURVE, dpi=100)
    plt.close(fig)
