"""Find run folders and read their metrics into one tidy table.

A sweep is ``SWEEP/<task_slug>/<variant>/seed_<s>/`` with a run folder (hmp/run_dir.py) per
seed. Also accepted: a single run folder, or any folder holding run folders at any depth. A run's
task and seed come from its config.json; its variant is the name of the folder above
``seed_<s>``, or the config's preset where the run folder is not named ``seed_<s>``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
from pathlib import Path

import pandas as pd

from hmp import run_dir
from hmp.config import RunConfig

KEYS = ["task", "variant", "seed"]


@dataclasses.dataclass(frozen=True)
class Run:
    path: Path
    task: str  # the environment name, e.g. "dmc:cartpole-swingup"
    variant: str
    seed: int
    config: RunConfig
    env_spec: dict  # EnvSpec as a dict: name, obs_dim, action_dim, episode_steps
    code: dict  # run_dir.code_version as recorded ({} for runs from before it was)
    resumed: tuple = ()  # per resume: env_steps and the code_version it ran on (run_dir.record_resume)

    @property
    def labels(self) -> list[str]:
        return component_labels(self.config)


def component_labels(config: RunConfig) -> list[str]:
    """One label per component, index and kind: ["0 gaussian", "1 categorical"]."""
    return [f"{i} {head.kind}" for i, head in enumerate(config.agent.components)]


def find_runs(folder) -> list[Run]:
    """Every run folder at or under ``folder``, sorted by task, variant and seed.

    Raises ValueError for a folder with no runs, two runs of one task, variant and seed, or runs
    of one task and variant with different agent configs.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"no folder at {folder}")
    configs = [folder / run_dir.CONFIG] if (folder / run_dir.CONFIG).is_file() else sorted(folder.rglob(run_dir.CONFIG))
    if not configs:
        raise ValueError(f"{folder} holds no run folders (no {run_dir.CONFIG} at any depth)")
    runs = []
    for path in configs:
        recorded = run_dir.read_config(path.parent)
        config = recorded.config
        seeded = run_dir.is_seed_run(path.parent)
        variant = path.parent.parent.name if seeded else config.preset
        runs.append(
            Run(
                path.parent,
                config.env,
                variant,
                config.seed,
                config,
                recorded.env_spec,
                recorded.code,
                recorded.resumed,
            )
        )
    runs.sort(key=lambda r: (r.task, r.variant, r.seed))
    for a, b in zip(runs, runs[1:]):
        if (a.task, a.variant) != (b.task, b.variant):
            continue
        if a.seed == b.seed:
            raise ValueError(f"{a.path} and {b.path} are both seed {a.seed} of {a.variant} on {a.task}")
        if a.config.agent != b.config.agent:
            raise ValueError(
                f"{a.path} and {b.path} are both variant {a.variant} on {a.task} but have different agent configs"
            )
    return runs


def by_variant(runs: list[Run]) -> dict[tuple[str, str], list[Run]]:
    """(task, variant) -> its runs in seed order, in task and variant order."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for run in runs:
        groups.setdefault((run.task, run.variant), []).append(run)
    return groups


def read_metrics(runs: list[Run]) -> pd.DataFrame:
    """All runs' metrics.csv rows in one frame: task, variant, seed, then every metrics column
    (env_steps, eval_return, eval_return_std, eval_usage_i, train_usage_i, ...; a column a run
    lacks, e.g. a fourth component's usage, is NaN there). A last row without its line end was
    cut off mid-write: it is left out, and the file listed in ``frame.attrs["incomplete"]``."""
    frames, incomplete = [], []
    for run in runs:
        path = run.path / run_dir.METRICS
        if not path.is_file():
            raise ValueError(f"{run.path} has no {run_dir.METRICS}")
        try:
            text = path.read_bytes().decode("utf-8")
        except UnicodeDecodeError as error:
            raise ValueError(f"{path} is not a metrics CSV (byte {error.start} is not text)") from None
        if text and not text.endswith("\n"):  # MetricsWriter ends every row with one
            incomplete.append(str(path))
            text = text[: text.rfind("\n") + 1]
        _check_row_lengths(path, text)
        try:
            rows = pd.read_csv(io.StringIO(text))
        except (pd.errors.EmptyDataError, pd.errors.ParserError) as error:
            raise ValueError(f"{path} is not a readable CSV ({error})") from None
        if rows.empty or not {"env_steps", "eval_return"} <= set(rows.columns):
            raise ValueError(f"{path} has no evaluation rows (env_steps, eval_return)")
        _check_numbers(path, rows)
        frames.append(rows.assign(task=run.task, variant=run.variant, seed=run.seed))
    frame = pd.concat(frames, ignore_index=True)
    frame = frame[KEYS + [c for c in frame.columns if c not in KEYS]]
    frame.attrs["incomplete"] = incomplete
    return frame


def _check_row_lengths(path: Path, text: str) -> None:
    """ValueError naming the line of a row with another number of cells than the header (a row
    cut short in the middle of the file: MetricsWriter writes whole rows)."""
    lines = csv.reader(io.StringIO(text))
    header = next(lines, [])
    for number, row in enumerate(lines, start=2):
        if len(row) != len(header):
            raise ValueError(
                f"{path}, line {number}: {len(row)} cells where the header has {len(header)} "
                "(a damaged row); refusing to report it"
            )


def _check_numbers(path: Path, rows: pd.DataFrame) -> None:
    """ValueError naming the line and column of the first cell that is not a number (every metric is)."""
    for column in rows.columns:
        numeric = pd.to_numeric(rows[column], errors="coerce")
        bad = rows[column].notna() & numeric.isna()
        if bad.any():
            index = bad.idxmax()
            raise ValueError(
                f"{path}, line {index + 2}: {column} is {rows[column][index]!r}, not a number; refusing to report it"
            )
