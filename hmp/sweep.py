"""``hmp sweep``: an experiment's grid of trials (tasks x variants; a trial trains all its seeds in
one process, ``hmp train --seeds``) run into one sweep folder, locally or on a Ray cluster.

    SWEEP_DIR/sweep.json                       experiment, tasks, seeds, steps, overrides
    SWEEP_DIR/<task>/<variant>/                one trial (``Trial.relative_dir``)
        trial_config.json                      its RunConfig (``hmp train --config``)
        seed_<s>/                              one run folder per seed
        train.log                              stdout and stderr of its processes, appended
    SWEEP_DIR/ray/                             Ray Tune's storage (``--ray-address`` only)

Re-running the same command resumes the sweep; a sweep.json written by another command is
refused, and so is a second sweep process on the folder (its lock, run_dir.locked). Each
trial's state is read from its seed folders when the sweep begins and again just before the trial
starts (another process may have finished or checkpointed it meanwhile): finished when every
seed's run is marked finished (run_dir.finished; skipped), else from their checkpoints (the seeds
train in lockstep and checkpoint together): resumable when every seed has one or a group write was
cut short (``hmp train --resume TRIAL_DIR`` finishes it), new otherwise (started afresh with
``--overwrite``: before its first checkpoint a trial has nothing to keep).

``--start-before TIME`` starts no trial after TIME (a machine that is taken away at a known
time): the trials under way finish, the others are left for the same command (exit 75).

Locally at most ``--parallel`` trial processes run at once (default half the cores; OpenMP / BLAS
pools share the cores out, XLA's are left alone), each in its own session, so a Ctrl-C reaches the
sweep alone: it forwards the signal once to every trial (each finishes its
episode and writes a checkpoint), waits for them and exits 130 (143 on SIGTERM), printing the
command that continues. A second signal is forwarded again (trials stop at once, keeping their
previous checkpoint).

With ``--ray-address`` each unfinished trial is one Ray Tune trial, ``{"cpu": --cpus-per-trial}``,
running the same command in a subprocess; Tune's results go to SWEEP_DIR/ray/<experiment>/.
Resuming relies on hmp's checkpoints, not on Tune's: every invocation builds a new Tuner over the
trials not finished yet (``Tuner.restore`` would only replay the trial list that the checkpoints
already encode). A Ctrl-C stops the trials as locally (``run_ray``): they checkpoint, and the
sweep exits 130. The sweep folder must be one that every node of the cluster sees.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from hmp.extras import require
from hmp.signals import Signals

if TYPE_CHECKING:  # hmp.experiments imports JAX: only where a sweep runs, not for `hmp --help`
    from hmp.experiments import Trial

SWEEP_FILE, TRIAL_CONFIG, LOG = "sweep.json", "trial_config.json", "train.log"
NEW, RESUME, FINISHED = "new", "resume", "finished"
FAILED = 1
NOT_STARTED = 75  # sysexits' EX_TEMPFAIL: --start-before left trials for the same command to continue
_POLL_S = 0.2


@dataclasses.dataclass(frozen=True)
class Spec:
    """What a sweep runs; sweep.json holds it."""

    experiment: str
    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    steps: int
    overrides: tuple[str, ...] = ()
    variants: tuple[str, ...] = ()  # a subset of the experiment's variants; empty: all of them

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def command(self, out: Path, options: tuple[str, ...] = ()) -> str:
        """The ``hmp sweep`` command line that runs (or continues) this sweep into ``out``, with
        the runner's ``options`` (--parallel, --ray-address, ...)."""
        sets = [word for item in self.overrides for word in ("--set", item)]
        return shlex.join(
            [
                "hmp",
                "sweep",
                self.experiment,
                "--tasks",
                *self.tasks,
                "--seeds",
                ",".join(map(str, self.seeds)),
                "--steps",
                str(self.steps),
                "--out",
                str(out),
                *sets,
                *(["--variants", *self.variants] if self.variants else []),
                *options,
            ]
        )


def check_sweep_file(out: Path, spec: Spec) -> None:
    """Write ``out/sweep.json``, or check that the one there is this sweep's (ValueError if not)."""
    from hmp import run_dir

    path = out / SWEEP_FILE
    if not path.exists():
        out.mkdir(parents=True, exist_ok=True)
        run_dir.atomic_write(path, json.dumps(spec.to_dict(), indent=2).encode())
        return
    try:
        saved = json.loads(path.read_text())
        if not isinstance(saved, dict):
            raise ValueError("not a JSON object")
    except (ValueError, UnicodeDecodeError) as error:  # JSONDecodeError is a ValueError
        raise ValueError(f"{path} is not a readable sweep file ({error}); give another --out folder") from None
    given = spec.to_dict()
    differing = sorted(key for key in set(saved) | set(given) if saved.get(key) != given.get(key))
    if differing:
        key = differing[0]
        raise ValueError(
            f"{out} holds another sweep ({key}: {saved.get(key)!r} there, {given.get(key)!r} given); "
            "give another --out folder, or delete it to start again"
        )


def trial_state(folder: Path, seeds: tuple[int, ...]) -> str:
    """FINISHED, RESUME or NEW: finished when every seed folder is marked finished (run_dir.finished:
    a study's record, restored without checkpoints, still counts), otherwise from the checkpoints
    of the seed folders and their group manifest (a group write cut short is resumable: `hmp train
    --resume` finishes it)."""
    from hmp import checkpoint, run_dir

    runs = [run_dir.seed_run(folder, s) for s in seeds]
    if all(run_dir.finished(run) for run in runs):
        return FINISHED
    committed = len(runs) > 1 and (folder / run_dir.GROUP_MANIFEST).is_file()
    if not committed and not all(checkpoint.path(run).is_file() for run in runs):  # the seeds checkpoint together
        return NEW

    def finished(run: Path) -> bool:
        try:
            return checkpoint.load(run).finished
        except checkpoint.CheckpointError:  # `hmp train --resume` says why, in the trial's log
            return False

    return FINISHED if all(finished(run) for run in runs) else RESUME


def train_command(trial: Trial, folder: Path, state: str) -> list[str]:
    """The ``hmp train`` process for a NEW or RESUME trial in ``folder`` (an absolute path)."""
    train = [sys.executable, "-m", "hmp.cli", "train"]
    if state == RESUME:
        return train + ["--resume", str(folder), "--no-progress"]
    seeds = ",".join(map(str, trial.seeds))
    return train + [
        "--config",
        str(folder / TRIAL_CONFIG),
        "--seeds",
        seeds,
        "--out",
        str(folder),
        "--overwrite",
        "--no-progress",
    ]


@dataclasses.dataclass(frozen=True)
class Job:
    """One trial of a sweep, its folder (absolute), its state and the process that runs it."""

    trial: Trial
    folder: Path
    state: str

    @property
    def name(self) -> str:
        return self.trial.relative_dir

    @property
    def log(self) -> Path:
        return self.folder / LOG

    @property
    def command(self) -> list[str]:
        return train_command(self.trial, self.folder, self.state)

    def current(self) -> Job:
        """This job with its trial's state read again from disk: another process (a second sweep
        lane, a hand-run ``hmp train``) may have finished or checkpointed the trial since ``plan``
        read it, and a job still marked NEW would start it again with ``--overwrite``."""
        return dataclasses.replace(self, state=trial_state(self.folder, tuple(self.trial.seeds)))

    def prepare(self) -> None:
        """Create the folder; write a NEW trial's config (what its command reads)."""
        from hmp import config, run_dir

        self.folder.mkdir(parents=True, exist_ok=True)
        if self.state == NEW:
            run_dir.atomic_write(
                self.folder / TRIAL_CONFIG, json.dumps(config.to_dict(self.trial.config), indent=2).encode()
            )


def plan(spec: Spec, out: Path) -> list[Job]:
    """The sweep's jobs, each with its trial's state on disk; bad trials or tasks raise ValueError."""
    from hmp import experiments
    from hmp.envs import make_env

    trials = experiments.get(spec.experiment).trials(
        spec.tasks, spec.seeds, spec.steps, spec.overrides, spec.variants or None
    )
    for task in spec.tasks:
        make_env(task, 0).close()  # unknown names fail here, before any file is written
    out = out.resolve()
    return [
        Job(trial, out / trial.relative_dir, trial_state(out / trial.relative_dir, tuple(trial.seeds)))
        for trial in trials
    ]


# ----- trial processes ---------------------------------------------------------------------------


def launch(command: list[str], log: Path, threads: int) -> subprocess.Popen:
    """Start a trial's process in its own session (signals reach it through the sweep alone),
    appending a header line and then its stdout and stderr to ``log``."""
    with open(log, "a") as f:
        f.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {shlex.join(command)}\n")
        f.flush()
        return subprocess.Popen(
            command, stdout=f, stderr=subprocess.STDOUT, env=child_env(threads), start_new_session=True
        )


def child_env(threads: int) -> dict:
    """The environment of a trial process: unbuffered output, BLAS / OpenMP pools of ``threads``
    unless set already (XLA's own thread pool is left alone)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env.setdefault(var, str(threads))
    return env


# ----- local ---------------------------------------------------------------------------------------


def run_local(jobs: list[Job], parallel: int, start_before: float | None = None) -> tuple[dict[str, int], int | None]:
    """Run the jobs, at most ``parallel`` at once, starting none after ``start_before`` (a time.time()
    value; the rest are left unstarted); returns each started job's exit status and the signal that
    interrupted the sweep (None if none did)."""
    pending, running, status, forwarded = list(jobs), {}, {}, 0
    threads = max(1, (os.cpu_count() or 1) // parallel)

    def may_start() -> bool:
        return start_before is None or time.time() < start_before

    with Signals() as signals:
        while (pending and may_start()) or running:
            while pending and len(running) < parallel and not signals.received and may_start():
                job = pending.pop(0).current()
                if job.state == FINISHED:
                    status[job.name] = 0
                    print(f"skip   {job.name}: finished by another process since the sweep began", flush=True)
                    continue
                job.prepare()
                running[job] = (launch(job.command, job.log, threads), time.monotonic())
                print(
                    f"start  {job.name} ({job.state}, seeds {','.join(map(str, job.trial.seeds))}); log {job.log}",
                    flush=True,
                )
            for signum in signals.received[forwarded:]:
                for process, _ in running.values():
                    process.send_signal(signum)
                forwarded += 1
            for job, (process, started) in list(running.items()):
                if process.poll() is not None:
                    status[job.name] = process.returncode
                    del running[job]
                    print(
                        f"finish {job.name}: exit {process.returncode} after {time.monotonic() - started:.0f} s",
                        flush=True,
                    )
            if signals.received and not running:
                break
            time.sleep(_POLL_S)
    return status, (signals.received[0] if signals.received else None)


# ----- Ray Tune -----------------------------------------------------------------------------------


def _ray_trial(config: dict, jobs: list[dict], threads: int, stop_file: str) -> None:
    """One Tune trial: run job ``config["job"]``'s command, its output to its log, and report its
    exit status; once ``stop_file`` exists, SIGTERM the process (it checkpoints) or do not start it.
    SIGTERM, not SIGINT: Ray blocks SIGINT in the trial's thread, and the process inherits the mask."""
    from ray import tune

    job = jobs[config["job"]]
    if os.path.exists(stop_file):
        tune.report({"exit_code": None})
        return
    state = trial_state(Path(job["folder"]), tuple(job["seeds"]))  # as run_local: read again at the start
    if state == FINISHED:
        tune.report({"exit_code": 0})
        return
    process = launch(job["commands"][state], Path(job["log"]), threads)
    while process.poll() is None:
        if os.path.exists(stop_file):
            process.send_signal(signal.SIGTERM)
            process.wait()
        time.sleep(_POLL_S)
    tune.report({"exit_code": process.returncode})


def _import_ray():
    """(ray, ray.tune), or ValueError saying how to install them."""
    return require("ray", "ray", "--ray-address"), require("ray.tune", "ray", "--ray-address")


def run_ray(
    jobs: list[Job], address: str, cpus_per_trial: float, parallel: int | None, storage: Path, name: str
) -> tuple[dict[str, int], int | None]:
    """Run the jobs as Ray Tune trials; returns each finished job's exit status and the signal that
    interrupted the sweep (None if none did).

    A first SIGINT or SIGTERM creates ``storage/stop``, which the trials watch (the sweep folder is
    shared by the cluster's nodes: they write the trials' folders): each sends SIGTERM to its
    process, which checkpoints, and trials not started yet do not start. Tune's own Ctrl-C handler
    is off: ending the workers would kill their processes before they checkpoint. A second signal
    stops at once (KeyboardInterrupt; the trials keep their previous checkpoints)."""
    ray, tune = _import_ray()
    for job in jobs:
        job.prepare()
    stop_file = storage / "stop"
    storage.mkdir(parents=True, exist_ok=True)
    stop_file.unlink(missing_ok=True)
    records = [
        {
            "log": str(job.log),
            "folder": str(job.folder),
            "seeds": list(job.trial.seeds),
            "commands": {state: train_command(job.trial, job.folder, state) for state in (NEW, RESUME)},
        }
        for job in jobs
    ]
    trainable = tune.with_parameters(
        _ray_trial, jobs=records, threads=max(1, int(cpus_per_trial)), stop_file=str(stop_file)
    )
    os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = "1"  # Signals below handles SIGINT

    def stop(signum):
        if len(signals.received) > 1:
            raise KeyboardInterrupt
        stop_file.touch()

    ray.init(address=address, log_to_driver=False)
    try:
        with Signals(then=stop) as signals:
            tuner = tune.Tuner(
                tune.with_resources(trainable, {"cpu": cpus_per_trial}),
                param_space={"job": tune.grid_search(list(range(len(jobs))))},
                tune_config=tune.TuneConfig(max_concurrent_trials=parallel),
                run_config=tune.RunConfig(storage_path=str(storage), name=name, verbose=0),
            )
            results = list(tuner.fit())
    finally:
        ray.shutdown()
    status = {}
    for result in results:
        job = jobs[result.config["job"]]
        code = FAILED if result.error else result.metrics["exit_code"]
        if code is not None:
            status[job.name] = code
            print(f"finish {job.name}: exit {code}", flush=True)
    return status, (signals.received[0] if signals.received else None)


# ----- command line -------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("experiment", help="experiment name (hmp/experiments.py)")
    parser.add_argument("--tasks", nargs="+", required=True, metavar="TASK", help="e.g. dmc:cartpole-swingup")
    parser.add_argument("--seeds", required=True, help="e.g. 0-2 or 0,3,5 (trained together in each trial)")
    parser.add_argument("--steps", type=int, required=True, help="environment steps per run")
    parser.add_argument("--out", help="sweep folder (default sweeps/<experiment>); an existing one is resumed")
    parser.add_argument(
        "--parallel", type=int, help="trials at once (default: half the CPU cores locally, as resources allow on Ray)"
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field in every trial (as in hmp train)",
    )
    parser.add_argument(
        "--variants",
        nargs="+",
        default=[],
        metavar="VARIANT",
        help="run only these of the experiment's variants (see `hmp experiments`)",
    )
    parser.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="run on Ray Tune: 'local' starts a cluster here, 'auto' or host:port joins one",
    )
    parser.add_argument("--cpus-per-trial", type=float, help="CPUs Ray reserves per trial (default 1)")
    parser.add_argument(
        "--start-before",
        type=_time,
        metavar="TIME",
        help="start no trial after this time, ISO 8601 (2026-12-17T04:10Z; no zone: local time), "
        "for a machine taken away at a known time; exit 75 when trials are left for the same "
        "command to continue (local runs only)",
    )


def _time(text: str) -> datetime.datetime:
    try:
        return datetime.datetime.fromisoformat(text).astimezone()
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an ISO 8601 time: {text!r} (e.g. 2026-12-17T04:10Z)") from None


def main(args: argparse.Namespace) -> int:
    if args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    if args.parallel is not None and args.parallel < 1:
        raise ValueError(f"--parallel must be >= 1, got {args.parallel}")
    if args.cpus_per_trial is not None and (args.ray_address is None or not args.cpus_per_trial > 0):
        raise ValueError("--cpus-per-trial needs --ray-address and a value > 0")
    if args.start_before is not None and args.ray_address is not None:
        raise ValueError("--start-before applies to local runs; Ray Tune schedules its own trials")
    from hmp.cli import parse_seeds

    spec = Spec(
        args.experiment,
        tuple(args.tasks),
        tuple(parse_seeds(args.seeds)),
        args.steps,
        tuple(args.overrides),
        tuple(args.variants),
    )
    out = Path(args.out or f"sweeps/{spec.experiment}")
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a folder")
    if args.ray_address is not None:
        _import_ray()  # before sweep.json is written
    jobs = plan(spec, out)
    from hmp import run_dir

    with run_dir.locked([out]):  # one sweep process per sweep folder
        return _run(spec, out, jobs, args)


def _run(spec: Spec, out: Path, jobs: list[Job], args: argparse.Namespace) -> int:
    """Write (or check) sweep.json, run the unfinished trials, say how the sweep ended."""
    check_sweep_file(out, spec)
    todo = [job for job in jobs if job.state != FINISHED]
    print(
        f"sweep {spec.experiment} in {out}: {len(jobs)} trials, {len(jobs) - len(todo)} finished, "
        f"{sum(job.state == RESUME for job in todo)} to resume, {sum(job.state == NEW for job in todo)} to start",
        flush=True,
    )
    if not todo:
        status, stopped = {}, None
    elif args.ray_address is None:
        status, stopped = run_local(
            todo,
            args.parallel or max(1, (os.cpu_count() or 1) // 2),
            None if args.start_before is None else args.start_before.timestamp(),
        )
    else:
        status, stopped = run_ray(
            todo, args.ray_address, args.cpus_per_trial or 1.0, args.parallel, out.resolve() / "ray", spec.experiment
        )
    if stopped is not None:
        print(f"sweep interrupted by {signal.Signals(stopped).name}; the trials it had started:", flush=True)
        for job in todo:
            if job.name in status:  # a trial stopped by a second signal keeps an older checkpoint, or none
                print(f"  {job.name}: {_STANDING[trial_state(job.folder, tuple(job.trial.seeds))]}", flush=True)
        print(f"continue with: {spec.command(out, _runner_options(args))}", flush=True)
        return 128 + stopped
    return summarise(todo, status, spec, out, _runner_options(args))


_STANDING = {FINISHED: "finished", RESUME: "resumes from its checkpoint", NEW: "no checkpoint, starts again"}


def _runner_options(args: argparse.Namespace) -> tuple[str, ...]:
    given = (
        ("--parallel", args.parallel),
        ("--ray-address", args.ray_address),
        ("--cpus-per-trial", args.cpus_per_trial),
    )
    return tuple(word for flag, value in given if value is not None for word in (flag, str(value)))


def summarise(jobs: list[Job], status: dict[str, int], spec: Spec, out: Path, options: tuple[str, ...] = ()) -> int:
    """Print how the sweep ended; the exit status: FAILED if a trial failed, NOT_STARTED if
    --start-before left trials unstarted, else 0."""
    failed = [job for job in jobs if job.name in status and status[job.name] != 0]
    if failed:
        print(f"{len(failed)} of {len(jobs)} trials failed (re-run the command to retry them):", file=sys.stderr)
        for job in failed:
            print(f"  {job.name}: exit {status[job.name]}, log {job.log}", file=sys.stderr)
        return FAILED
    if waiting := [job for job in jobs if job.name not in status]:
        print(
            f"{len(waiting)} of {len(jobs)} trials not started: the --start-before time has passed; continue "
            f"with: {spec.command(out, options)}",
            flush=True,
        )
        return NOT_STARTED
    print(f"sweep {spec.experiment} finished: every trial is done in {out}", flush=True)
    return 0
