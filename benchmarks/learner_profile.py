"""Where a learner update's time goes, operation by operation (XLA:CPU), from a jax.profiler trace.

    python benchmarks/learner_profile.py [--preset hmp-nkcd] [--env dmc:cartpole-swingup] [--calls 5]
                                         [--top 15] [--seeds S] [--json benchmarks/results/learner_profile.json]

Times the jitted learner call (benchmarks/learner_speed.py builds it), then traces ``--calls``
calls with XLA's per-operation trace events on and prints, per update:

- wall ms and the number of operations XLA launched;
- operation time by part of the update (critic, each component, selector, the rest; forward and
  backward);
- the ``--top`` operations by time, each with the jax line it comes from (HLO op_name);
- with ``--sources``, the ``--top`` jax lines by the time of all the operations lowered from them;
- the time in operations shorter than 5 us (launch-bound), and how much of the wall time the
  runtime's two executor threads are both busy, one, or none.

The trace slows the run a little: the figures are shares, not speeds (learner_speed.py measures
those). Writes the same as JSON.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import platform
import re
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
from learner_speed import update_inputs  # benchmarks/ is on the path when this runs as a script

# Trace events that are not XLA operations: the executor, Python, the thread pool and its
# listener, loop wrappers, and the "end: <op>" markers of operations that finish asynchronously.
_NOT_OPERATIONS = ("ThunkExecutor", "$", "PjitFunction", "SlinkyThreadPool", "ThreadpoolListener", "while", "end: ")
SHORT_US = 5.0


def op_names(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> the jax op_name it was lowered from and the line that traced it
    (metadata), e.g. the critic's 'jvp(Critic)/MLP_0/Dense_1/dot_general @ hmp/networks.py:41'."""
    names = {}
    for match in re.finditer(r"^\s*%?([\w.\-]+) = .*?op_name=\"([^\"]+)\"(.*)$", hlo_text, re.M):
        name = match.group(2).replace("jit(run)/while/body/closed_call/", "")
        where = re.search(r'source_file="([^"]+)" source_line=(\d+)', match.group(3))
        if where:  # the file (from hmp/ on) and line the operation was traced from
            file = re.sub(r"^.*?(hmp/|benchmarks/)", r"\1", where.group(1))
            name += f" @ {file}:{where.group(2)}"
        names[match.group(1)] = name
    return names


def part(source: str) -> str:
    """The part of the update an operation belongs to, from its op_name: the critic, a policy
    component, the selector, or the rest (losses, sampling, Retrace, optimisers), each forward or
    backward (a transpose: the gradient pass)."""
    direction = "backward" if "transpose(" in source else "forward"
    for pattern, name in ((r"Critic", "critic"), (r"component_(\d+)", "component {}"), (r"selector", "selector")):
        match = re.search(pattern, source)
        if match:
            return f"{name.format(*match.groups())}, {direction}"
    return f"rest, {direction}"


def trace_operations(step, state, batches, calls: int) -> list[dict]:
    """The XLA operation events ('X' events) of ``calls`` traced learner calls."""
    with tempfile.TemporaryDirectory() as folder:
        jax.profiler.start_trace(folder, create_perfetto_trace=True)
        for _ in range(calls):
            state, metrics = step(state, batches)
        jax.block_until_ready(metrics)
        jax.profiler.stop_trace()
        (path,) = glob.glob(f"{folder}/**/*.trace.json.gz", recursive=True)
        events = json.load(gzip.open(path))
    events = events["traceEvents"] if isinstance(events, dict) else events
    return [e for e in events if e.get("ph") == "X" and not e["name"].startswith(_NOT_OPERATIONS)]


def thread_occupancy(events: list[dict]) -> dict:
    """Wall time (us, at 1 us resolution) with both, one or none of the two busiest threads running
    an operation, over the span of ``events``."""
    threads = [tid for tid, _ in collections.Counter(e["tid"] for e in events).most_common(2)]
    begin, end = min(e["ts"] for e in events), max(e["ts"] + e["dur"] for e in events)
    busy = np.zeros((len(threads), int(end - begin) + 1), bool)  # [threads, us]
    for e in events:
        if e["tid"] in threads:
            busy[threads.index(e["tid"]), int(e["ts"] - begin) : int(e["ts"] + e["dur"] - begin) + 1] = True
    count = busy.sum(axis=0)
    return {
        "wall_us": float(end - begin),
        "both_us": float((count == 2).sum()),
        "one_us": float((count == 1).sum()),
        "none_us": float((count == 0).sum()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="hmp-nkcd")
    parser.add_argument("--env", default="dmc:cartpole-swingup")
    parser.add_argument("--calls", type=int, default=5, help="learner calls to time, then to trace")
    parser.add_argument("--top", type=int, default=15)
    parser.add_argument("--seeds", type=int, help="profile the vectorised call of this many seeds (hmp train --seeds)")
    parser.add_argument("--sources", action="store_true", help="also rank jax source lines by operation time")
    parser.add_argument("--json", default="benchmarks/results/learner_profile.json")
    args = parser.parse_args()
    # Per-operation trace events: read when JAX starts XLA's CPU backend, which nothing has used yet.
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_xprof_traceme=true").strip()

    step, state, batches, agent = update_inputs(args.preset, args.env, args.seeds)
    names = op_names(step.lower(state, batches).compile().as_text())
    updates = args.calls * agent.learner.updates_per_call
    state, metrics = step(state, batches)
    jax.block_until_ready(metrics)
    start = time.perf_counter()
    for _ in range(args.calls):
        state, metrics = step(state, batches)
    jax.block_until_ready(metrics)
    ms_per_update = 1e3 * (time.perf_counter() - start) / updates

    events = trace_operations(step, state, batches, args.calls)
    per_op, launches = collections.Counter(), collections.Counter()
    for e in events:
        per_op[e["name"]] += e["dur"] / updates
        launches[e["name"]] += 1 / updates
    occupancy = {k: v / updates / 1e3 for k, v in thread_occupancy(events).items()}  # ms per update
    short = sum(e["dur"] for e in events if e["dur"] < SHORT_US) / updates / 1e3
    top = [
        {"operation": name, "ms": us / 1e3, "per_update": launches[name], "source": names.get(name, "?")}
        for name, us in per_op.most_common(args.top)
    ]
    by_source, source_launches = collections.Counter(), collections.Counter()
    for name, us in per_op.items():
        by_source[names.get(name, "?")] += us / 1e3
        source_launches[names.get(name, "?")] += launches[name]
    sources = [
        {"source": source, "ms": ms, "operations": source_launches[source]}
        for source, ms in by_source.most_common(args.top)
    ]
    by_part, part_launches = collections.Counter(), collections.Counter()
    for name, us in per_op.items():
        by_part[part(names.get(name, ""))] += us / 1e3
        part_launches[part(names.get(name, ""))] += launches[name]
    result = {
        "preset": args.preset,
        "env": args.env,
        "seeds": args.seeds,
        "machine": platform.node(),
        "devices": [str(d) for d in jax.devices()],
        "batch": agent.learner.batch_size,
        "sequence": agent.critic.retrace_steps,
        "samples": agent.mpo.num_samples,
        "ms_per_update": ms_per_update,
        "traced_ms_per_update": occupancy["wall_us"],
        "operations_per_update": len(events) / updates,
        "operation_ms_per_update": sum(per_op.values()) / 1e3,
        "short_operation_ms_per_update": short,
        "threads_ms_per_update": {
            "both": occupancy["both_us"],
            "one": occupancy["one_us"],
            "none": occupancy["none_us"],
        },
        "top": top,
        "sources": sources,
        "parts": {p: {"ms": ms, "operations": part_launches[p]} for p, ms in by_part.most_common()},
    }

    print(
        f"{args.preset}{f' x {args.seeds} seeds' if args.seeds else ''} on {args.env} "
        f"({platform.node()}, {jax.device_count()} x {jax.devices()[0].device_kind}): "
        f"{ms_per_update:.1f} ms per update untraced, {occupancy['wall_us']:.1f} traced; "
        f"{result['operations_per_update']:.0f} operations per update"
    )
    print(
        f"operation time {result['operation_ms_per_update']:.1f} ms per update (two threads), "
        f"{short:.1f} ms of it in operations under {SHORT_US:g} us; both threads busy "
        f"{occupancy['both_us']:.1f} ms, one {occupancy['one_us']:.1f}, none {occupancy['none_us']:.1f}"
    )
    print(f"\n{'ms/update':>9} {'operations':>10}  part of the update (operation time, both threads)")
    for name, ms in by_part.most_common():
        print(f"{ms:9.3f} {part_launches[name]:10.0f}  {name}")
    print(f"\n{'ms/update':>9} {'share':>6} {'launches':>8}  operation  <- source")
    for row in top:
        print(
            f"{row['ms']:9.3f} {100 * row['ms'] / occupancy['wall_us']:5.1f}% {row['per_update']:8.1f}  "
            f"{row['operation']}  <- {row['source'][:90]}"
        )
    if args.sources:
        print(f"\n{'ms/update':>9} {'operations':>10}  jax source line (all its operations)")
        for row in sources:
            print(f"{row['ms']:9.3f} {row['operations']:10.1f}  {row['source'][:110]}")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
