"""Learner ms per update of two or more code versions, measured alternately in fresh processes.

    python benchmarks/ab_learner.py BEFORE AFTER [MORE...] [--env anymal:walk] [--presets hmp-nkcd hmp-nc]
                                    [--seeds 3] [--rounds 2] [--calls 6] [--pause] [--json out.json]

Each version is a folder holding an ``hmp`` package (a checkout or a git worktree at a commit),
optionally followed by environment settings for its process: ``FOLDER:VAR=VALUE,VAR=VALUE``
(for example ``.:HMP_XLA_YNN=1``). Each round runs the versions in order, each in its own process
with its folder first on PYTHONPATH, timing the jitted learner call (learner_speed.py) for every
preset, one seed and ``--seeds`` seeds vectorised. ``--pause`` stops this machine's running ``hmp.cli train``
processes (SIGSTOP) for the measurement and resumes them after, so that trials under way do not
share the cores with it. Prints and writes per version and round the ms per update, and each
version's ratio to the first of each figure's median over rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def measure(presets: list[str], env: str, seeds: int, calls: int) -> dict:
    """In this process: {"preset/seeds": ms per update} for 1 and ``seeds`` seeds."""
    from learner_speed import learner_speed  # imports hmp from the folder first on PYTHONPATH

    out = {}
    for preset in presets:
        for count in (None, seeds):
            out[f"{preset}/{count or 1}"] = learner_speed(preset, env, calls, seeds=count)["ms_per_update"]
    return out


def split_version(version: str) -> tuple[str, dict]:
    """``FOLDER[:VAR=VALUE,...]`` -> (folder, {VAR: VALUE})."""
    folder, _, settings = version.partition(":")
    pairs = [item.split("=", 1) for item in settings.split(",") if item]
    if any(len(pair) != 2 for pair in pairs):
        raise SystemExit(f"error: {version!r}: expected FOLDER or FOLDER:VAR=VALUE[,VAR=VALUE]")
    return folder, dict(pairs)


def run_version(folder: str, settings: dict, args) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([folder, str(HERE)]), **settings)
    command = [
        sys.executable,
        __file__,
        "--measure",
        "--env",
        args.env,
        "--seeds",
        str(args.seeds),
        "--calls",
        str(args.calls),
        "--presets",
        *args.presets,
    ]
    result = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def commit_of(folder: str) -> str:
    """The commit checked out in ``folder`` (what the figures measured), or "unknown"."""
    found = subprocess.run(["git", "-C", folder, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return found.stdout.strip() or "unknown"


def pause_trials() -> list[int]:
    """SIGSTOP every running `hmp.cli train` process; returns their pids."""
    found = subprocess.run(["pgrep", "-f", "hmp.cli train"], capture_output=True, text=True).stdout.split()
    pids = [int(p) for p in found]
    for pid in pids:
        os.kill(pid, signal.SIGSTOP)
    return pids


def resume_trials(pids: list[int]) -> None:
    """SIGCONT the processes ``pause_trials`` stopped (one that ended meanwhile is skipped)."""
    for pid in pids:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("versions", nargs="*", help="FOLDER or FOLDER:VAR=VALUE[,VAR=VALUE]; the first is the baseline")
    parser.add_argument("--env", default="anymal:walk")
    parser.add_argument("--presets", nargs="+", default=["hmp-nkcd", "hmp-nc"])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--calls", type=int, default=6)
    parser.add_argument("--pause", action="store_true", help="SIGSTOP running `hmp.cli train` processes meanwhile")
    parser.add_argument("--json", default="benchmarks/results/ab_learner.json")
    parser.add_argument("--measure", action="store_true", help=argparse.SUPPRESS)  # one version, this process
    args = parser.parse_args()
    if args.measure:
        print(json.dumps(measure(args.presets, args.env, args.seeds, args.calls)))
        return
    if len(args.versions) < 2:
        parser.error("two or more versions are required (BEFORE AFTER ...)")
    versions = [split_version(v) for v in args.versions]  # a malformed one is refused before anything runs
    names = ["before", "after"] + [f"version_{i}" for i in range(2, len(versions))]

    pids = pause_trials() if args.pause else []
    try:
        rounds = [
            {name: run_version(folder, settings, args) for name, (folder, settings) in zip(names, versions)}
            for _ in range(args.rounds)
        ]
    finally:
        resume_trials(pids)
    keys = list(rounds[0]["before"])

    # The median over rounds: on a shared virtual machine one process in several runs far slower.
    def median(name, k):
        return statistics.median(r[name][k] for r in rounds)

    over_first = {name: {k: median(name, k) / median("before", k) for k in keys} for name in names[1:]}
    print(
        f"{args.env} on {platform.node() or 'this machine'} ({os.cpu_count()} cpus); ms per update, rounds in order;"
        " each version's ratio of medians to the first"
    )
    for k in keys:
        cells = "  ".join(" -> ".join(f"{r[name][k]:7.1f}" for name in names) for r in rounds)
        print(f"{k:16s} {cells}   " + " ".join(f"{over_first[name][k]:.2f}" for name in names[1:]))
    described = [(name, commit_of(folder), settings) for name, (folder, settings) in zip(names, versions)]
    result = {
        "env": args.env,
        "versions": {name: {"commit": commit, "settings": settings} for name, commit, settings in described},
        "before": described[0][1],
        "after": described[1][1],
        "paused": pids,
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "rounds": rounds,
        "after_over_before": over_first["after"],
        "over_before": over_first,
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
