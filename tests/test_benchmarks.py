"""The parsing in benchmarks/learner_profile.py, against hand computations (the benchmarks
themselves print speeds and are not run here)."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from learner_profile import completion_spans, idle_waits, op_names, thread_occupancy  # noqa: E402


def test_thread_occupancy_against_a_per_microsecond_count():
    rng = np.random.default_rng(0)
    events = [
        {"tid": tid, "ts": float(rng.integers(0, 400)), "dur": float(rng.integers(1, 30))}
        for tid in (7, 7, 7, 9, 9, 9, 9)
        for _ in range(3)
    ]
    events.append({"tid": 5, "ts": 0.0, "dur": 1000.0})  # a third, rarer thread: not counted
    result = thread_occupancy(events)
    begin, end = 0.0, 1000.0
    assert result["wall_us"] == end - begin
    busy = {tid: np.zeros(1001, bool) for tid in (7, 9)}
    for e in events:
        if e["tid"] in busy:
            busy[e["tid"]][int(e["ts"]) : int(e["ts"] + e["dur"]) + 1] = True
    count = busy[7].astype(int) + busy[9]
    assert (result["both_us"], result["one_us"], result["none_us"]) == (
        (count == 2).sum(),
        (count == 1).sum(),
        (count == 0).sum(),
    )


def test_completion_spans_pair_each_launch_with_its_end_marker():
    # Operation "a" runs three times: launched for 2 us, finished asynchronously 50, 3 and 40 us
    # after its start; a marker before the first launch belongs to a call outside the trace.
    # "b" finishes within its own event, and "c" has no marker at all.
    rng = np.random.default_rng(1)
    starts = np.sort(rng.uniform(100, 1000, 3))
    ops = [{"name": "a", "ts": float(t), "dur": 2.0} for t in starts]
    ops += [{"name": "b", "ts": 10.0, "dur": 7.0}, {"name": "c", "ts": 20.0, "dur": 4.0}]
    ends = [{"name": "end: a", "ts": float(t + d - 0.5), "dur": 0.5} for t, d in zip(starts, (50.0, 3.0, 40.0))]
    ends += [{"name": "end: a", "ts": 1.0, "dur": 0.5}, {"name": "end: b", "ts": 12.0, "dur": 0.3}]
    order = rng.permutation(len(ops))  # the pairing does not depend on the events' order
    spans = completion_spans([ops[i] for i in order], [ends[i] for i in rng.permutation(len(ends))])
    np.testing.assert_allclose([spans[list(order).index(i)] for i in range(len(ops))], [50, 3, 40, 7, 4], rtol=1e-12)


def test_thread_occupancy_counts_an_operation_in_flight_apart_from_idle_time():
    events = [
        {"tid": 1, "ts": 0.0, "dur": 10.0, "span": 100.0},  # launched, then runs out of sight to 100
        {"tid": 1, "ts": 150.0, "dur": 20.0},
        {"tid": 2, "ts": 40.0, "dur": 20.0},
    ]
    result = thread_occupancy(events)
    # us 0-10 and 150-170 on thread 1, 40-60 on thread 2 (each end inclusive at 1 us resolution)
    assert result["wall_us"] == 170.0
    assert result["both_us"] == 0.0 and result["one_us"] == 11 + 21 + 21
    assert result["none_us"] == 171 - 53
    # idle but with the first operation in flight: us 11-39 and 61-100
    assert result["none_in_flight_us"] == 29 + 40


def test_idle_waits_share_the_idle_time_among_the_operations_in_flight():
    events = [
        {"tid": 1, "ts": 0.0, "dur": 10.0, "span": 100.0},  # in flight at us 11-100
        {"tid": 2, "ts": 20.0, "dur": 5.0, "span": 60.0},  # in flight at us 26-80
        {"tid": 1, "ts": 150.0, "dur": 20.0},
    ]
    # idle us 11-19: the first alone (9); 26-80: both (55, halved); 81-100: the first alone (20)
    np.testing.assert_allclose(idle_waits(events), [9 + 27.5 + 20, 27.5, 0.0])
    assert sum(idle_waits(events)) == thread_occupancy(events)["none_in_flight_us"]


def test_op_names_map_instructions_to_their_jax_source():
    def f(x, w):
        return jnp.tanh(x @ w).sum()

    x, w = jnp.ones((8, 4)), jnp.ones((4, 3))
    text = jax.jit(f).lower(x, w).compile().as_text()
    names = op_names(text)
    assert names and all(isinstance(v, str) for v in names.values())
    assert any(v.endswith("dot_general") for v in names.values())
    assert any("tanh" in v for v in names.values())
    assert all(f"{name} = " in text for name in names)


def test_parallel_trials_rate_is_over_the_last_two_evaluations(tmp_path):
    from parallel_trials import _rate

    run = tmp_path / "seed_0"
    run.mkdir()
    (run / "metrics.csv").write_text("env_steps,eval_return,wall_time_s\n0,1.0,2.0\n4000,2.0,30.5\n8000,3.0,80.5\n")
    assert _rate(tmp_path) == (8000 - 4000) / (80.5 - 30.5)


def test_part_names_the_network_and_the_pass():
    from learner_profile import part

    assert part("jvp(Critic)/MLP_0/Dense_1/dot_general") == "critic, forward"
    assert part("transpose(jvp(Policy))/component_3/MLP_0/Dense_0/dot_general") == "component 3, backward"
    assert part("jvp(Policy)/selector/MLP_0/LayerNorm_0/reduce_sum") == "selector, forward"
    assert part("jvp()/reduce_sum") == "rest, forward" and part("") == "rest, forward"
