"""The run folder: resolved config, metrics CSVs, learning-curve plot, parameters.

config.json      the full resolved RunConfig, the environment spec and the code that ran it
                 (``code_version``: hmp's version, its git commit, whether hmp/ was modified),
                 and under "resumed" the code and env step of each ``hmp train --resume``
metrics.csv      one row per evaluation (env_steps, eval_return, usage, losses, duals, ...)
learning_curve.png
params.msgpack   final target policy and critic (what `hmp eval` loads), framed like the
                 checkpoint (``Framing``: magic, version, SHA-256)
checkpoint.msgpack  everything needed to continue the run (hmp/checkpoint.py)
finished.json    written last, once the run has reached its step count: {"env_steps": N}. A
                 few bytes, so that a record of a study (config, metrics and this) still says
                 which runs finished when the parameters and checkpoints are not kept
lock             the one-writer lock (``locked``): the PID of the process that holds it last
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import fcntl
import hashlib
import io
import json
import os
import re
import struct
import subprocess
import sys
from pathlib import Path
from typing import ClassVar

import flax.serialization

from hmp import __version__
from hmp.config import RunConfig, from_saved, to_dict

CONFIG, METRICS, CURVE, PARAMS = "config.json", "metrics.csv", "learning_curve.png", "params.msgpack"
CHECKPOINT, LOCK, FINISHED = "checkpoint.msgpack", "lock", "finished.json"
# A --seeds group's checkpoint write (checkpoint.save_all): each seed's pending file, then the
# manifest in the group folder that commits them by naming the write.
PENDING, GROUP_MANIFEST = "checkpoint.next-{}.msgpack", "checkpoints.json"
# The run folder of seed s in a --seeds group folder: <group>/seed_<s>.
SEED_FOLDER = re.compile(r"seed_(\d+)")


def slug(name: str) -> str:
    """A name as a file or folder name part: "dmc:cartpole-swingup" -> "dmc-cartpole-swingup"."""
    return re.sub(r"[^A-Za-z0-9._-]", "-", name)


class FileFormatError(ValueError):
    """A file hmp wrote that reads back truncated, corrupt, foreign or of another format version."""


@dataclasses.dataclass(frozen=True)
class Framing:
    """The framing of every binary file hmp reads back (checkpoint, parameters): 8 bytes magic,
    uint32 format version, uint64 payload length, a SHA-256, then the payload, a
    flax.serialization msgpack map. ``decode`` refuses anything else with one line (``error``).

    The SHA-256 is that of the payload; from version ``sealed_from`` on, of the magic, version and
    length too, so that no damaged header reads as another version this hmp also reads."""

    magic: bytes
    version: int
    what: str  # the file's kind in messages: "checkpoint", "parameters file"
    error: type = FileFormatError
    older: tuple[int, ...] = ()  # earlier versions this hmp still reads (their readers handle what is missing)
    sealed_from: int | None = None  # the first version whose checksum covers the header too
    HEADER: ClassVar[struct.Struct] = struct.Struct("<8sIQ32s")
    SEALED: ClassVar[struct.Struct] = struct.Struct("<8sIQ")  # the header's part that a sealed checksum covers

    def digest(self, magic: bytes, version: int, payload: bytes) -> bytes:
        sealed = self.sealed_from is not None and version >= self.sealed_from
        head = self.SEALED.pack(magic, version, len(payload)) if sealed else b""
        return hashlib.sha256(head + payload).digest()

    def encode(self, tree: dict) -> bytes:
        payload = flax.serialization.msgpack_serialize(tree)
        digest = self.digest(self.magic, self.version, payload)
        return self.HEADER.pack(self.magic, self.version, len(payload), digest) + payload

    def decode(self, data: bytes, where: str) -> dict:
        """The tree ``encode`` wrote, or ``error`` naming ``where`` and what is wrong."""
        if len(data) < self.HEADER.size:
            raise self.error(f"{where} is truncated ({len(data)} bytes); refusing to load it")
        magic, version, length, digest = self.HEADER.unpack_from(data)
        if magic != self.magic:
            raise self.error(f"{where} is not an hmp {self.what}; refusing to load it")
        if version != self.version and version not in self.older:
            reads = sorted(self.older + (self.version,))
            reads = f"version{'s' if len(reads) > 1 else ''} {', '.join(map(str, reads))}"
            raise self.error(f"{where} has format version {version}; this hmp reads {reads}")
        payload = data[self.HEADER.size :]
        if len(payload) != length:
            raise self.error(
                f"{where} is truncated or padded ({len(payload)} of {length} payload bytes); refusing to load it"
            )
        if self.digest(magic, version, payload) != digest:
            raise self.error(f"{where} is corrupt (checksum mismatch); refusing to load it")
        try:
            return flax.serialization.msgpack_restore(payload)
        except Exception as error:  # noqa: BLE001 (the checksum matched: a writer bug, still refused)
            raise self.error(f"{where} cannot be decoded ({type(error).__name__}); refusing to load it") from None


PARAMS_FRAMING = Framing(b"HMPPARAM", 1, "parameters file")


@contextlib.contextmanager
def naming(path: Path):
    """An OSError inside that names no file (a failed write() or fsync() names none) names ``path``,
    so that the one line the command line prints says which file could not be written."""
    try:
        yield
    except OSError as error:
        if error.filename is None:
            error.filename = str(path)
        raise


def atomic_write(path: Path, data: bytes) -> None:
    """Write to a temporary file beside ``path``, fsync it and rename it into place: ``path`` holds
    either its old or its new contents, whenever the process dies."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with naming(tmp), open(tmp, "wb") as f:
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


def lock_holder(folder: Path) -> str | None:
    """Who holds ``folder``'s lock ("process <pid>"), or None if no process does; writes nothing."""
    try:
        file = open(Path(folder) / LOCK)
    except FileNotFoundError:
        return None
    with file:
        try:
            fcntl.flock(file, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _holder(file)
    return None


def _holder(file) -> str:
    file.seek(0)
    pid = file.read().strip()
    return f"process {pid}" if pid.isdigit() else "another process"


def in_use(folder: Path, holder: str) -> ValueError:
    return ValueError(f"{folder} is in use by {holder} (one writer per run folder); wait for it to end or stop it")


@contextlib.contextmanager
def locked(folders: list[Path]):
    """Hold an exclusive lock on each folder (created if need be) for the with-block: the
    ``lock`` file, flock'ed, with this process's PID in it. The OS releases it when the process
    dies, however it dies. Another holder: ValueError naming its PID, before anything else is
    written."""
    with contextlib.ExitStack() as stack:
        for folder in folders:
            Path(folder).mkdir(parents=True, exist_ok=True)
            file = stack.enter_context(open(Path(folder) / LOCK, "a+"))
            try:
                fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise in_use(folder, _holder(file)) from None
            file.truncate(0)
            file.write(f"{os.getpid()}\n")
            file.flush()
        yield


RUN_FILES = (CONFIG, METRICS, CURVE, PARAMS, CHECKPOINT, FINISHED)


def holds_run(run: Path) -> bool:
    return any((Path(run) / name).exists() for name in RUN_FILES)


def seed_run(group: Path, seed: int) -> Path:
    """The run folder of ``seed`` in the --seeds group folder ``group``."""
    return Path(group) / f"seed_{seed}"


def is_seed_run(folder: Path) -> bool:
    """Whether ``folder`` is named as a seed's run folder in a --seeds group (``seed_run``)."""
    return SEED_FOLDER.fullmatch(Path(folder).name) is not None


def seed_folders(folder: Path) -> list[Path]:
    """The seed_<s> folders of a --seeds group folder, by seed (with a run in them or not)."""
    found = [p for p in Path(folder).glob("seed_*") if p.is_dir() and is_seed_run(p)]
    return sorted(found, key=lambda p: int(SEED_FOLDER.fullmatch(p.name).group(1)))


def group_runs(folder: Path) -> list[Path]:
    """The seed_<s> folders of ``folder`` that hold a run, by seed."""
    return [run for run in seed_folders(folder) if holds_run(run)]


def holds_group(folder: Path) -> bool:
    """Whether ``folder`` holds a --seeds group: seed_<s> runs or a group checkpoint manifest."""
    return bool(group_runs(folder)) or (Path(folder) / GROUP_MANIFEST).is_file()


def remove_run(folder: Path) -> None:
    """Remove a stale run that ``hmp train --overwrite`` replaces: its files (``clear``), its lock
    and the folder itself where nothing else is left in it."""
    clear(folder)
    (Path(folder) / LOCK).unlink(missing_ok=True)
    with contextlib.suppress(OSError):  # other files (a sweep's train.log, tensorboard/): the folder stays
        Path(folder).rmdir()


def clear(run: Path) -> None:
    """Remove an earlier run's files, so that none of them is taken for the new run's: those of
    RUN_FILES, pending group checkpoints and the group manifest above a seed_<s> folder."""
    for name in RUN_FILES:
        (Path(run) / name).unlink(missing_ok=True)
    for file in pending_files(run):
        file.unlink()
    if is_seed_run(run):
        (Path(run).parent / GROUP_MANIFEST).unlink(missing_ok=True)


def pending_files(run: Path) -> list[Path]:
    """The pending group checkpoints in ``run`` (PENDING), with any temporary file a kill left."""
    return list(Path(run).glob(PENDING.format("*") + "*"))


def code_version() -> dict:
    """hmp's version and, where hmp runs from a git checkout, its commit (short) and whether the
    files under hmp/ differ from it; commit and modified are None elsewhere (an installed wheel)."""
    package = Path(__file__).resolve().parent

    def git(*args) -> str | None:
        try:
            return subprocess.run(
                ["git", "-C", str(package), *args], capture_output=True, text=True, timeout=30, check=True
            ).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return None

    commit = git("rev-parse", "--short=7", "HEAD")
    modified = git("status", "--porcelain", "--", ".") if commit else None
    return {"hmp": __version__, "commit": commit, "modified": None if modified is None else bool(modified)}


def write_config(run: Path, config: RunConfig, spec) -> None:
    data = {"run": to_dict(config), "env_spec": dataclasses.asdict(spec), "code": code_version()}
    atomic_write(run / CONFIG, json.dumps(data, indent=2).encode())


def record_resume(run: Path, env_steps: int, code: dict) -> None:
    """Add to config.json's "resumed" list the code (code_version) a resume runs on and the env
    step it continues from, so that a run that changed code midway says so."""
    path = Path(run) / CONFIG
    data = json.loads(path.read_text())
    data["resumed"] = data.get("resumed", []) + [{"env_steps": env_steps, **code}]
    atomic_write(path, json.dumps(data, indent=2).encode())


@dataclasses.dataclass(frozen=True)
class ConfigFile:
    """What a run's config.json holds: its config, its environment's spec (EnvSpec as a dict),
    the code_version it started on ({} for runs from before it was recorded) and one entry per
    resume (record_resume: env_steps and code_version)."""

    config: RunConfig
    env_spec: dict
    code: dict
    resumed: tuple = ()


def read_config(run: Path) -> ConfigFile:
    path = Path(run) / CONFIG
    if not path.is_file():
        raise ValueError(f"{run} is not a run folder (no {CONFIG})")
    try:
        data = json.loads(path.read_text())
        return ConfigFile(
            from_saved(data["run"]), data["env_spec"], data.get("code", {}), tuple(data.get("resumed", ()))
        )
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
            with naming(self.path), open(self.path, "a", newline="") as f:
                csv.DictWriter(f, self.fields).writerow(row)
        for logger in self.loggers:
            logger.write(row)

    def close(self) -> None:
        for logger in self.loggers:
            logger.close()


def finished_mark(env_steps: int) -> str:
    """The contents of a run's FINISHED mark."""
    return json.dumps({"env_steps": int(env_steps)})


def mark_finished(run: Path, env_steps: int) -> None:
    atomic_write(Path(run) / FINISHED, finished_mark(env_steps).encode())


def finished(run: Path) -> bool:
    """Whether the run reached its step count: its FINISHED mark, or its parameters (saved only
    then; runs of commits before the mark have no mark)."""
    return (Path(run) / FINISHED).is_file() or (Path(run) / PARAMS).is_file()


def save_params(run: Path, policy, critic) -> None:
    atomic_write(
        run / PARAMS,
        PARAMS_FRAMING.encode(
            {"policy": flax.serialization.to_state_dict(policy), "critic": flax.serialization.to_state_dict(critic)}
        ),
    )


def load_params(run: Path) -> dict:
    """{"policy", "critic"} as saved; FileFormatError (one line naming the file) if it is damaged.
    A file from before parameters were framed is loaded with a warning: it has no checksum."""
    path = Path(run) / PARAMS
    if not path.is_file():
        raise ValueError(f"{run} has no saved parameters ({PARAMS})")
    data = path.read_bytes()
    if data.startswith(PARAMS_FRAMING.magic):
        return PARAMS_FRAMING.decode(data, str(path))
    try:  # unframed: a bare msgpack map of the policy and critic
        tree = flax.serialization.msgpack_restore(data)
    except Exception:  # noqa: BLE001 (msgpack raises several kinds for garbage)
        tree = None
    if not (isinstance(tree, dict) and set(tree) == {"policy", "critic"}):
        raise FileFormatError(f"{path} is not an hmp {PARAMS_FRAMING.what}; refusing to load it")
    print(
        f"hmp: warning: {path} has no checksum (written before hmp framed parameters); loaded unverified",
        file=sys.stderr,
    )
    return tree


def load_trained_params(run: Path, policy_net, critic_net, obs_dim: int, action_dim: int) -> tuple:
    """The saved (target) policy's and critic's parameters, from one read of params.msgpack, each
    checked against the network the config builds (same structure, shapes and dtypes);
    FileFormatError naming the file if they are another config's."""
    import jax
    import numpy as np

    saved, key = load_params(run), jax.random.PRNGKey(0)
    obs, action = np.zeros((1, obs_dim), np.float32), np.zeros((1, action_dim), np.float32)
    return _checked(run, saved["policy"], policy_net.init(key, obs)), _checked(
        run, saved["critic"], critic_net.init(key, obs, action)
    )


def _checked(run: Path, saved, built):
    """``saved`` (a part of the run's params.msgpack) as numpy arrays, if its structure, shapes and
    dtypes are those of ``built`` (the config's freshly initialised network); FileFormatError
    naming the file if not."""
    import jax
    import numpy as np

    template = flax.serialization.to_state_dict(built)

    def layout(tree):
        return [
            (jax.tree_util.keystr(where), np.shape(x), np.asarray(x).dtype)
            for where, x in jax.tree_util.tree_leaves_with_path(tree)
        ]

    if jax.tree.structure(saved) != jax.tree.structure(template) or layout(saved) != layout(template):
        raise FileFormatError(
            f"{Path(run) / PARAMS} does not fit the networks of {Path(run) / CONFIG} "
            "(parameters of another config?); refusing to load it"
        )
    return jax.tree.map(np.asarray, saved)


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
    ax.fill_between(
        steps,
        [r["eval_return"] - r["eval_return_std"] for r in rows],
        [r["eval_return"] + r["eval_return_std"] for r in rows],
        alpha=0.2,
    )
    ax.set(xlabel="environment steps", ylabel="evaluation return", title=title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with naming(run / CURVE):
        fig.savefig(run / CURVE, dpi=100)
    plt.close(fig)
