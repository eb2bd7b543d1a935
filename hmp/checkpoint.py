"""Checkpoints: everything a run needs to continue as if it had never stopped.

``<run>/checkpoint.msgpack`` holds
    learner   the whole LearnerState: online, target and acting policy, online and target critic,
              temperature and every KL multiplier, all three optimiser states, the update
              counter, the learner's JAX key
    replay    SequenceReplay.state(): the filled part of the buffer, its size and cursor
    meta      (JSON text) the config, the loop's counters (env and agent steps, next evaluation
              and checkpoint, elapsed time) and the seed's own bookkeeping (its last training
              return, latest learner metrics, metrics rows so far) as one "loop" map, the numpy
              Generator's state (replay sampling),
              the actor key, the training and evaluation environments' states, and the
              observation the run acts on next (None between episodes).

When: between episodes, just before ``env.reset()``. There an environment's whole state is
its random generator (``reset`` rebuilds the simulation from it), so restoring it continues the
run bit-for-bit: same parameters, same metrics rows (``wall_time_s`` apart). An environment that
captures an episode under way too (``resumes_mid_episode``, ANYmal) is checkpointed at any step,
with the observation each seed acts on next. A checkpoint is due every ``checkpoint_every`` env
steps (at the next moment when every seed can be captured: at once where all resume mid-episode,
else when all are between episodes), and SIGINT or SIGTERM asks for one (hmp/signals.py): the
run goes on to that moment, writes it and exits with 128 + the signal number; a second signal
stops at once and keeps the previous checkpoint. The loop never captures a learner state with a
NaN or Inf (hmp/loop.py), so the checkpoint on disk is always a good one. The last one, written
after the final evaluation, is marked finished.

File layout (run_dir.Framing, shared with params.msgpack): 8 bytes magic, uint32 format version,
uint64 payload length, a SHA-256 (32 bytes) of those three fields and the payload (of the payload
alone before format 5), then the payload, a flax.serialization msgpack map (arrays keep dtype and
shape).
The write is atomic (temp file, fsync, rename, run_dir.atomic_write), so a kill mid-write
leaves the previous checkpoint. A wrong magic, version, length or checksum is refused with one
line (CheckpointError, a ValueError: exit status 2 on the command line), never half-loaded.

Several seeds trained together (``--seeds``) checkpoint as one group, atomically (``save_all``):
every seed's file is first written beside its checkpoint as ``checkpoint.next-<write id>.msgpack``,
then the group is committed by one rename, that of ``<group>/checkpoints.json`` (which names the
write id), and only then is each pending file renamed into place. A kill before the
commit leaves the previous group (``recover_group`` deletes the pending files); a kill after it,
the new one (``recover_group`` finishes the renames). ``hmp train --resume`` recovers first.

Why flax.serialization and not orbax: the state is a few small pytrees plus a replay buffer on
one host, which one msgpack file holds; flax is already a dependency, and a single byte string is
easy to checksum and to write atomically. Orbax (tensorstore, async multi-host sharded saves)
brings many dependencies for nothing this run needs. The meta part is JSON inside the msgpack
because numpy's PCG64 state holds 128-bit integers that msgpack cannot, and JSON keeps floats
(NaN included) exact.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import uuid
from pathlib import Path

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from hmp import run_dir
from hmp.config import RunConfig, from_saved, to_dict

FILENAME = run_dir.CHECKPOINT
# 2: per-dimension KL multipliers ([D] per component group); 3: the actor's parameters (actor_policy);
# 4: the episode under way (meta "obs", ANYmal's simulation state), which an hmp reading 3 would
# drop without a word; 5: each Adam's moments as trees shaped like the parameters they train (one
# flat vector each before). Versions 3 and 4 are still read: version 3's checkpoints were all taken
# between episodes, and the flat moments of both are split back into trees (_moments_as_trees).
FORMAT_VERSION = 5


class CheckpointError(run_dir.FileFormatError):
    """A checkpoint that is missing, truncated, corrupt or from another format or run."""


FRAMING = run_dir.Framing(b"HMPCKPT\x00", FORMAT_VERSION, "checkpoint", CheckpointError, older=(3, 4), sealed_from=5)


@dataclasses.dataclass
class Counters:
    """The training loop's counters, one set for all the seeds it trains in lockstep; each seed's
    checkpoint saves them in its "loop" map, beside the seed's Progress."""

    env_steps: int = 0
    agent_steps: int = 0
    next_eval: int = 0  # env steps of the next evaluation
    next_checkpoint: int = 0  # env steps after which the next moment all seeds can be captured writes one
    elapsed_s: float = 0.0  # wall time of the run before this process
    saved_at: int | None = None  # env steps of the last checkpoint written (restore: this one's)


@dataclasses.dataclass
class Progress:
    """One seed's own bookkeeping in the training loop, saved in its checkpoint's "loop" map."""

    episode_return: float = 0.0  # of the episode under way
    recent_return: float = float("nan")  # of the last finished training episode
    train_metrics: dict = dataclasses.field(default_factory=dict)  # the latest learner call's
    rows: list = dataclasses.field(default_factory=list)  # metrics rows so far


def _loop_map(counters: Counters, progress: Progress) -> dict:
    """The checkpoint's "loop" map: the counters and the seed's progress, as one map."""
    return {**dataclasses.asdict(counters), **dataclasses.asdict(progress)}


def _split_loop(data: dict) -> tuple[Counters, Progress]:
    """The "loop" map back into Counters and Progress (a field it lacks keeps its default);
    TypeError for a field that neither has."""
    counters = {field.name for field in dataclasses.fields(Counters)}
    progress = {field.name for field in dataclasses.fields(Progress)}
    unknown = set(data) - counters - progress
    if unknown:
        raise TypeError(f"unknown loop field {sorted(unknown)[0]!r}")
    return (
        Counters(**{k: v for k, v in data.items() if k in counters}),
        Progress(**{k: v for k, v in data.items() if k in progress}),
    )


# ----- the file ----------------------------------------------------------------------------------


def encode(tree: dict) -> bytes:
    return FRAMING.encode(tree)


def decode(data: bytes, where: str = "checkpoint") -> dict:
    """The tree ``encode`` wrote, or CheckpointError (one line) for anything else."""
    return FRAMING.decode(data, where)


def resume_command(folder: Path) -> str:
    """The command that continues the run (or --seeds group) in ``folder``, quoted for a shell."""
    return shlex.join(["hmp", "train", "--resume", str(folder)])


def path(run: Path) -> Path:
    return Path(run) / FILENAME


def save(run: Path, tree: dict) -> None:
    run_dir.atomic_write(path(run), encode(tree))


def save_all(runs: list[Path], trees: list[dict]) -> None:
    """Write the checkpoints of ``runs``: one run's directly, several as one group (module
    docstring), so that a kill at any point leaves every seed at the previous group or at this one."""
    if len(runs) == 1:
        return save(runs[0], trees[0])
    write = uuid.uuid4().hex  # names this group write's pending files
    for run, tree in zip(runs, trees):
        run_dir.atomic_write(Path(run) / run_dir.PENDING.format(write), encode(tree))
    manifest = {"write": write, "folders": [Path(run).name for run in runs]}
    run_dir.atomic_write(Path(runs[0]).parent / run_dir.GROUP_MANIFEST, json.dumps(manifest).encode())
    recover_group(runs)  # committed: rename the pending files into place


def _manifest(group: Path) -> dict | None:
    """The group's checkpoint manifest (``save_all``), None where there is none; CheckpointError
    where it cannot be read."""
    manifest = Path(group) / run_dir.GROUP_MANIFEST
    try:
        data = json.loads(manifest.read_text())
        if not isinstance(data, dict) or not isinstance(data["write"], str):
            raise TypeError("not a map with a write id")
        return data
    except FileNotFoundError:
        return None
    except (ValueError, KeyError, TypeError) as error:
        raise CheckpointError(f"{manifest} is not a readable checkpoint group ({error}); refusing to resume") from None


def check_group_folders(group: Path) -> None:
    """Refuse (CheckpointError) to resume a group one of whose seed folders is gone: the manifest
    names the folders its last checkpoint was written to (manifests of older versions name none)."""
    manifest = _manifest(group)
    folders = (manifest or {}).get("folders", [])
    missing = [name for name in folders if not (Path(group) / name).is_dir()]
    if missing:
        one = len(missing) == 1
        raise CheckpointError(
            f"{group} was checkpointed as a group of {', '.join(folders)}, but {', '.join(missing)} "
            f"{'is' if one else 'are'} missing; put {'it' if one else 'them'} back to resume the group"
        )


def recover_group(runs: list[Path]) -> None:
    """Finish or undo a group write that stopped part-way: the pending files of the committed
    write (the one checkpoints.json names) are renamed into place, any others deleted."""
    manifest = _manifest(Path(runs[0]).parent)
    committed = None if manifest is None else run_dir.PENDING.format(manifest["write"])
    for run in runs:
        for file in run_dir.pending_files(run):
            if file.name == committed:
                os.replace(file, path(run))
            else:
                file.unlink()


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """A decoded checkpoint (``load``); ``restore`` puts its contents back into a new run's objects."""

    meta: dict
    learner: dict
    replay: dict
    where: str
    version: int = FORMAT_VERSION  # the file's format version

    @property
    def config(self) -> RunConfig:
        return from_saved(self.meta["config"])

    @property
    def env_steps(self) -> int:
        return self.meta["loop"]["env_steps"]

    @property
    def finished(self) -> bool:
        return self.meta["finished"]

    def restore(self, template, replay, rng: np.random.Generator, env, eval_env):
        """``(learner state, actor key, Counters, Progress, observation)``; ``template`` is a fresh
        LearnerState of the same config (its structure, shapes and dtypes are checked); replay, rng
        and envs in place. The observation [O] is that of the episode under way, None between
        episodes."""
        learner = self.learner if self.version >= 5 else _moments_as_trees(self.learner, template)
        learner = _absent_as_none(learner, template)
        try:
            state = flax.serialization.from_state_dict(template, learner)
        except (AttributeError, KeyError, TypeError, ValueError) as error:  # flax's, for a part of another shape
            raise CheckpointError(f"{self.where} does not fit this config's learner ({error})") from None
        leaves = jax.tree_util.tree_leaves_with_path(state)
        for (where, saved), reference in zip(leaves, jax.tree.leaves(template), strict=True):
            saved = np.asarray(saved)
            if saved.shape != reference.shape or saved.dtype != reference.dtype:
                raise CheckpointError(
                    f"{self.where} does not fit this config: learner{jax.tree_util.keystr(where)} "
                    f"is {saved.dtype}{list(saved.shape)}, expected "
                    f"{reference.dtype}{list(reference.shape)}"
                )
        state = jax.tree.map(jnp.array, state)  # fresh device buffers (the learner step donates them)
        size = int(self.replay.get("size", -1))
        if (
            not 0 <= size <= replay.capacity
            or "cursor" not in self.replay
            or any(np.shape(self.replay.get(f)) != (size,) + v.shape[1:] for f, v in replay.data.items())
        ):
            raise CheckpointError(f"{self.where}: the replay buffer does not fit this config")
        try:
            counters, progress = _split_loop(self.meta["loop"])
            counters.saved_at = self.env_steps
            rng.bit_generator.state = self.meta["numpy_rng"]
            env.set_state(self.meta["env"])
            eval_env.set_state(self.meta["eval_env"])
            act_key = jnp.asarray(np.asarray(self.meta["act_key"], np.uint32))
            obs = self.meta.get("obs")  # absent in checkpoints before 2026-12-17: between episodes
            obs = None if obs is None else np.asarray(obs, np.float32)
        except (KeyError, TypeError, ValueError) as error:
            raise CheckpointError(f"{self.where}: unusable loop or random state ({error!r})") from None
        if obs is not None and obs.shape != (replay.data["obs"].shape[1],):
            raise CheckpointError(
                f"{self.where}: its observation has shape {list(obs.shape)}, expected [{replay.data['obs'].shape[1]}]"
            )
        replay.restore(self.replay)
        return state, act_key, counters, progress, obs


def load(run: Path) -> Checkpoint:
    """The run's checkpoint, or CheckpointError with one line saying why not."""
    file = path(run)
    if not file.is_file():
        raise CheckpointError(f"{run} has no checkpoint ({FILENAME}); nothing to resume")
    data = file.read_bytes()
    tree = decode(data, str(file))
    version = run_dir.Framing.HEADER.unpack_from(data)[1]  # one that decode accepted
    try:
        checkpoint = Checkpoint(json.loads(tree["meta"]), tree["learner"], tree["replay"], str(file), version)
        if not all(isinstance(part, dict) for part in (checkpoint.meta, checkpoint.learner, checkpoint.replay)):
            raise TypeError("meta, learner and replay must be maps")
        _ = checkpoint.config, checkpoint.env_steps + 0, checkpoint.finished  # present and valid
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"{file} lacks parts of a checkpoint ({error}); refusing to load it") from None
    return checkpoint


def _state_dict_children(node) -> dict | None:
    """A pytree node's children by the keys flax.serialization gives them, None for a leaf."""
    if isinstance(node, dict):
        return {str(key): child for key, child in node.items()}
    if hasattr(node, "_fields"):  # a NamedTuple (optax's states, MaskedNode, Duals)
        return {field: getattr(node, field) for field in node._fields}
    if isinstance(node, (tuple, list)):
        return {str(i): child for i, child in enumerate(node)}
    return None


def _absent_as_none(saved, template):
    """``saved`` with every NamedTuple field that ``template`` holds as None and the saved state
    lacks put back as None: an optional part a checkpoint taken before it existed could not hold
    (Duals.selector_temperature, and the optimiser's moments over it)."""
    children = _state_dict_children(template)
    if children is None or not isinstance(saved, dict):
        return saved
    out = {key: _absent_as_none(v, children[key]) if key in children else v for key, v in saved.items()}
    if hasattr(template, "_fields"):
        out |= {field: None for field, child in children.items() if child is None and field not in out}
    return out


def _moments_as_trees(saved, template):
    """A format 3 or 4 learner state dict, each Adam's moments (mu, nu) split into trees shaped as in
    ``template`` (a LearnerState of the config). Those versions kept each Adam's moments as one flat
    vector: optax.flatten's, the leaves of the parameters it trains raveled in pytree order. Parts
    that do not fit are left as saved, for ``restore`` to refuse in one line."""
    children = _state_dict_children(template)
    if children is None:
        return saved
    if isinstance(saved, dict):
        return {key: _moments_as_trees(v, children[key]) if key in children else v for key, v in saved.items()}
    leaves, treedef = jax.tree.flatten(template)
    sizes = [int(np.size(leaf)) for leaf in leaves]
    if not isinstance(saved, np.ndarray) or saved.ndim != 1 or saved.size != sum(sizes):
        return saved
    parts = np.split(saved, np.cumsum(sizes)[:-1]) if leaves else []
    tree = jax.tree.unflatten(treedef, [part.reshape(np.shape(leaf)) for part, leaf in zip(parts, leaves)])
    return flax.serialization.to_state_dict(tree)


def non_finite_leaf(state) -> str | None:
    """Where a learner state holds a NaN or Inf: the path of its first such leaf as the checkpoint
    saves it (``['duals']['temperature']``), None where every leaf is finite."""
    learner = flax.serialization.to_state_dict(jax.device_get(state))
    bad = [
        jax.tree_util.keystr(where)
        for where, leaf in jax.tree_util.tree_leaves_with_path(learner)
        if np.issubdtype(np.asarray(leaf).dtype, np.floating) and not np.isfinite(leaf).all()
    ]
    return bad[0] if bad else None


def capture(
    config: RunConfig,
    state,
    act_key,
    replay,
    rng: np.random.Generator,
    env,
    eval_env,
    counters: Counters,
    progress: Progress,
    obs: np.ndarray | None = None,
    finished: bool = False,
) -> dict:
    """The tree ``save`` writes; ``obs`` [O] is the observation acted on next where the episode is
    under way (an environment that ``resumes_mid_episode``), None between episodes."""
    learner = flax.serialization.to_state_dict(jax.device_get(state))
    meta = {
        "format": FORMAT_VERSION,
        "finished": finished,
        "config": to_dict(config),
        "loop": _loop_map(counters, progress),
        "numpy_rng": rng.bit_generator.state,
        "act_key": np.asarray(act_key).tolist(),
        "env": env.get_state(),
        "eval_env": eval_env.get_state(),
        "obs": None if obs is None else np.asarray(obs).tolist(),
        "versions": {"jax": jax.__version__, "flax": flax.__version__, "numpy": np.__version__},
    }
    return {"meta": json.dumps(meta), "learner": learner, "replay": replay.state()}
