"""hmp sweep: refused input, the sweep file, trial states and the command built for each, local runs
(slots, failures, an interrupted sweep resumed and then skipped as finished) and Ray Tune mode.

The real trainings are the ``smoke`` experiment (tiny networks) on cartpole with action repeat 8
(1000-step episodes of 125 agent steps), seeds 0-1 trained together, 2000 env steps, a checkpoint
at every episode end; they share one JAX compilation cache. The other runner tests use stand-in
commands (``sweep.train_command`` replaced), which cost no training.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hmp import checkpoint, experiments, run_dir, sweep
from hmp.config import RunConfig, from_dict, to_dict

TASK = "dmc:cartpole-swingup"
SETS = ["learner.min_replay=100", "eval_every=1000", "eval_episodes=1", "action_repeat=8", "checkpoint_every=1000"]
BASE = ["smoke", "--tasks", TASK, "--seeds", "0-1", "--steps", "2000"] + [f"--set={item}" for item in SETS]
SWEEP = [sys.executable, "-m", "hmp.cli", "sweep"]


@contextlib.contextmanager
def sweep_process(argv: list[str], log, cwd):
    """A sweep subprocess that is stopped (its trials too) if the test fails while it runs."""
    process = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=cwd)
    try:
        yield process
    finally:
        if process.poll() is None:
            for _ in range(2):  # the sweep forwards signals to its trials; the second stops them at once
                process.send_signal(signal.SIGINT)
                time.sleep(1)
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    sweep.add_arguments(parser)
    return parser.parse_args(argv)


def smoke_trials() -> list:
    return experiments.get("smoke").trials([TASK], (0, 1), 2000, SETS)


def fake_checkpoint(run: Path, finished: bool) -> None:
    """A checkpoint file that checkpoint.load accepts: only its meta part matters to a sweep."""
    run.mkdir(parents=True, exist_ok=True)
    meta = {"finished": finished, "config": to_dict(RunConfig()), "loop": {"env_steps": 1000}}
    checkpoint.save(run, {"meta": json.dumps(meta), "learner": {}, "replay": {}})


def env_steps(run: Path) -> list[int]:
    return [int(row["env_steps"]) for row in csv.DictReader(open(run / "metrics.csv"))]


# ----- input --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "experiment, extra, message",
    [
        ("smoke", ["--seeds", "0-a"], "--seeds '0-a'"),
        ("smoke", ["--seeds", "1,1"], "distinct"),
        ("nope", [], "unknown experiment 'nope'"),
        ("smoke", ["--tasks", "dmc:nope"], "unknown environment 'dmc:nope'"),
        ("smoke", ["--steps", "0"], "--steps must be >= 1"),
        ("smoke", ["--parallel", "0"], "--parallel must be >= 1"),
        ("smoke", ["--cpus-per-trial", "2"], "--cpus-per-trial needs --ray-address"),
        ("smoke", ["--set", "seed=3"], "seed is set by the experiment"),
        ("smoke", ["--set", "critic.nope=3"], "unknown config key critic.nope"),
        ("smoke", ["--variants", "mpo", "nope"], "unknown variant 'nope'"),
    ],
)
def test_bad_input_is_refused_before_anything_is_written(experiment, extra, message, tmp_path):
    argv = [experiment, "--tasks", TASK, "--seeds", "0-1", "--steps", "1000", "--out", str(tmp_path / "s")] + extra
    with pytest.raises(ValueError, match=message):
        sweep.main(parse(argv))
    assert not (tmp_path / "s").exists()


def test_sweep_file_is_written_once_and_another_command_is_refused(tmp_path):
    spec = sweep.Spec("smoke", (TASK,), (0, 1), 2000, ("eval_every=1000",))
    sweep.check_sweep_file(tmp_path, spec)
    assert json.loads((tmp_path / "sweep.json").read_text()) == {
        "experiment": "smoke",
        "tasks": [TASK],
        "seeds": [0, 1],
        "steps": 2000,
        "overrides": ["eval_every=1000"],
        "variants": [],
    }
    sweep.check_sweep_file(tmp_path, spec)  # the same command: resumed
    changes = [
        ("seeds", (0, 1, 2)),
        ("steps", 3000),
        ("overrides", ()),
        ("tasks", (TASK, "dmc:cheetah-run")),
        ("variants", ("mpo",)),
    ]
    for field, value in changes:
        with pytest.raises(ValueError, match=rf"holds another sweep \({field}: .* there, .* given\)"):
            sweep.check_sweep_file(tmp_path, sweep.Spec(**{**vars(spec), field: value}))
    for text in ("{not json", "[1, 2]"):
        (tmp_path / "sweep.json").write_text(text)
        with pytest.raises(ValueError, match="not a readable sweep file"):
            sweep.check_sweep_file(tmp_path, spec)


def test_resume_command_repeats_the_sweep(tmp_path):
    spec = sweep.Spec("smoke", (TASK, "dmc:cheetah-run"), (0, 3), 2000, ("eval_every=1000",))
    args = parse(shlex.split(spec.command(tmp_path / "a b", ("--parallel", "3")))[2:])
    assert (args.experiment, args.tasks, args.seeds, args.steps, args.out, args.overrides, args.parallel) == (
        "smoke",
        [TASK, "dmc:cheetah-run"],
        "0,3",
        2000,
        str(tmp_path / "a b"),
        ["eval_every=1000"],
        3,
    )


# ----- trial states and commands ------------------------------------------------------------------


def test_trial_state_comes_from_every_seeds_checkpoint(tmp_path):
    trial = smoke_trials()[0]
    folder = tmp_path / trial.relative_dir
    assert sweep.trial_state(folder, trial.seeds) == sweep.NEW
    fake_checkpoint(folder / "seed_0", finished=False)
    assert sweep.trial_state(folder, trial.seeds) == sweep.NEW  # seed 1 has none: nothing to resume together
    fake_checkpoint(folder / "seed_1", finished=True)
    assert sweep.trial_state(folder, trial.seeds) == sweep.RESUME
    fake_checkpoint(folder / "seed_0", finished=True)
    assert sweep.trial_state(folder, trial.seeds) == sweep.FINISHED
    assert sweep.trial_state(folder, (0, 1, 2)) == sweep.NEW
    checkpoint.path(folder / "seed_1").write_bytes(b"corrupt")
    assert sweep.trial_state(folder, trial.seeds) == sweep.RESUME  # `hmp train --resume` refuses it in the log


def test_a_trial_whose_seeds_are_marked_finished_needs_no_checkpoint(tmp_path):
    """A study's record keeps config, metrics and finished.json, not the checkpoints."""
    trial = smoke_trials()[0]
    folder = tmp_path / trial.relative_dir
    (folder / "seed_0").mkdir(parents=True)
    run_dir.mark_finished(folder / "seed_0", 2000)
    assert sweep.trial_state(folder, trial.seeds) == sweep.NEW  # seed 1 not marked, no checkpoints
    (folder / "seed_1").mkdir()
    run_dir.mark_finished(folder / "seed_1", 2000)
    assert sweep.trial_state(folder, trial.seeds) == sweep.FINISHED


def test_commands_for_new_and_resumable_trials(tmp_path):
    trial = smoke_trials()[1]
    folder = tmp_path / trial.relative_dir
    assert trial.relative_dir == "dmc-cartpole-swingup/hmp-nc"
    train = [sys.executable, "-m", "hmp.cli", "train"]
    assert sweep.Job(trial, folder, sweep.NEW).command == train + [
        "--config",
        str(folder / "trial_config.json"),
        "--seeds",
        "0,1",
        "--out",
        str(folder),
        "--overwrite",
        "--no-progress",
    ]
    assert sweep.Job(trial, folder, sweep.RESUME).command == train + ["--resume", str(folder), "--no-progress"]


def test_a_new_trials_config_is_the_one_its_command_reads(tmp_path):
    trial = smoke_trials()[0]
    job = sweep.Job(trial, tmp_path / trial.relative_dir, sweep.NEW)
    job.prepare()
    assert from_dict(RunConfig, json.loads((job.folder / "trial_config.json").read_text())) == trial.config


def test_plan_reads_each_trials_state_from_the_sweep_folder(tmp_path):
    spec = sweep.Spec("smoke", (TASK,), (0, 1), 2000, tuple(SETS))
    for seed in (0, 1):
        fake_checkpoint(tmp_path / "dmc-cartpole-swingup/mpo" / f"seed_{seed}", finished=True)
    jobs = sweep.plan(spec, tmp_path)
    assert [(job.name, job.state) for job in jobs] == [
        ("dmc-cartpole-swingup/mpo", sweep.FINISHED),
        ("dmc-cartpole-swingup/hmp-nc", sweep.NEW),
    ]
    assert all(job.folder == tmp_path.resolve() / job.name for job in jobs)
    subset = sweep.plan(dataclasses.replace(spec, variants=("hmp-nc",)), tmp_path)
    assert [job.name for job in subset] == ["dmc-cartpole-swingup/hmp-nc"]


# ----- local runs -----------------------------------------------------------------------------------


def stand_in(trial, folder, state):
    """Instead of `hmp train`: log its start and end times and its BLAS thread limit; hmp-nc fails."""
    fails = trial.variant == "hmp-nc"
    script = (
        "import os, sys, time; print('began', time.time(), os.environ['OMP_NUM_THREADS']); time.sleep(0.5); "
        f"print('ended', time.time()); sys.exit('boom' if {fails} else 0)"
    )
    return [sys.executable, "-c", script]


def test_local_trials_run_in_slots_and_failures_are_listed_with_their_logs(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sweep, "train_command", stand_in)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    out = tmp_path / "s"
    assert sweep.main(parse(BASE + ["--out", str(out), "--parallel", "1"])) == sweep.FAILED
    captured = capsys.readouterr()
    logs = {name: out / "dmc-cartpole-swingup" / name / "train.log" for name in ("mpo", "hmp-nc")}
    assert f"dmc-cartpole-swingup/hmp-nc: exit 1, log {logs['hmp-nc'].resolve()}" in captured.err
    assert "dmc-cartpole-swingup/mpo: exit 0" in captured.out and "mpo:" not in captured.err
    for trial in smoke_trials():  # a header line: the time and the command
        header = logs[trial.variant].read_text().splitlines()[0]
        assert header.startswith("=== ") and header.endswith(shlex.join(stand_in(trial, None, sweep.NEW)))
    lines = {
        name: {line.split()[0]: line.split()[1:] for line in log.read_text().splitlines()[1:]}
        for name, log in logs.items()
    }
    assert float(lines["mpo"]["ended"][0]) < float(lines["hmp-nc"]["began"][0])  # --parallel 1: one at a time
    assert lines["mpo"]["began"][1] == str(os.cpu_count())  # one slot: all the cores for its BLAS threads
    assert "boom" in lines["hmp-nc"] and "boom" not in lines["mpo"]  # each process's output in its own log


def test_a_trial_another_process_finished_or_checkpointed_meanwhile_is_not_overwritten(tmp_path, monkeypatch, capsys):
    """plan() reads every trial's state when the sweep begins; the sweep reads it again just before a
    trial starts. While the first trial runs, another process finishes the second trial and
    checkpoints the third: the second is skipped (its run kept, not wiped by --overwrite), the third
    resumes."""
    out = tmp_path / "s"
    jobs = sweep.plan(sweep.Spec("smoke", (TASK,), (0, 1), 2000, tuple(SETS)), out)
    assert [job.state for job in jobs] == [sweep.NEW, sweep.NEW]
    third = dataclasses.replace(jobs[1].trial, variant="third")
    extra = sweep.Job(third, out.resolve() / third.relative_dir, sweep.NEW)
    started = []

    def meanwhile(trial, folder, state):
        started.append((trial.variant, state))
        if trial.variant == "mpo":  # the first trial's run: the other process does its work now
            for seed in (0, 1):
                fake_checkpoint(jobs[1].folder / f"seed_{seed}", finished=True)
                fake_checkpoint(extra.folder / f"seed_{seed}", finished=False)
        return [sys.executable, "-c", "pass"]

    monkeypatch.setattr(sweep, "train_command", meanwhile)
    status, stopped = sweep.run_local(jobs + [extra], 1)
    assert started == [("mpo", sweep.NEW), ("third", sweep.RESUME)]
    assert status == {"dmc-cartpole-swingup/mpo": 0, "dmc-cartpole-swingup/hmp-nc": 0, "dmc-cartpole-swingup/third": 0}
    assert "skip   dmc-cartpole-swingup/hmp-nc: finished by another process" in capsys.readouterr().out
    assert all(checkpoint.load(jobs[1].folder / f"seed_{seed}").finished for seed in (0, 1))


def test_no_trial_starts_after_the_start_before_time(tmp_path, monkeypatch, capsys):
    """The trial under way at the time finishes, the next is left unstarted; through the command
    line, a time already passed starts nothing: exit 75 with the command that continues (without
    the time)."""

    def lasting(trial, folder, state):  # three seconds, then success
        return [sys.executable, "-c", "import time; time.sleep(3.0)"]

    monkeypatch.setattr(sweep, "train_command", lasting)
    spec = sweep.Spec("smoke", (TASK,), (0, 1), 2000, tuple(SETS))
    jobs = sweep.plan(spec, tmp_path / "s")
    status, stopped = sweep.run_local(jobs, 1, start_before=time.time() + 2.0)
    assert (status, stopped) == ({"dmc-cartpole-swingup/mpo": 0}, None)
    assert not (tmp_path / "s" / "dmc-cartpole-swingup" / "hmp-nc").exists()
    capsys.readouterr()
    out = tmp_path / "past"
    assert sweep.main(parse(BASE + ["--out", str(out), "--parallel", "1", "--start-before", "2000-01-01T00:00Z"])) == 75
    printed = capsys.readouterr().out
    assert (
        f"2 of 2 trials not started: the --start-before time has passed; continue with: hmp sweep smoke --tasks "
        f"{TASK} --seeds 0,1 --steps 2000 --out {out}"
    ) in printed
    assert printed.rstrip().endswith("--parallel 1") and "start " not in printed
    assert not (out / "dmc-cartpole-swingup").exists()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--start-before", "soon"], "not an ISO 8601 time: 'soon'"),
        (["--start-before", "2030-01-01T00:00", "--ray-address", "local"], "--start-before applies to local runs"),
    ],
)
def test_bad_start_before_is_one_line(extra, message, tmp_path, capsys):
    from hmp.cli import main

    assert main(["sweep"] + BASE + ["--out", str(tmp_path / "s")] + extra) == 2
    error = capsys.readouterr().err
    assert message in error and not (tmp_path / "s").exists()


def test_interrupted_sweep_resumes_and_then_is_skipped_as_finished(tmp_path, capsys):
    """Sweep in a subprocess, one trial at a time, SIGINT once the first trial's seeds have a
    checkpoint: exit 130 with the command that continues; that command finishes both trials (one
    resumed, one new) with every evaluation row written once; a third run starts nothing. 3000 steps:
    the SIGINT comes before the last episode (one in the last episode lets the trial finish)."""
    base = [("3000" if word == "2000" else word) for word in BASE]
    out = tmp_path / "s"
    first, second = (out / "dmc-cartpole-swingup" / name for name in ("mpo", "hmp-nc"))
    with open(tmp_path / "sweep.out", "w+") as log, contextlib.ExitStack() as stack:
        process = stack.enter_context(
            sweep_process(SWEEP + base + ["--out", str(out), "--parallel", "1"], log, tmp_path)
        )
        deadline = time.monotonic() + 300
        while not all(checkpoint.path(first / f"seed_{s}").is_file() for s in (0, 1)):
            assert process.poll() is None and time.monotonic() < deadline, (tmp_path / "sweep.out").read_text()
            time.sleep(0.2)
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=120) == 130
        log.seek(0)
        printed = log.read()
    assert "finish dmc-cartpole-swingup/mpo: exit 130" in printed
    assert "  dmc-cartpole-swingup/mpo: resumes from its checkpoint\n" in printed
    assert f"continue with: hmp sweep smoke --tasks {TASK} --seeds 0,1 --steps 3000 --out {out}" in printed
    assert printed.rstrip().endswith("--set checkpoint_every=1000 --parallel 1")
    assert sweep.trial_state(first, (0, 1)) == sweep.RESUME and not second.exists()
    assert not any(run_dir.finished(first / f"seed_{s}") for s in (0, 1))  # cut short: not marked

    assert sweep.main(parse(base + ["--out", str(out), "--parallel", "2"])) == 0
    printed = capsys.readouterr().out
    assert "1 to resume, 1 to start" in printed and "start  dmc-cartpole-swingup/mpo (resume" in printed
    for trial in (first, second):
        assert sweep.trial_state(trial, (0, 1)) == sweep.FINISHED
        for seed in (0, 1):
            assert env_steps(trial / f"seed_{seed}") == [0, 1000, 2000, 3000]
    headers = [line for line in (first / "train.log").read_text().splitlines() if line.startswith("===")]
    assert len(headers) == 2 and "--config" in headers[0] and "--resume" in headers[1]

    assert sweep.main(parse(base + ["--out", str(out)])) == 0
    printed = capsys.readouterr().out
    assert "2 trials, 2 finished, 0 to resume, 0 to start" in printed and "start " not in printed

    # A study's record (no checkpoints, no parameters), restored on a machine that has lost the
    # sweep, is enough for the sweep to skip both trials.
    from hmp.analysis.record import restore
    from hmp.analysis.study import write_study

    (tmp_path / "study.toml").write_text(
        'title = "t"\nruns = "."\ncommit = "c"\n[[figures]]\nname = "f"\n'
        'title = "F"\nsweeps = ["s"]\nmixture = "hmp-nc"\nagainst = ["mpo"]\n'
    )
    write_study(tmp_path / "study.toml", tmp_path / "report", reps=10)
    elsewhere = tmp_path / "elsewhere"
    assert restore(tmp_path / "report" / "record.json", elsewhere) == (4, 0)
    assert not list(elsewhere.rglob(run_dir.CHECKPOINT)) and not list(elsewhere.rglob(run_dir.PARAMS))
    assert sweep.main(parse(base + ["--out", str(elsewhere / "s")])) == 0
    printed = capsys.readouterr().out
    assert "2 trials, 2 finished, 0 to resume, 0 to start" in printed and "start " not in printed


# ----- Ray Tune -------------------------------------------------------------------------------------


def test_ray_mode_without_ray_says_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(ValueError, match=r'--ray-address needs ray: pip install "hmp-jax\[ray\]"'):
        sweep.run_ray([], "local", 1.0, None, tmp_path, "smoke")


# The trial process of STOPPABLE_SWEEP: waits for a signal, then takes a second to "checkpoint" (as
# `hmp train` finishes its episode) and exits with 128 + the signal number.
STOPPABLE_TRIAL = """
import signal, sys, time
def stop(signum, frame):
    time.sleep(1)
    print("checkpointed on", signal.Signals(signum).name, flush=True)
    sys.exit(128 + signum)
signal.signal(signal.SIGINT, stop)
signal.signal(signal.SIGTERM, stop)
print("began", flush=True)
time.sleep(120)
"""
STOPPABLE_SWEEP = [
    sys.executable,
    "-c",
    f"""
import argparse, sys
from hmp import sweep
sweep.train_command = lambda trial, folder, state: [sys.executable, "-c", {STOPPABLE_TRIAL!r}]
parser = argparse.ArgumentParser()
sweep.add_arguments(parser)
sys.exit(sweep.main(parser.parse_args()))
""",
]


def test_ray_mode_runs_tune_trials_that_checkpoint_when_the_sweep_is_interrupted(tmp_path):
    """Ray Tune, one trial at a time: SIGINT to the sweep while the first runs; its process is
    stopped with SIGTERM and finishes its checkpoint, the second never starts, and the sweep exits 130."""
    out = tmp_path / "s"
    first, second = (out / "dmc-cartpole-swingup" / name / "train.log" for name in ("mpo", "hmp-nc"))
    argv = BASE + ["--out", str(out), "--ray-address", "local", "--cpus-per-trial", "1", "--parallel", "1"]
    with open(tmp_path / "sweep.out", "w+") as log, contextlib.ExitStack() as stack:
        process = stack.enter_context(sweep_process(STOPPABLE_SWEEP + argv, log, tmp_path))
        deadline = time.monotonic() + 300  # a loaded machine starts Ray slowly
        while not (first.is_file() and "began" in first.read_text().splitlines()):
            assert process.poll() is None and time.monotonic() < deadline, (tmp_path / "sweep.out").read_text()
            time.sleep(0.2)
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=240) == 130  # Ray shuts down slowly on a loaded machine
        log.seek(0)
        printed = log.read()
    assert "finish dmc-cartpole-swingup/mpo: exit 143" in printed and "continue with: hmp sweep smoke" in printed
    assert first.read_text().splitlines()[-1] == "checkpointed on SIGTERM"
    assert "  dmc-cartpole-swingup/mpo: no checkpoint, starts again\n" in printed  # the stand-in writes none
    assert not second.exists()  # prepared (its folder, its config) but never started
    assert len(list((out / "ray" / "smoke").glob("_ray_trial_*"))) == 2  # one Tune trial per hmp trial
