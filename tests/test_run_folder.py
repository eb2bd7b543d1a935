"""The run folder as later commands read it back: one writer (the lock, with two real processes),
checksummed parameters, and ``hmp report`` on a short finished mixture run, on a cut-off last
metrics row and when it fails.

One short hmp-nc run (action repeat 8: 125 agent steps per episode, 1000 env steps) is shared;
its learning never starts (min_replay 1000), so it has no learner columns, like the probe's
`hmp train --steps 1000`. Tests that damage it work on copies.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import flax.serialization
import pytest

from conftest import TINY
from hmp import run_dir
from hmp.cli import main

REPO = Path(__file__).resolve().parents[1]
SETTINGS = TINY + ["learner.min_replay=1000", "action_repeat=8", "eval_every=1000", "eval_episodes=1"]


def train_args(out, steps=1000) -> list[str]:
    args = ["train", "--preset", "hmp-nc", "--steps", str(steps), "--no-progress", "--out", str(out)]
    for item in SETTINGS:
        args += ["--set", item]
    return args


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("short") / "run"
    assert main(train_args(run)) == 0
    return run


@pytest.fixture
def copy(short_run, tmp_path):
    target = tmp_path / "run"
    shutil.copytree(short_run, target)
    return target


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("hmp: error: ") and "error: hmp" not in err, err
    return err


# ----- one writer ------------------------------------------------------------------------------------


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "hmp.cli", *args]


def test_config_records_the_code_that_ran(short_run, tmp_path):
    """config.json names hmp's commit (this checkout's, as git tells it) and whether hmp/ was modified;
    outside a git checkout both are None."""
    code = json.loads((short_run / run_dir.CONFIG).read_text())["code"]
    git = ["git", "-C", str(REPO)]
    head = subprocess.run(git + ["rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode != 0:
        assert code["commit"] is None and code["modified"] is None
    else:
        assert head.stdout.startswith(code["commit"]) and len(code["commit"]) == 7
        changes = subprocess.run(git + ["status", "--porcelain", "--", "hmp"], capture_output=True, text=True).stdout
        assert code["modified"] == bool(changes.strip())
    package = tmp_path / "copy" / "hmp"  # the same module, copied out of the checkout
    shutil.copytree(REPO / "hmp", package, ignore=shutil.ignore_patterns("__pycache__"))
    out = subprocess.run(
        [sys.executable, "-c", "from hmp import run_dir; import json; print(json.dumps(run_dir.code_version()))"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=dict(os.environ, PYTHONPATH=str(package.parent), GIT_CEILING_DIRECTORIES=str(tmp_path)),
    )
    assert json.loads(out.stdout) == {"hmp": code["hmp"], "commit": None, "modified": None}, out.stderr


def test_a_second_process_on_a_run_folder_is_refused_naming_the_holder(tmp_path):
    run = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    first = subprocess.Popen(
        cli(*train_args(run, steps=1_000_000)), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        deadline = time.time() + 120
        while not (run / run_dir.LOCK).is_file() or (run / run_dir.LOCK).read_text().strip() != str(first.pid):
            assert first.poll() is None and time.time() < deadline, "the first trainer never took the lock"
            time.sleep(0.2)
        for args in (train_args(run, steps=400) + ["--overwrite"], ["train", "--resume", str(run)]):
            second = subprocess.run(cli(*args), env=env, capture_output=True, text=True, timeout=120)
            err = second.stderr.strip()
            assert second.returncode == 2 and len(err.splitlines()) == 1, err
            assert err == (
                f"hmp: error: {run} is in use by process {first.pid} (one writer per run folder); "
                "wait for it to end or stop it"
            ), err
        assert first.poll() is None  # untouched by the refused ones
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    assert run_dir.lock_holder(run) is None  # the OS released it with the process
    with run_dir.locked([run]):
        assert run_dir.lock_holder(run) == f"process {os.getpid()}"


def test_report_warns_about_a_folder_that_is_being_trained(copy, capsys):
    with run_dir.locked([copy]):
        assert main(["report", str(copy), "--no-tsne"]) == 0
    err = capsys.readouterr().err
    assert f"hmp: warning: {copy} is being trained by process {os.getpid()}; reporting its rows so far" in err
    results = json.loads((copy / "report" / "results.json").read_text())
    assert results["in_training"] == {str(copy): f"process {os.getpid()}"}


# ----- checksummed parameters ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "where, message",
    [
        (0, "is not an hmp parameters file"),  # the magic
        (8, "has format version"),
        (-100, "is corrupt (checksum mismatch)"),  # the payload: the probe's flipped byte
        ("truncate", "is truncated or padded"),
    ],
)
def test_a_damaged_params_file_is_refused_with_one_line_naming_it(copy, where, message, capsys):
    file = copy / run_dir.PARAMS
    data = bytearray(file.read_bytes())
    if where == "truncate":
        del data[-10:]
    else:
        data[where] ^= 0x01
    file.write_bytes(bytes(data))
    assert main(["eval", str(copy), "--episodes", "1"]) == 2
    err = one_error_line(capsys)
    assert f"{file} {message}" in err


def test_params_of_another_config_are_refused(copy, capsys):
    config = json.loads((copy / run_dir.CONFIG).read_text())
    config["run"]["agent"]["components"][0]["layers"] = [7]
    (copy / run_dir.CONFIG).write_text(json.dumps(config))
    for command in (["eval", str(copy), "--episodes", "1"], ["report", str(copy), "--no-tsne"]):
        assert main(command) == 2
        assert f"{copy / run_dir.PARAMS} does not fit the networks of {copy / run_dir.CONFIG}" in one_error_line(capsys)
    assert not (copy / "report").exists()


def test_unframed_params_from_older_runs_load_with_a_warning(copy, capsys):
    tree = run_dir.load_params(copy)
    (copy / run_dir.PARAMS).write_bytes(flax.serialization.msgpack_serialize(tree))
    assert main(["eval", str(copy), "--episodes", "1"]) == 0
    assert "has no checksum (written before hmp framed parameters); loaded unverified" in capsys.readouterr().err


# ----- hmp report ----------------------------------------------------------------------------------------


def test_report_on_a_short_mixture_run_without_learner_columns(copy, capsys):
    assert main(["report", str(copy), "--no-tsne"]) == 0
    results = json.loads((copy / "report" / "results.json").read_text())
    assert results["figures"]["usage"][0]["png"] == "usage_dmc-cartpole-swingup_hmp-nc.png"
    assert (copy / "report" / "usage_dmc-cartpole-swingup_hmp-nc.png").is_file()
    assert results["tasks"]["dmc:cartpole-swingup"]["variants"]["hmp-nc"]["env_steps"] == [1000]


def test_report_leaves_out_a_cut_off_last_row_and_says_so(copy, capsys):
    metrics = copy / run_dir.METRICS
    lines = metrics.read_bytes().splitlines(keepends=True)
    metrics.write_bytes(b"".join(lines[:-1]) + lines[-1][:-25])  # killed while appending the last row
    previous = int(lines[-2].split(b",")[0])
    assert main(["report", str(copy), "--no-tsne"]) == 0
    assert f"hmp: warning: the last row of {metrics} is incomplete (cut off mid-write); left out" in (
        capsys.readouterr().err
    )
    results = json.loads((copy / "report" / "results.json").read_text())
    assert results["incomplete_last_rows"] == [str(metrics)]
    assert results["tasks"]["dmc:cartpole-swingup"]["variants"]["hmp-nc"]["env_steps"] == [previous]
    assert "Incomplete: the last row of" in (copy / "report" / "results.md").read_text()


def _cut_first_row(lines: list[bytes]) -> list[bytes]:
    return [lines[0], b",".join(lines[1].split(b",")[:5]) + b"\n", *lines[2:]]


@pytest.mark.parametrize(
    "damage, message",
    [
        (
            lambda lines: [lines[0], b"abc" + lines[1][lines[1].index(b",") :], *lines[2:]],
            "line 2: env_steps is 'abc', not a number; refusing to report it",
        ),
        (lambda lines: [b"\xff\xfe\x00\x17garbage\n"], "is not a metrics CSV (byte 0 is not text)"),
        (_cut_first_row, "line 2: 5 cells where the header has"),
    ],
)
def test_a_damaged_metrics_file_is_one_line_naming_it(copy, damage, message, capsys):
    metrics = copy / run_dir.METRICS
    metrics.write_bytes(b"".join(damage(metrics.read_bytes().splitlines(keepends=True))))
    assert main(["report", str(copy), "--no-tsne"]) == 2
    err = one_error_line(capsys)
    assert f"hmp: error: {metrics}" in err and message in err, err


def test_a_failing_report_writes_nothing(copy, monkeypatch, capsys):
    import hmp.analysis.episode

    def fail(*args, **kwargs):
        raise ValueError("no episode today")

    monkeypatch.setattr(hmp.analysis.episode, "plot_episode", fail)  # after the curves and usage PNGs
    before = sorted(p.name for p in copy.iterdir())
    with pytest.raises(ValueError, match="no episode today"):  # not hmp's own check: a bug, with its traceback
        main(["report", str(copy), "--no-tsne"])
    assert sorted(p.name for p in copy.iterdir()) == before  # no report/, no staging folder left
