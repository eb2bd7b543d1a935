"""Failures while training or writing: a full disk, a non-finite action, a SIGTERM right after
config.json, filesystem errors of every command, a sweep's early refusals; and --mixture lists.

Training runs are short and never reach the learner (min_replay above their agent steps), so they
cost an actor compilation and a few episodes: mpo, action repeat 8, 125 agent steps per episode.
"""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import pytest

import hmp.loop
from conftest import CHECKPOINTED
from hmp import checkpoint, run_dir, sweep
from hmp.cli import main
from hmp.presets import parse_mixture


def train_args(out, steps=2000) -> list[str]:
    args = ["train", "--preset", "mpo", "--steps", str(steps), "--no-progress", "--out", str(out)]
    for item in CHECKPOINTED:
        args += ["--set", item]
    return args


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("hmp: error: ") and "error: hmp" not in err, err
    return err


class FullFile:
    """A file open for writing on a full disk: write() fails as the OS's would (no file named)."""

    def __init__(self, file):
        self.file = file

    def write(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name):
        return getattr(self.file, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.file.close()


def test_a_full_disk_while_training_names_the_file_what_is_kept_and_how_to_resume(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run with space"
    opened = []

    def open_on_a_filling_disk(file, mode="r", *args, **kwargs):
        handle = open(file, mode, *args, **kwargs)
        if str(file).endswith("checkpoint.msgpack.tmp"):
            opened.append(file)
            if len(opened) == 2:  # the disk fills up after the first checkpoint
                return FullFile(handle)
        return handle

    monkeypatch.setattr(run_dir, "open", open_on_a_filling_disk, raising=False)
    assert main(train_args(run)) == 2
    err = one_error_line(capsys)
    assert err == (
        f"hmp: error: cannot write {run}/checkpoint.msgpack.tmp: No space left on device; the checkpoint "
        f"at env step 1000 is kept; continue with: hmp train --resume '{run}'"
    ), err
    assert checkpoint.load(run).env_steps == 1000 and not list(run.glob("*.tmp"))
    monkeypatch.undo()
    assert main(["train", "--resume", str(run)]) == 0  # room again: the printed command goes on
    assert checkpoint.load(run).finished


def test_a_non_finite_action_stops_the_run_with_exit_3(tmp_path, monkeypatch, capsys):
    make_act = hmp.loop.Actor.make_act

    def nan_actions(actor, behaviour):
        act = make_act(actor, behaviour)
        return lambda params, obs, key: (act(params, obs, key)[0] * jnp.nan, *act(params, obs, key)[1:])

    monkeypatch.setattr(hmp.loop.Actor, "make_act", nan_actions)
    run = tmp_path / "run"
    assert main(train_args(run)) == 3
    assert one_error_line(capsys) == (
        f"hmp: error: non-finite action from the policy at agent step 0 (env step 0); "
        f"no checkpoint was written yet; metrics so far are in {run}"
    )


def test_sigterm_right_after_config_json_checkpoints_and_resumes(tmp_path, monkeypatch, capsys):
    write_config = run_dir.write_config

    def then_sigterm(*args):
        write_config(*args)
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(run_dir, "write_config", then_sigterm)
    run = tmp_path / "run"
    assert main(train_args(run, steps=1000)) == 128 + signal.SIGTERM
    err = capsys.readouterr().err
    assert f"stopped by SIGTERM at env step 0, checkpoint written; continue with: hmp train --resume {run}" in err
    monkeypatch.undo()
    assert main(["train", "--resume", str(run)]) == 0
    assert checkpoint.load(run).finished


@pytest.mark.parametrize(
    "args, message",
    [
        (lambda tmp: train_args(tmp / "afile" / "sub"), "Not a directory"),
        (lambda tmp: train_args(tmp / ("x" * 300)), "File name too long"),
        (lambda tmp: ["report", str(tmp / "report_me"), "--out", str(tmp / "afile" / "sub")], "Not a directory"),
    ],
)
def test_filesystem_errors_are_one_line_naming_the_file(args, message, tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    if "report" in args(tmp_path):
        assert main(train_args(tmp_path / "report_me", steps=1000)) == 0
        capsys.readouterr()
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    assert main(args(tmp_path)) == 2
    err = one_error_line(capsys)
    assert message in err and str(tmp_path) in err and "run the command again: hmp " in err, err
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before  # nothing written, no staging folder left


@pytest.mark.parametrize("command", [["presets"], ["train", "--print-config"]])
def test_a_closed_stdout_is_not_an_error(command):
    """`hmp presets | head -0`: the reader is gone before hmp writes; it exits 0 without a word."""
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    process = subprocess.Popen(
        [sys.executable, "-m", "hmp.cli", *command], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env
    )
    process.stdout.close()  # before the interpreter has even imported hmp
    err = process.stderr.read().decode()
    assert process.wait(timeout=120) == 0 and err == "", err


def test_an_os_error_that_names_no_file_says_what_it_is(monkeypatch, capsys):
    def no_cluster(args):
        raise ConnectionError("could not connect to the Ray cluster at bogus:1")

    monkeypatch.setattr(sweep, "main", no_cluster)
    assert main(sweep_args("sweeps/never") + ["--ray-address", "bogus:1"]) == 2
    err = one_error_line(capsys)
    assert err.startswith("hmp: error: could not connect to the Ray cluster at bogus:1; ") and "a file" not in err, err


def sweep_args(out) -> list[str]:
    return ["sweep", "smoke", "--tasks", "dmc:cartpole-swingup", "--seeds", "0", "--steps", "1000", "--out", str(out)]


def test_a_sweep_onto_a_file_or_without_ray_is_refused_before_writing(tmp_path, monkeypatch, capsys):
    (tmp_path / "afile").write_text("")
    assert main(sweep_args(tmp_path / "afile")) == 2
    assert "--out" in one_error_line(capsys)
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    assert main(sweep_args(tmp_path / "sweep") + ["--ray-address", "local"]) == 2
    assert '--ray-address needs ray: pip install "hmp-jax[ray]"' in one_error_line(capsys)
    assert not (tmp_path / "sweep").exists()  # no sweep.json


def test_a_second_sweep_on_a_folder_is_refused_naming_the_holder(tmp_path, capsys):
    with run_dir.locked([tmp_path / "sweep"]):
        assert main(sweep_args(tmp_path / "sweep")) == 2
    assert f"is in use by process {os.getpid()}" in one_error_line(capsys)
    assert not (tmp_path / "sweep" / sweep.SWEEP_FILE).exists()


# ----- --mixture ---------------------------------------------------------------------------------------


def test_mixture_lists_and_refused_keys():
    (head,) = parse_mixture(["gaussian:layers=200x100,sigma_ini=0.5"])
    assert head.layers == (200, 100) and head.sigma_ini == 0.5
    assert parse_mixture(["categorical:layers=64"])[0].layers == (64,)
    for token, message in (
        ("gaussian:kind=categorical", "unknown key 'kind'"),
        ("gaussian:sigma=1", "unknown key 'sigma'"),
        ("gaussian:sigma_ini=1,sigma_ini=2", "sigma_ini given twice"),
        ("gaussian:layers=[200,200]", "(a list: layers=200x200)"),
    ):
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
            parse_mixture([token])


def test_argparse_errors_have_one_prefix(capsys):
    assert main(["train", "--steps", "x"]) == 2
    assert one_error_line(capsys) == "hmp: error: train: argument --steps: invalid int value: 'x'"
