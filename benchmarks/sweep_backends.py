"""One sweep of P trials through each of hmp sweep's backends on this machine: one trial at a time,
P at once (``--parallel P``), and Ray Tune on a local cluster (``--ray-address local``).

    python benchmarks/sweep_backends.py [--experiment nkcd] [--variants gaussian kumaraswamy]
                                        [--env dmc:cartpole-swingup] [--seeds 0] [--steps 8000]
                                        [--cpus-per-trial 1] [--json benchmarks/results/sweep_backends.json]

Each backend runs the same sweep (every variant on --env) into a fresh folder. A first sweep
fills a persistent compilation cache that the measured ones load (Ray's trials inherit the
variable), so compilation is left out. Prints, per backend, the sweep's wall time from start to
exit (Ray's start-up included) and each trial's steady rate (env steps/s per seed over the second
half of its run, as in parallel_trials.py), and the throughput of each against one at a time.
On a cluster with more cores than one trial uses, Ray's ratio is what a sweep gains; on this
2-core VM the trials share the cores, as with --parallel.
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

from parallel_trials import _rate, measuring  # the same runs and steady-rate rule as parallel_trials.py

from hmp.run_dir import slug


def run_sweep(args, out: Path, backend: list[str], env: dict) -> tuple[float, list[float]]:
    """(wall seconds, steady rate of each trial) of one sweep run to its end."""
    command = [
        sys.executable,
        "-m",
        "hmp.cli",
        "sweep",
        args.experiment,
        "--tasks",
        args.env,
        "--seeds",
        args.seeds,
        "--steps",
        str(args.steps),
        "--variants",
        *args.variants,
        "--out",
        str(out),
        *measuring(args.steps),
        *backend,
    ]
    start = time.perf_counter()
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode:
        tail = (done.stderr or done.stdout).strip().splitlines()
        raise SystemExit(f"sweep {' '.join(backend)} failed ({done.returncode}): {tail[-1] if tail else ''}")
    return wall, [_rate(out / slug(args.env) / slug(variant)) for variant in args.variants]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiment", default="nkcd")
    parser.add_argument("--variants", nargs="+", default=["gaussian", "kumaraswamy"])
    parser.add_argument("--env", default="dmc:cartpole-swingup")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--steps", type=int, default=8000)
    parser.add_argument("--cpus-per-trial", type=float, default=1.0)
    parser.add_argument("--json", default="benchmarks/results/sweep_backends.json")
    args = parser.parse_args()
    count = len(args.variants)
    backends = {
        "one at a time": ["--parallel", "1"],
        f"--parallel {count}": ["--parallel", str(count)],
        "ray local": ["--ray-address", "local", "--cpus-per-trial", str(args.cpus_per_trial)],
    }
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(
            os.environ,
            JAX_COMPILATION_CACHE_DIR=str(Path(tmp) / "cache"),
            JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        )
        run_sweep(args, Path(tmp) / "warm-up", ["--parallel", "1"], env)
        for k, (name, backend) in enumerate(backends.items()):
            wall, rates = run_sweep(args, Path(tmp) / f"sweep_{k}", backend, env)
            results[name] = {"wall_s": wall, "rates": rates}
    base = results["one at a time"]
    print(
        f"{args.experiment} {' '.join(args.variants)} on {args.env}, seeds {args.seeds}, {args.steps} env steps "
        f"({platform.node()}, {os.cpu_count()} cores)"
    )
    for name, r in results.items():
        r["wall_ratio"] = base["wall_s"] / r["wall_s"]
        # Trials' worth of progress per unit time: each trial's rate as a share of its rate alone, summed.
        r["throughput_ratio"] = sum(x / alone for x, alone in zip(r["rates"], base["rates"])) / (
            1 if name != "one at a time" else count
        )
        print(
            f"{name:>14}: sweep {r['wall_s']:.0f} s ({r['wall_ratio']:.2f}x one at a time); steady rates "
            + ", ".join(f"{x:.0f}" for x in r["rates"])
            + f" env steps/s per seed; throughput {r['throughput_ratio']:.2f}x"
        )
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "experiment": args.experiment,
                "variants": args.variants,
                "env": args.env,
                "seeds": args.seeds,
                "steps": args.steps,
                "cpus_per_trial": args.cpus_per_trial,
                "machine": platform.node(),
                "cores": os.cpu_count(),
                "backends": results,
            },
            indent=2,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
