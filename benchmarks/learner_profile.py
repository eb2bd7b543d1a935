"""Where a learner update's time goes, operation by operation (XLA:CPU), from a jax.profiler trace.

    python benchmarks/learner_profile.py [--preset hmp-nkcd] [--env dmc:cartpole-swingup] [--calls 5]
                                         [--top 15] [--seeds S] [--json benchmarks/results/learner_profile.json]
                                         [--unrolled-threefry]

Times the jitted learner call (benchmarks/learner_speed.py builds it), then traces ``--calls``
calls with XLA's per-operation trace events on and prints, per update:

- wall ms and the number of operations XLA launched;
- operation time by part of the update (critic, each component, selector, the rest; forward and
  backward);
- the ``--top`` operations by time, each with the jax line it comes from (HLO op_name);
- with ``--sources``, the ``--top`` jax lines by the time of all the operations lowered from them;
- the time in operations shorter than 5 us (launch-bound), and how much of the wall time the
  runtime's two executor threads are both busy, one, or none, and of none how much with an
  operation still in flight.

XLA:CPU runs some operations asynchronously (a large dot through Eigen's pool): their trace event
covers the launch only, and the operation ends at its "end: <op>" marker (``completion_spans``).
An operation's time here is its event's duration plus its share of the time both threads sat
idle while it was in flight (``idle_waits``; shared equally among the operations in flight), so
that the operation times add up to the threads' busy time plus the time spent waiting on them.

The trace slows the run a little: the figures are shares, not speeds (learner_speed.py measures
those). Writes the same as JSON.
"""

from __future__ import annotations

import argparse
import collections
import functools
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
_END = "end: "
_NOT_OPERATIONS = ("ThunkExecutor", "$", "PjitFunction", "SlinkyThreadPool", "ThreadpoolListener", "while", _END)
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
    """The XLA operation events ('X' events) of ``calls`` traced learner calls, each with its
    ``span``: microseconds from its start to its end marker (``completion_spans``)."""
    with tempfile.TemporaryDirectory() as folder:
        jax.profiler.start_trace(folder, create_perfetto_trace=True)
        for _ in range(calls):
            state, metrics = step(state, batches)
        jax.block_until_ready(metrics)
        jax.profiler.stop_trace()
        (path,) = glob.glob(f"{folder}/**/*.trace.json.gz", recursive=True)
        events = json.load(gzip.open(path))
    events = [e for e in (events["traceEvents"] if isinstance(events, dict) else events) if e.get("ph") == "X"]
    operations = [e for e in events if not e["name"].startswith(_NOT_OPERATIONS)]
    ends = [e for e in events if e["name"].startswith(_END)]
    for e, span in zip(operations, completion_spans(operations, ends)):
        e["span"] = span
    return operations


def completion_spans(operations: list[dict], ends: list[dict]) -> list[float]:
    """Each operation's time from its start to its end: the later of its own event's end and the
    end of its "end: <name>" marker. Each event takes the first marker of its name, not taken by
    an earlier event, that starts at or after it; without one, its own duration."""
    markers = collections.defaultdict(list)
    for e in sorted(ends, key=lambda e: e["ts"]):
        markers[e["name"][len(_END) :]].append(e["ts"] + e["dur"])
    taken = collections.Counter()
    spans = [0.0] * len(operations)
    for i in sorted(range(len(operations)), key=lambda i: operations[i]["ts"]):
        e = operations[i]
        own, queue = e["ts"] + e["dur"], markers[e["name"]]
        while taken[e["name"]] < len(queue) and queue[taken[e["name"]]] < e["ts"]:
            taken[e["name"]] += 1  # a marker of an operation that began before the trace
        end = own
        if taken[e["name"]] < len(queue):
            end = max(own, queue[taken[e["name"]]])
            taken[e["name"]] += 1
        spans[i] = end - e["ts"]
    return spans


def _timeline(events: list[dict]):
    """The two busiest threads, the trace's first microsecond, and per microsecond how many of
    those threads run an event and how many operations are in flight past their own event."""
    threads = [tid for tid, _ in collections.Counter(e["tid"] for e in events).most_common(2)]
    spans = [e.get("span", e["dur"]) for e in events]
    begin, end = min(e["ts"] for e in events), max(e["ts"] + s for e, s in zip(events, spans))
    busy = np.zeros((len(threads), int(end - begin) + 1), bool)  # [threads, us]
    in_flight = np.zeros(int(end - begin) + 1, int)  # [us]
    for e, span in zip(events, spans):
        if e["tid"] in threads:
            busy[threads.index(e["tid"]), int(e["ts"] - begin) : int(e["ts"] + e["dur"] - begin) + 1] = True
        if span > e["dur"]:
            in_flight[int(e["ts"] + e["dur"] - begin) + 1 : int(e["ts"] + span - begin) + 1] += 1
    return begin, end, busy.sum(axis=0), in_flight


def idle_waits(events: list[dict]) -> list[float]:
    """Per event, the microseconds during which both threads were idle while it was in flight past
    its own event, each such microsecond shared equally among the operations then in flight."""
    begin, _, count, in_flight = _timeline(events)
    share = np.where((count == 0) & (in_flight > 0), 1.0 / np.maximum(in_flight, 1), 0.0)
    cumulative = np.concatenate([[0.0], np.cumsum(share)])
    waits = []
    for e in events:
        span = e.get("span", e["dur"])
        lo, hi = int(e["ts"] + e["dur"] - begin) + 1, int(e["ts"] + span - begin) + 1
        waits.append(float(cumulative[hi] - cumulative[lo]) if span > e["dur"] else 0.0)
    return waits


def thread_occupancy(events: list[dict]) -> dict:
    """Wall time (us, at 1 us resolution) with both, one or none of the two busiest threads running
    an operation's event, over the span of ``events``; and of the time with none, how much an
    operation was still in flight (an event's ``span``, when it has one, past its ``dur``)."""
    begin, end, count, in_flight = _timeline(events)
    return {
        "wall_us": float(end - begin),
        "both_us": float((count == 2).sum()),
        "one_us": float((count == 1).sum()),
        "none_us": float((count == 0).sum()),
        "none_in_flight_us": float(((count == 0) & (in_flight > 0)).sum()),
    }


def unroll_threefry() -> None:
    """Lower the threefry2x32 hash (jax's default random bits) unrolled on the CPU, as jax does on
    accelerators, instead of as a loop over its five rounds: the same bits in fewer operations.
    Reaches into jax's private lowering; for this experiment only."""
    from jax._src.random import threefry2x32
    from jax.extend.random import threefry2x32_p
    from jax.interpreters import mlir

    rule = functools.partial(threefry2x32._threefry2x32_lowering, use_rolled_loops=False)
    mlir.register_lowering(threefry2x32_p, mlir.lower_fun(rule, multiple_results=True), platform="cpu")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="hmp-nkcd")
    parser.add_argument("--env", default="dmc:cartpole-swingup")
    parser.add_argument("--calls", type=int, default=5, help="learner calls to time, then to trace")
    parser.add_argument("--top", type=int, default=15)
    parser.add_argument("--seeds", type=int, help="profile the vectorised call of this many seeds (hmp train --seeds)")
    parser.add_argument("--sources", action="store_true", help="also rank jax source lines by operation time")
    parser.add_argument("--json", default="benchmarks/results/learner_profile.json")
    parser.add_argument(
        "--unrolled-threefry",
        action="store_true",
        help="lower jax's threefry hash unrolled on the CPU, as on accelerators (XLA:CPU's default is a loop)",
    )
    args = parser.parse_args()
    if args.unrolled_threefry:
        unroll_threefry()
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
    for e, wait in zip(events, idle_waits(events)):
        per_op[e["name"]] += (e["dur"] + wait) / updates
        launches[e["name"]] += 1 / updates
    occupancy = {k: v / updates / 1e3 for k, v in thread_occupancy(events).items()}  # ms per update
    short = sum(e["dur"] for e in events if e["span"] < SHORT_US) / updates / 1e3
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
        "unrolled_threefry": args.unrolled_threefry,
        "ms_per_update": ms_per_update,
        "traced_ms_per_update": occupancy["wall_us"],
        "operations_per_update": len(events) / updates,
        "operation_ms_per_update": sum(per_op.values()) / 1e3,
        "short_operation_ms_per_update": short,
        "threads_ms_per_update": {
            "both": occupancy["both_us"],
            "one": occupancy["one_us"],
            "none": occupancy["none_us"],
            "none, an operation in flight": occupancy["none_in_flight_us"],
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
        f"{occupancy['both_us']:.1f} ms, one {occupancy['one_us']:.1f}, none {occupancy['none_us']:.1f} "
        f"({occupancy['none_in_flight_us']:.1f} of it with an operation in flight)"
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
