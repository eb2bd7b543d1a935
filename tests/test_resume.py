"""Checkpoints and resuming: bit-exact continuation after SIGTERM or SIGKILL, refused corrupt or
conflicting input, atomic writes, the non-finite guard, environment random state, round trips.

The training runs are tiny (TINY, the mpo preset, action repeat 8: 125 agent steps per cartpole episode,
checkpoints at env steps 1000 and 2000, 3000 steps in all) and share the suite's JAX compilation
cache (conftest.compile_cache), so that only the first run pays for compiling.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import flax.serialization
import jax
import numpy as np
import optax
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from jax.flatten_util import ravel_pytree

import hmp.loop
from conftest import TINY
from hmp import checkpoint, run_dir
from hmp.cli import main
from hmp.config import RunConfig, from_dict, to_dict
from hmp.envs import make_env
from hmp.learner import Learner, LearnerState
from hmp.networks import build_networks
from hmp.overrides import apply_overrides
from hmp.presets import preset
from hmp.replay import FIELDS, SequenceReplay
from update_oracle import former_optimizers

REPO = Path(__file__).resolve().parents[1]
SETTINGS = TINY + [
    "eval_every=1500",
    "eval_episodes=1",
    "action_repeat=8",
    "learner.min_replay=50",
    "checkpoint_every=1000",
    "learner.target_update_period=5",
]  # targets (and so the actor) change often
ARGS = ["--env", "dmc:cartpole-swingup", "--preset", "mpo", "--steps", "3000", "--no-progress"]
for _item in SETTINGS:
    ARGS += ["--set", _item]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Run A: uninterrupted."""
    run = tmp_path_factory.mktemp("A") / "run"
    assert main(["train", "--out", str(run)] + ARGS) == 0
    return run


def rows_without_wall_time(run: Path) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "wall_time_s"} for row in csv.DictReader(open(run / "metrics.csv"))]


def contents(run: Path) -> dict[str, bytes]:
    """The run folder's files but the lock, which records its last holder's PID (run_dir.locked)."""
    return {p.name: p.read_bytes() for p in run.iterdir() if p.name != run_dir.LOCK}


def leaves(tree) -> list[tuple[str, np.ndarray]]:
    return [(jax.tree_util.keystr(p), np.asarray(x)) for p, x in jax.tree_util.tree_leaves_with_path(tree)]


def assert_same_run(a: Path, b: Path) -> None:
    """Bit-identical: final parameters, metrics rows (wall time apart), and the final checkpoints'
    whole learner state, replay buffer and random states."""
    assert (a / "params.msgpack").read_bytes() == (b / "params.msgpack").read_bytes()
    assert rows_without_wall_time(a) == rows_without_wall_time(b)
    ca, cb = checkpoint.load(a), checkpoint.load(b)
    assert ca.finished and cb.finished
    for (pa, xa), (pb, xb) in zip(leaves(ca.learner), leaves(cb.learner), strict=True):
        assert pa == pb and xa.dtype == xb.dtype and xa.tobytes() == xb.tobytes(), pa
    for f in FIELDS:
        assert ca.replay[f].tobytes() == cb.replay[f].tobytes(), f
    for part in ("numpy_rng", "env", "eval_env", "act_key"):
        assert ca.meta[part] == cb.meta[part], part
    loop_a, loop_b = (dict(c.meta["loop"], elapsed_s=0, saved_at=0, rows=0) for c in (ca, cb))
    assert loop_a == loop_b


def assert_replay_is_prefix(saved: checkpoint.Checkpoint, final: checkpoint.Checkpoint) -> None:
    """The replay at the resume point is the uninterrupted run's at that point (nothing is ever
    overwritten in these short runs, so it is a prefix of the final buffer)."""
    size = int(saved.replay["size"])
    assert size == saved.env_steps // 8 and int(final.replay["size"]) > size
    for f in FIELDS:
        assert saved.replay[f].tobytes() == final.replay[f][:size].tobytes(), f


class WrappedEnv:
    """A training environment passed through unchanged; subclasses change ``step``."""

    def __init__(self, env):
        self.env, self.calls, self.spec = env, 0, env.spec

    def reset(self):
        return self.env.reset()

    def get_state(self):
        return self.env.get_state()

    def set_state(self, state):
        self.env.set_state(state)

    def close(self):
        self.env.close()


class SendSignals(WrappedEnv):
    """A training environment that sends this process signals after given env.step calls."""

    def __init__(self, env, signals: dict[int, int]):
        super().__init__(env)
        self.signals = signals

    def step(self, action):
        self.calls += 1
        if self.calls in self.signals:
            os.kill(os.getpid(), self.signals[self.calls])
        return self.env.step(action)


def wrap_training_env(monkeypatch, wrap):
    """Wrap the first env train() makes (the training env; the second is the evaluation env)."""
    made = []

    def make(name, seed=0, action_repeat=1):
        env = make_env(name, seed, action_repeat)
        made.append(env)
        return wrap(env) if len(made) == 1 else env

    monkeypatch.setattr(hmp.loop, "make_env", make)


# ----- bit-exact resume ---------------------------------------------------------------------------


def test_sigterm_checkpoints_at_episode_end_and_resume_is_bit_exact(reference, tmp_path, monkeypatch, capsys):
    run = tmp_path / "B"
    wrap_training_env(monkeypatch, lambda env: SendSignals(env, {150: signal.SIGTERM}))  # env step 1200
    assert main(["train", "--out", str(run)] + ARGS) == 128 + signal.SIGTERM
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        err[-1] == f"hmp: stopped by SIGTERM at env step 2000, checkpoint written; "
        f"continue with: hmp train --resume {run}"
    )
    saved = checkpoint.load(run)
    assert saved.env_steps == 2000 and not saved.finished and not (run / "params.msgpack").exists()
    monkeypatch.undo()

    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert_same_run(reference, run)
    assert_replay_is_prefix(saved, checkpoint.load(reference))
    recorded = run_dir.read_config(run)  # the start's code, and the resume's with the step it continued from
    assert recorded.code == run_dir.code_version() and recorded.resumed == ({"env_steps": 2000, **recorded.code},)


def test_sigkill_midway_then_resume_is_bit_exact(reference, tmp_path):
    """Run C in a subprocess, killed with SIGKILL after its evaluation at env step 1500 (after the
    checkpoint at 1000): metrics.csv holds a row the checkpoint does not, which resuming drops
    and writes again."""
    run = tmp_path / "C"
    with open(tmp_path / "stderr", "wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "hmp.cli", "train", "--out", str(run)] + ARGS,
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=err,
        )
        deadline = time.time() + 100
        while time.time() < deadline and proc.poll() is None:
            if (
                (run / "checkpoint.msgpack").exists()
                and (run / "metrics.csv").exists()
                and len((run / "metrics.csv").read_text().splitlines()) >= 3
            ):  # header + rows at 0, 1500
                break
            time.sleep(0.02)
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, (tmp_path / "stderr").read_text()
    saved = checkpoint.load(run)
    assert saved.env_steps in (1000, 2000) and not saved.finished
    assert not (run / "params.msgpack").exists()

    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert_same_run(reference, run)
    assert_replay_is_prefix(saved, checkpoint.load(reference))


def test_second_signal_stops_at_once_keeping_the_last_checkpoint(reference, tmp_path, monkeypatch, capsys):
    run = tmp_path / "D"
    wrap_training_env(monkeypatch, lambda env: SendSignals(env, {140: signal.SIGINT, 141: signal.SIGINT}))
    assert main(["train", "--out", str(run)] + ARGS) == 128 + signal.SIGINT
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        err[-1] == f"hmp: stopped by a second SIGINT before the next checkpoint; the checkpoint at env step "
        f"1000 is kept: hmp train --resume {run}"
    )
    assert checkpoint.load(run).env_steps == 1000


def test_a_signal_while_starting_up_checkpoints_as_the_loop_starts(reference, tmp_path, monkeypatch, capfd):
    """A SIGINT before the loop (here while the training environment is made) is not lost to
    Python's KeyboardInterrupt: the run checkpoints at env step 0, exits 130, and resumes to the
    same run as the uninterrupted one."""
    run = tmp_path / "E"
    before = signal.getsignal(signal.SIGINT)  # Python's default_int_handler, or SIG_IGN in a background job

    def interrupted_while_made(env):
        os.kill(os.getpid(), signal.SIGINT)
        return env

    wrap_training_env(monkeypatch, interrupted_while_made)
    assert main(["train", "--out", str(run)] + ARGS) == 128 + signal.SIGINT
    err = capfd.readouterr().err  # the handler writes to file descriptor 2 itself
    assert "hmp: SIGINT while starting up" in err
    assert err.strip().splitlines()[-1] == (
        f"hmp: stopped by SIGINT at env step 0, checkpoint written; continue with: hmp train --resume {run}"
    )
    assert checkpoint.load(run).env_steps == 0
    assert signal.getsignal(signal.SIGINT) is before  # the handlers put back
    monkeypatch.undo()
    assert main(["train", "--resume", str(run)]) == 0
    assert_same_run(reference, run)


def test_resuming_a_finished_run_says_so(reference, capsys):
    before = contents(reference)
    assert main(["train", "--resume", str(reference)]) == 0
    assert "already finished (3000 of 3000 env steps)" in capsys.readouterr().out
    assert contents(reference) == before


# ----- refused input ------------------------------------------------------------------------------


def _damage(run: Path, how: str) -> None:
    file = run / "checkpoint.msgpack"
    data = bytearray(file.read_bytes())
    if how == "missing":
        file.unlink()
    elif how == "truncated":
        file.write_bytes(data[:-1])
    elif how == "flipped":
        data[len(data) // 2] ^= 0x01
        file.write_bytes(bytes(data))
    elif how == "other-format":
        data[8] += 1  # the format version
        file.write_bytes(bytes(data))
    elif how == "incomplete":  # a valid file (checksum and all) that is not a whole checkpoint
        checkpoint.save(run, {"meta": "{}", "learner": {}, "replay": {}})
    elif how == "wrong-observation":  # an episode under way whose observation does not fit the task
        tree = checkpoint.decode(bytes(data))
        meta = json.loads(tree["meta"])
        tree["meta"] = json.dumps(dict(meta, finished=False, obs=[0.0, 0.0, 0.0]))
        checkpoint.save(run, tree)
    elif how == "other-config":
        cfg = json.loads((run / "config.json").read_text())
        cfg["run"]["seed"] = 7
        (run / "config.json").write_text(json.dumps(cfg))


@pytest.mark.parametrize(
    "how, message",
    [
        ("no-folder", "no run folder at"),
        ("missing", "has no checkpoint (checkpoint.msgpack); nothing to resume"),
        ("truncated", "is truncated or padded"),
        ("flipped", "is corrupt (checksum mismatch); refusing to load it"),
        (
            "other-format",
            f"has format version {checkpoint.FORMAT_VERSION + 1}; this hmp reads versions 3, 4, "
            f"{checkpoint.FORMAT_VERSION}",
        ),
        ("incomplete", "lacks parts of a checkpoint"),
        ("wrong-observation", "its observation has shape [3], expected [5]"),
        ("other-config", "was written with another config"),
        ("conflicting-flags", "--resume continues a run with its saved config; drop --steps, --set"),
    ],
)
def test_resume_refuses_bad_input_with_one_line_and_exit_2(reference, tmp_path, how, message, capsys):
    run = tmp_path / "copy"
    if how != "no-folder":
        run.mkdir()
        for p in reference.iterdir():
            (run / p.name).write_bytes(p.read_bytes())
        _damage(run, how)
    before = contents(run) if run.exists() else None
    extra = ["--steps", "10", "--set", "seed=1"] if how == "conflicting-flags" else []
    assert main(["train", "--resume", str(run)] + extra) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert (contents(run) if run.exists() else None) == before


def test_a_version_3_checkpoint_is_read_as_taken_between_episodes(reference, tmp_path):
    """Checkpoints of format 3 (before the episode under way was saved) still load; version 2 does not."""
    tree = checkpoint.decode((reference / "checkpoint.msgpack").read_bytes())
    tree["meta"] = json.dumps({k: v for k, v in json.loads(tree["meta"]).items() if k != "obs"})
    for version in (3, 2):
        run = tmp_path / f"v{version}"
        run.mkdir()
        (run / "checkpoint.msgpack").write_bytes(dataclasses.replace(checkpoint.FRAMING, version=version).encode(tree))
        if version == 3:
            assert "obs" not in checkpoint.load(run).meta and checkpoint.load(run).env_steps == 3000
        else:
            with pytest.raises(
                checkpoint.CheckpointError, match="has format version 2; this hmp reads versions 3, 4, 5"
            ):
                checkpoint.load(run)


def learner_template(config) -> LearnerState:
    """A fresh learner state of ``config`` on cartpole (the structure a checkpoint restores into)."""
    spec = make_env("dmc:cartpole-swingup").spec
    learner = Learner(config.agent, *build_networks(config.agent, spec.action_dim))
    return learner.init(jax.random.PRNGKey(0), spec.obs_dim)


def former_optimizer_states(config, state: LearnerState) -> tuple:
    """The three optimiser states as format 4 kept them (each Adam through optax.flatten), built by
    optax itself from ``state``'s parameters."""
    former = former_optimizers(config.agent, state.policy)
    return tuple(opt.init(params) for opt, params in zip(former, (state.policy, state.critic, state.duals)))


def as_format_4(learner: dict, template: LearnerState, config) -> dict:
    """A format-5 learner state dict rewritten as format 4 wrote it: every Adam's moments raveled
    into one vector in pytree order (what optax.flatten stores), checked against optax's own
    flattened states' layout."""
    state = flax.serialization.from_state_dict(template, learner)

    def ravel(node):
        if isinstance(node, optax.ScaleByAdamState):
            return node._replace(mu=ravel_pytree(node.mu)[0], nu=ravel_pytree(node.nu)[0])
        return node

    state = jax.tree.map(ravel, state, is_leaf=lambda node: isinstance(node, optax.ScaleByAdamState))
    former = former_optimizer_states(config, state)
    for saved, built in zip((state.policy_opt, state.critic_opt, state.dual_opt), former, strict=True):
        shapes = [(keys, np.shape(x)) for keys, x in leaves(flax.serialization.to_state_dict(saved))]
        assert shapes == [(keys, np.shape(x)) for keys, x in leaves(flax.serialization.to_state_dict(built))]
    return flax.serialization.to_state_dict(state)


def test_a_version_4_checkpoint_with_flat_adam_moments_resumes_bit_exact(reference, tmp_path, monkeypatch):
    """Format 4 kept each Adam's moments as one flat vector (optax.flatten); resuming such a
    checkpoint splits them back into trees and continues exactly as the uninterrupted run."""
    run = tmp_path / "B4"
    wrap_training_env(monkeypatch, lambda env: SendSignals(env, {150: signal.SIGTERM}))
    assert main(["train", "--out", str(run)] + ARGS) == 128 + signal.SIGTERM
    monkeypatch.undo()
    saved = checkpoint.load(run)
    tree = checkpoint.decode((run / "checkpoint.msgpack").read_bytes())
    tree["learner"] = as_format_4(tree["learner"], learner_template(saved.config), saved.config)
    assert np.ndim(tree["learner"]["critic_opt"]["1"]["0"]["mu"]) == 1  # the flat layout, not a tree
    (run / "checkpoint.msgpack").write_bytes(dataclasses.replace(checkpoint.FRAMING, version=4).encode(tree))

    assert checkpoint.load(run).version == 4
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert_same_run(reference, run)


def without_selector_temperature(node):
    """A learner state dict as checkpoints were before the learner had Duals.selector_temperature:
    the key absent from the duals and from the dual optimiser's moments over them."""
    if not isinstance(node, dict):
        return node
    return {k: without_selector_temperature(v) for k, v in node.items() if k != "selector_temperature"}


def test_a_checkpoint_from_before_the_selectors_own_temperature_resumes_bit_exact(reference, tmp_path, monkeypatch):
    """A checkpoint whose duals lack selector_temperature (taken before the option existed, where
    no config could use one) resumes as the uninterrupted run."""
    run = tmp_path / "B5"
    wrap_training_env(monkeypatch, lambda env: SendSignals(env, {150: signal.SIGTERM}))
    assert main(["train", "--out", str(run)] + ARGS) == 128 + signal.SIGTERM
    monkeypatch.undo()
    tree = checkpoint.decode((run / "checkpoint.msgpack").read_bytes())
    assert "selector_temperature" in tree["learner"]["duals"]
    tree["learner"] = without_selector_temperature(tree["learner"])
    (run / "checkpoint.msgpack").write_bytes(checkpoint.FRAMING.encode(tree))

    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert_same_run(reference, run)


def uninterrupted_and_stopped(tmp_path: Path, monkeypatch, args: list[str]) -> Path:
    """``hmp train args`` run to the end in tmp_path/A, and again in tmp_path/B stopped by SIGTERM
    after 150 environment steps (checkpointed there); returns B."""
    assert main(["train", "--out", str(tmp_path / "A")] + args) == 0
    run = tmp_path / "B"
    wrap_training_env(monkeypatch, lambda env: SendSignals(env, {150: signal.SIGTERM}))
    assert main(["train", "--out", str(run)] + args) == 128 + signal.SIGTERM
    monkeypatch.undo()
    return run


def test_resume_with_the_selectors_own_temperature_is_bit_exact(tmp_path, monkeypatch):
    """With mpo.epsilon_selector_target the learner keeps one more dual; a run stopped by SIGTERM
    and resumed ends as the uninterrupted one, that dual and its Adam moments included."""
    args = ARGS[:3] + ["hmp-nkcd"] + ARGS[4:] + ["--set", "mpo.epsilon_selector_target=0.1"]
    run = uninterrupted_and_stopped(tmp_path, monkeypatch, args)
    assert np.ndim(checkpoint.load(run).learner["duals"]["selector_temperature"]) == 0
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert_same_run(tmp_path / "A", run)


def test_a_checkpoint_from_before_the_actors_critic_resumes_bit_exact(tmp_path, monkeypatch):
    """A checkpoint whose learner state lacks actor_critic and whose config lacks agent.behaviour
    (taken before the field existed, when every run acted by the selector) resumes acting by the
    selector, as the uninterrupted run that acted so."""
    args = ARGS[:3] + ["hmp-nkcd"] + ARGS[4:] + ["--set", "agent.behaviour=selector"]
    run = uninterrupted_and_stopped(tmp_path, monkeypatch, args)
    tree = checkpoint.decode((run / "checkpoint.msgpack").read_bytes())
    assert "actor_critic" in tree["learner"]
    del tree["learner"]["actor_critic"]
    meta = json.loads(tree["meta"])  # and its config, which predates the field too, as config.json's does
    del meta["config"]["agent"]["behaviour"]
    tree["meta"] = json.dumps(meta)
    (run / "checkpoint.msgpack").write_bytes(checkpoint.FRAMING.encode(tree))
    saved = json.loads((run / "config.json").read_text())
    del saved["run"]["agent"]["behaviour"]
    (run / "config.json").write_text(json.dumps(saved))
    assert checkpoint.load(run).config.agent.behaviour == "selector"
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert_same_run(tmp_path / "A", run)


def test_resume_with_the_critic_behaviour_is_bit_exact(tmp_path, monkeypatch):
    """With agent.behaviour=critic the actors choose components by a critic the learner keeps
    beside their policy (LearnerState.actor_critic); a run stopped by SIGTERM and resumed ends as
    the uninterrupted one."""
    args = ARGS[:3] + ["hmp-nkcd"] + ARGS[4:] + ["--set", "agent.behaviour=critic"]
    run = uninterrupted_and_stopped(tmp_path, monkeypatch, args)
    assert checkpoint.load(run).learner["actor_critic"] is not None
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert_same_run(tmp_path / "A", run)


def test_a_flat_moment_of_the_wrong_size_is_refused_in_one_line(reference, tmp_path, capsys):
    run = tmp_path / "bad4"
    run.mkdir()
    for p in reference.iterdir():
        (run / p.name).write_bytes(p.read_bytes())
    tree = checkpoint.decode((run / "checkpoint.msgpack").read_bytes())
    tree["meta"] = json.dumps(json.loads(tree["meta"]) | {"finished": False})
    config = checkpoint.load(run).config
    learner = as_format_4(tree["learner"], learner_template(config), config)
    learner["critic_opt"]["1"]["0"]["mu"] = learner["critic_opt"]["1"]["0"]["mu"][:-1]
    tree["learner"] = learner
    (run / "checkpoint.msgpack").write_bytes(dataclasses.replace(checkpoint.FRAMING, version=4).encode(tree))
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "does not fit this config" in err and len(err.splitlines()) == 1, err


def test_out_folder_holding_a_run_is_refused(reference, capsys):
    before = contents(reference)
    assert main(["train", "--out", str(reference)] + ARGS) == 2
    err = capsys.readouterr().err.strip()
    # A finished run: nothing to resume, so the line offers --overwrite alone.
    assert (
        "already holds a run" in err and "--resume" not in err and "--overwrite" in err and len(err.splitlines()) == 1
    )
    assert contents(reference) == before


# ----- the non-finite guard -----------------------------------------------------------------------


class NaNReward(WrappedEnv):
    """The training environment with a NaN reward on one env.step call."""

    def __init__(self, env, at: int):
        super().__init__(env)
        self.at = at

    def step(self, action):
        self.calls += 1
        step = self.env.step(action)
        return (
            step
            if self.calls != self.at
            else type(step)(step.obs, float("nan"), step.terminated, step.truncated, step.info)
        )


def test_nan_reward_stops_with_exit_3_keeping_the_last_checkpoint(reference, tmp_path, monkeypatch, capsys):
    run = tmp_path / "E"
    wrap_training_env(monkeypatch, lambda env: NaNReward(env, 140))  # reward of the step from env step 1112
    assert main(["train", "--out", str(run)] + ARGS) == 3
    err = capsys.readouterr().err.strip()
    assert (
        err == f"hmp: error: non-finite reward from the environment (env step 1112); "
        f"the last good checkpoint (env step 1000) is kept in {run}"
    )
    saved = checkpoint.load(run)
    assert saved.env_steps == 1000 and np.isfinite(saved.replay["reward"]).all()
    assert [r["env_steps"] for r in csv.DictReader(open(run / "metrics.csv"))] == ["0"]


def test_non_finite_learner_state_is_never_captured(reference, tmp_path, monkeypatch, capsys):
    """The loop refuses to checkpoint a learner state with an Inf, naming the leaf as the file
    would (checkpoint.non_finite_leaf), and keeps the last good checkpoint."""
    config = checkpoint.load(reference).config
    from hmp.learner import Learner
    from hmp.networks import build_networks

    env = make_env(config.env, 0, config.action_repeat)
    learner = Learner(config.agent, *build_networks(config.agent, env.spec.action_dim))
    state = learner.init(jax.random.PRNGKey(0), env.spec.obs_dim)
    bad = state._replace(duals=state.duals._replace(temperature=np.float32(np.inf)))
    assert checkpoint.non_finite_leaf(state) is None
    assert checkpoint.non_finite_leaf(bad) == "['duals']['temperature']"
    replay = SequenceReplay(10, env.spec.obs_dim, env.spec.action_dim, 3)
    args = (
        jax.random.PRNGKey(1),
        replay,
        np.random.default_rng(0),
        env,
        env,
        checkpoint.Counters(),
        checkpoint.Progress(),
    )
    checkpoint.encode(checkpoint.capture(config, state, *args))  # a good state is captured

    real, checked = checkpoint.non_finite_leaf, []

    def inf_after_the_first(state):  # the state of the first checkpoint is good, later ones hold an Inf
        checked.append(state)
        return real(state if len(checked) == 1 else state._replace(duals=state.duals._replace(temperature=np.inf)))

    monkeypatch.setattr(checkpoint, "non_finite_leaf", inf_after_the_first)
    run = tmp_path / "run"
    assert main(["train", "--out", str(run)] + ARGS) == 3
    err = capsys.readouterr().err.strip()
    assert "non-finite learner state ['duals']['temperature'] at learner update" in err, err
    assert "(env step 2000); the last good checkpoint (env step 1000) is kept" in err, err
    assert checkpoint.load(run).env_steps == 1000


# ----- atomic writes ------------------------------------------------------------------------------


def test_failed_write_keeps_the_old_file_and_leaves_no_partial_file(tmp_path, monkeypatch):
    target = tmp_path / "checkpoint.msgpack"
    run_dir.atomic_write(target, b"old")

    def fail(fd):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", fail)
    with pytest.raises(OSError):
        run_dir.atomic_write(target, b"new" * 1000)
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.msgpack"]


def test_kill_during_a_checkpoint_write_leaves_the_previous_checkpoint(tmp_path):
    """A process killed by SIGKILL after writing the new checkpoint's bytes, before the rename."""
    code = (
        "import os, signal, sys, numpy as np\n"
        "from hmp import checkpoint\n"
        "checkpoint.save(sys.argv[1], {'meta': 'first', 'x': np.arange(10)})\n"
        "os.fsync = lambda fd: os.kill(os.getpid(), signal.SIGKILL)\n"
        "checkpoint.save(sys.argv[1], {'meta': 'second', 'x': np.zeros(10**6)})\n"
    )
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=REPO, capture_output=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    tree = checkpoint.decode((tmp_path / "checkpoint.msgpack").read_bytes())
    assert tree["meta"] == "first" and tree["x"].tolist() == list(range(10))


# ----- environments: the random state between episodes is all there is -------------------------


def _episode(env, actions) -> np.ndarray:
    out = [env.reset()]
    for action in actions:
        step = env.step(action)
        out.append(np.append(step.obs, [step.reward, step.terminated, step.truncated]))
        if step.terminated or step.truncated:
            break
    return np.concatenate(out)


@pytest.mark.parametrize("name", ["dmc:cartpole-swingup", "gym:Hopper-v5", "metaworld:reach-v3", "anymal:walk"])
def test_env_state_between_episodes_restores_the_next_episodes_exactly(name):
    env = make_env(name, seed=3, action_repeat=2)
    actions = np.random.default_rng(0).uniform(-1, 1, (30, env.spec.action_dim))
    _episode(env, actions)  # the random stream has moved on from the seed
    state = json.loads(json.dumps(env.get_state()))  # as the checkpoint stores it
    expected = [_episode(env, actions), _episode(env, actions)]
    restored = make_env(name, seed=3, action_repeat=2)
    restored.set_state(state)
    for want in expected:
        assert _episode(restored, actions).tobytes() == want.tobytes()


def test_anymal_state_mid_episode_continues_the_episode_exactly():
    """ANYmal's state taken during an episode (resumes_mid_episode) continues it bit for bit: the
    rest of that episode and the next one, from a fresh environment of another seed."""
    env = make_env("anymal:walk", seed=3, action_repeat=2)
    assert env.resumes_mid_episode
    rng = np.random.default_rng(int(np.random.default_rng().integers(2**31)))  # fresh inputs each run
    actions = rng.uniform(-1, 1, (60, env.spec.action_dim))
    env.reset()
    for action in actions[: rng.integers(1, 40)]:
        if env.step(action).terminated:
            env.reset()
    state = json.loads(json.dumps(env.get_state()))  # as the checkpoint stores it

    def rest(env) -> np.ndarray:
        out = []
        for action in actions:
            step = env.step(action)
            out.append(np.append(step.obs, [step.reward, step.terminated, step.truncated]))
            if step.terminated or step.truncated:
                break
        return np.concatenate(out + [_episode(env, actions)])

    expected = rest(env)
    restored = make_env("anymal:walk", seed=8, action_repeat=2)
    restored.reset()  # a different episode under way, which set_state replaces
    restored.set_state(state)
    assert rest(restored).tobytes() == expected.tobytes()


def test_a_mujoco_state_of_the_wrong_size_is_refused():
    env = make_env("anymal:walk", seed=0)
    state = env.get_state()
    with pytest.raises(ValueError, match="a MuJoCo state of 3 values, expected"):
        env.set_state(dict(state, physics=[0.0, 0.0, 0.0]))


def test_gym_state_before_the_first_reset_is_its_seed():
    env = make_env("gym:Hopper-v5", seed=5)
    state = env.get_state()
    assert state == {"seed": 5}
    other = make_env("gym:Hopper-v5", seed=9)
    other.set_state(state)
    assert other.reset().tobytes() == env.reset().tobytes()


# ----- property tests -----------------------------------------------------------------------------

_dtypes = st.sampled_from([np.float32, np.float64, np.int32, np.int64, np.uint32, np.uint8, np.bool_])
_arrays = _dtypes.flatmap(lambda dt: hnp.arrays(dt, hnp.array_shapes(min_dims=0, max_dims=3, max_side=5)))
_names = st.text("abcdefgh_0123456789", min_size=1, max_size=8)
_trees = st.recursive(_arrays, lambda inner: st.dictionaries(_names, inner, min_size=1, max_size=4), max_leaves=12)


@settings(max_examples=30, deadline=None)
@given(tree=st.dictionaries(_names, _trees, min_size=1, max_size=4))
def test_checkpoint_round_trip_of_random_pytrees(tree):
    back = checkpoint.decode(checkpoint.encode(tree))
    assert jax.tree.structure(back) == jax.tree.structure(tree)
    for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(back), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_any_flipped_byte_or_truncation_is_refused(data):
    blob = checkpoint.encode({"meta": "{}", "x": np.arange(20, dtype=np.float32)})
    if data.draw(st.booleans()):
        cut = data.draw(st.integers(0, len(blob) - 1))
        damaged = blob[:cut]
    else:
        at, bit = data.draw(st.integers(0, len(blob) - 1)), data.draw(st.integers(0, 7))
        damaged = blob[:at] + bytes([blob[at] ^ (1 << bit)]) + blob[at + 1 :]
    with pytest.raises(checkpoint.CheckpointError) as error:
        checkpoint.decode(damaged, "ckpt")
    assert "\n" not in str(error.value)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(capacity=st.integers(3, 20), adds=st.integers(0, 45), seed=st.integers(0, 2**31))
def test_replay_state_round_trip(capacity, adds, seed):
    rng = np.random.default_rng(seed)
    replay = SequenceReplay(capacity, 3, 2, 3)
    for _ in range(adds):
        replay.add(
            obs=rng.normal(size=3),
            action=rng.uniform(-1, 1, 2),
            reward=rng.normal(),
            discount=1.0,
            end=float(rng.uniform() < 0.2),
            next_obs=rng.normal(size=3),
            behaviour_log_prob=rng.normal(),
        )
    copy = SequenceReplay(capacity, 3, 2, 3)
    copy.restore(checkpoint.decode(checkpoint.encode({"replay": replay.state()}))["replay"])
    assert (copy.size, copy.cursor) == (replay.size, replay.cursor)
    for f in FIELDS:
        assert copy.data[f][: copy.size].tobytes() == replay.data[f][: replay.size].tobytes()
    if replay.can_sample():  # the same draws from the same generator state give the same batches
        a, b = (r.sample(np.random.default_rng(seed), 4, 2) for r in (replay, copy))
        assert all(a[f].tobytes() == b[f].tobytes() for f in FIELDS)


_overrides = st.fixed_dictionaries(
    {},
    optional={
        "seed": st.integers(0, 2**31),
        "steps": st.integers(1, 10**7),
        "checkpoint_every": st.integers(1, 10**6),
        "critic.learning_rate": st.floats(1e-8, 1.0),
        "mpo.epsilon": st.floats(1e-6, 1.0),
        "selector.conditional": st.booleans(),
        "learner.batch_size": st.integers(1, 512),
        "critic.layers": st.lists(st.integers(1, 1024), min_size=1, max_size=4),
        "components.0.sigma_ini": st.floats(1e-4, 10.0),
        "out": st.none() | st.text("abc/_-", min_size=1, max_size=8),
    },
)


@settings(max_examples=60, deadline=None)
@given(name=st.sampled_from(["mpo", "rhpo", "hmp-nc", "hmp-nkcd"]), overrides=_overrides)
def test_config_round_trip_with_random_overrides(name, overrides):
    text = lambda v: json.dumps(v) if isinstance(v, (list, str)) or v is None else repr(v)  # noqa: E731
    items = [f"{k}={text(v)}" for k, v in overrides.items()]
    config = apply_overrides(RunConfig(preset=name, agent=preset(name)), items)
    assert from_dict(RunConfig, json.loads(json.dumps(to_dict(config)))) == config  # as config.json stores it
    assert config.seed == overrides.get("seed", 0)
