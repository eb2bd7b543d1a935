"""The parsing in benchmarks/learner_profile.py, against hand computations (the benchmarks
themselves print speeds and are not run here)."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from learner_profile import op_names, thread_occupancy  # noqa: E402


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
