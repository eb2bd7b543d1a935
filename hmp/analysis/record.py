"""A study's record: what its report reads of each finished run, in one JSON file.

This project's machines keep nothing that is not committed, and a run folder holds megabytes of
checkpoints. The record keeps the few KB a run that ``hmp report`` and ``hmp sweep`` read: each
finished run's config.json, metrics.csv and finished.json, its trial's trial_config.json and its
sweep's sweep.json, as text under its path in the runs folder:

    {"format": "hmp-record/1",
     "files": {"fig4-finger/sweep.json": "{...}",
               "fig4-finger/dmc-finger-spin/rhpo/seed_0/metrics.csv": "env_steps,eval_return,...", ...},
     "binary": {"fig3-dmc/dmc-cartpole-swingup/hmp-nc/seed_0/params.msgpack":
                "fig3-dmc.dmc-cartpole-swingup.hmp-nc.seed_0.params.msgpack"}}

The parameters that Figure 2's episodes are drawn from are binary (a few hundred KB, written once):
each lies beside the record, named by its path with dots for slashes, and ``binary`` names it.

``restore`` writes a record back into a runs folder (``hmp restore``): the queue does so before its
sweeps, which then skip the trials it holds, and ``hmp report STUDY.toml --runs record.json`` reads
a study from a record restored into a temporary folder.
"""

from __future__ import annotations

import json
from pathlib import Path, PurePosixPath

FORMAT = "hmp-record/1"


def write_record(source: Path, files: dict, binary: dict, out: Path) -> None:
    """Write to ``out`` the record of ``files`` (path under ``source`` -> its text) and ``binary``
    (path -> its bytes, written beside the record)."""

    def key(path: Path) -> str:
        return Path(path).relative_to(source).as_posix()

    beside = {key(path): key(path).replace("/", ".") for path in binary}
    for name, content in zip(beside.values(), binary.values()):
        (out.parent / name).write_bytes(content)
    record = {"format": FORMAT, "files": {key(path): text for path, text in files.items()}, "binary": beside}
    out.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")


def read_record(path: Path) -> dict:
    """The record at ``path`` ({"files", "binary"}); ValueError, one line naming it, for anything else."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path} is not a readable record ({error})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f'{path} is not a study record (no "format": "{FORMAT}")')
    for field in ("files", "binary"):
        if not isinstance(data.get(field), dict) or not all(isinstance(v, str) for v in data[field].values()):
            raise ValueError(f"{path}: {field} must map paths to strings")
    for name in [*data["files"], *data["binary"], *data["binary"].values()]:
        parts = PurePosixPath(name).parts
        if not parts or PurePosixPath(name).is_absolute() or ".." in parts:
            raise ValueError(f"{path}: {name!r} is not a path inside a runs folder")
    for name in data["binary"].values():
        if not (path.parent / name).is_file():
            raise ValueError(f"{path}: {name}, which it names, is not beside it")
    return data


def restore(path: Path, folder: Path) -> tuple[int, int]:
    """Write the record at ``path`` into the runs folder ``folder``; return (runs restored, runs
    already there). A run whose config.json is already there is left whole as it is (this machine's
    copy, which may be further on, wins); a sweep's or trial's file already there is kept. Each
    run's config.json is written last, so that a restore cut short leaves no run that looks whole."""
    from hmp import run_dir

    path, folder = Path(path), Path(folder)
    data = read_record(path)
    contents = {name: text.encode() for name, text in data["files"].items()}
    contents |= {name: (path.parent / beside).read_bytes() for name, beside in data["binary"].items()}
    runs = {str(PurePosixPath(name).parent) for name in contents if PurePosixPath(name).name == run_dir.CONFIG}
    present = {run for run in runs if (folder / run / run_dir.CONFIG).is_file()}
    for name, content in sorted(contents.items(), key=lambda item: (item[0].endswith(run_dir.CONFIG), item[0])):
        parent = str(PurePosixPath(name).parent)
        target = folder / name
        if parent in present or target.exists():
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        run_dir.atomic_write(target, content)
    return len(runs) - len(present), len(present)
