"""Time to the first learner update of `hmp train`, with the persistent compilation cache and without.

    python benchmarks/compile_cache.py [--preset hmp-nkcd] [--env dmc:cartpole-swingup] [--json out.json]

Runs one short `hmp train` (the replay's warm-up, then one learner call, one evaluation episode
at each end) three times in fresh processes: with the cache off (HMP_COMPILE_CACHE=off), with an
empty cache folder (the run compiles and fills it), and again with that folder (a second identical
run reads the compiled programs back). Prints and writes the wall seconds of each.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def timed_run(preset: str, env: str, cache: str, out: Path) -> float:
    min_replay, per_call = 1000, 16  # agent steps: LearnerConfig defaults (one call = 8 updates x 2 steps)
    steps = 2 * (min_replay + per_call)  # env steps at action repeat 2: the warm-up, then one call
    command = [
        sys.executable,
        "-m",
        "hmp.cli",
        "train",
        "--env",
        env,
        "--preset",
        preset,
        "--steps",
        str(steps),
        "--out",
        str(out),
        "--no-progress",
        "--set",
        f"eval_every={steps}",
        "--set",
        "eval_episodes=1",
    ]
    environ = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    start = time.perf_counter()
    subprocess.run(command, env=dict(environ, HMP_COMPILE_CACHE=cache), check=True, capture_output=True)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="hmp-nkcd")
    parser.add_argument("--env", default="dmc:cartpole-swingup")
    parser.add_argument("--json", default="benchmarks/results/compile_cache.json")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        cache = str(root / "cache")
        seconds = {
            "off": timed_run(args.preset, args.env, "off", root / "off"),
            "first run, empty cache": timed_run(args.preset, args.env, cache, root / "cold"),
            "second run, cache filled": timed_run(args.preset, args.env, cache, root / "warm"),
        }
    print(
        f"{args.preset} on {args.env}, {platform.node()} ({os.cpu_count()} cpus): wall seconds to the first "
        "learner update and one evaluation episode"
    )
    for name, value in seconds.items():
        print(f"  {name:28s} {value:6.1f} s")
    saved = seconds["off"] - seconds["second run, cache filled"]
    print(f"  the cache saves {saved:.1f} s ({seconds['second run, cache filled'] / seconds['off']:.2f}x the time)")
    result = {
        "preset": args.preset,
        "env": args.env,
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "seconds": seconds,
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
