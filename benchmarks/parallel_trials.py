"""What more cores (``hmp sweep --parallel``, a Ray cluster) would buy: one sweep trial alone
against P of them at once on this machine.

    python benchmarks/parallel_trials.py [--preset hmp-nkcd] [--env dmc:cartpole-swingup]
                                         [--seeds 0-2] [--steps 8000] [--parallel 2]
                                         [--json benchmarks/results/parallel_trials.json]

Each trial is a real ``hmp train --seeds`` process, as a sweep starts it. A first run fills a
persistent compilation cache that the measured ones load, so compilation is left out. Throughput
is environment steps per second per seed, from each run's metrics.csv: over the second half of
the run, between its last two evaluation rows (wall_time_s), where the learner runs throughout.
Prints the rate of one trial alone, the rate of each of P trials running at once, and the total
throughput ratio P x (rate at once) / (rate alone): about P where the trials do not compete for
the cores, about 1 where they only share them.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def measuring(steps: int) -> list[str]:
    """--set arguments for a measured run: two evaluations (their rows time the second half) of one
    episode each, no checkpoint."""
    return ["--set", f"eval_every={steps // 2}", "--set", "eval_episodes=1", "--set", "checkpoint_every=1000000"]


def _command(args, out: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "hmp.cli",
        "train",
        "--env",
        args.env,
        "--preset",
        args.preset,
        "--seeds",
        args.seeds,
        "--steps",
        str(args.steps),
        *measuring(args.steps),
        "--out",
        str(out),
        "--no-progress",
    ]


def _rate(folder: Path) -> float:
    """Env steps/s per seed of one trial, between the last two evaluations of its first seed's run
    (the first half of a run holds the steps before learning starts)."""
    run = sorted(folder.glob("seed_*"))[0]
    with open(run / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    first, last = rows[-2], rows[-1]
    return (float(last["env_steps"]) - float(first["env_steps"])) / (
        float(last["wall_time_s"]) - float(first["wall_time_s"])
    )


def run_trials(args, count: int, root: Path, env: dict) -> list[float]:
    folders = [root / f"trial_{k}" for k in range(count)]
    processes = [
        subprocess.Popen(_command(args, f), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        for f in folders
    ]
    for p in processes:
        _, err = p.communicate()
        if p.returncode:
            raise SystemExit(f"a trial failed ({p.returncode}): {err.strip().splitlines()[-1] if err else ''}")
    return [_rate(f) for f in folders]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="hmp-nkcd")
    parser.add_argument("--env", default="dmc:cartpole-swingup")
    parser.add_argument("--seeds", default="0-2")
    parser.add_argument("--steps", type=int, default=8000)
    parser.add_argument("--parallel", type=int, default=2)
    parser.add_argument("--json", default="benchmarks/results/parallel_trials.json")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(
            os.environ,
            JAX_COMPILATION_CACHE_DIR=str(Path(tmp) / "cache"),
            JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        )
        run_trials(args, 1, Path(tmp) / "warm-up", env)  # fills the compilation cache
        start = time.perf_counter()
        alone = run_trials(args, 1, Path(tmp) / "alone", env)[0]
        together = run_trials(args, args.parallel, Path(tmp) / "together", env)
        wall = time.perf_counter() - start
    ratio = args.parallel * (sum(together) / len(together)) / alone
    print(
        f"{args.preset} on {args.env}, seeds {args.seeds}, {args.steps} env steps ({platform.node()}, "
        f"{os.cpu_count()} cores)"
    )
    print(f"one trial alone: {alone:.0f} env steps/s per seed")
    print(f"{args.parallel} trials at once: " + ", ".join(f"{r:.0f}" for r in together) + " env steps/s per seed")
    print(f"total throughput, {args.parallel} at once / one alone: {ratio:.2f}x")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "preset": args.preset,
                "env": args.env,
                "seeds": args.seeds,
                "steps": args.steps,
                "machine": platform.node(),
                "cores": os.cpu_count(),
                "alone": alone,
                "together": together,
                "parallel": args.parallel,
                "throughput_ratio": ratio,
                "wall_s": wall,
            },
            indent=2,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
