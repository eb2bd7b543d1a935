"""Learner and training throughput, next to the machine's float32 matmul ceiling.

    python benchmarks/learner_speed.py [--presets mpo hmp-nkcd] [--env dmc:cartpole-swingup] [--json out.json]
                                       [--seeds 1 4 8] [--seeds-preset hmp-nkcd] [--set profile=paper]

Prints tables and writes JSON: learner updates/s per preset at the default sizes, the update's
achieved GFLOP/s (XLA's FLOP count of the compiled update / measured time), a 2048x2048 float32
matmul's GFLOP/s measured in the same run, end-to-end environment steps/s while training, and
where a training second goes (environment, acting call, replay sampling, learner call,
checkpoints; train.PhaseTimer). Then the cost of S seeds vectorised in one process
(hmp train --seeds) against one seed: the vmapped learner call and end-to-end training, each as
time for S seeds / time for one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental.compilation_cache import compilation_cache

from hmp.config import RunConfig
from hmp.envs import make_env
from hmp.learner import Learner
from hmp.networks import build_networks
from hmp.presets import PRESETS, preset
from hmp.replay import SequenceReplay

try:
    from hmp.loop import PhaseTimer, stack_seeds, train_seeds
    from hmp.overrides import apply_overrides
except ImportError:  # an older checkout measured by ab_learner.py (before hmp/loop.py and hmp/overrides.py)
    from hmp.config import apply_overrides
    from hmp.train import PhaseTimer, stack_seeds, train_seeds


def matmul_gflops(n: int = 2048, repeats: int = 20) -> float:
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    f(a).block_until_ready()
    start = time.perf_counter()
    for _ in range(repeats):
        f(a).block_until_ready()
    return 2 * n**3 * repeats / (time.perf_counter() - start) / 1e9


def update_inputs(name: str, env_name: str, seeds: int | None = None, overrides: tuple = ()):
    """The jitted learner call of preset ``name`` at the default sizes, a learner state and a call's
    batches drawn from a replay of random transitions (the cost of an update does not depend on the
    data); ``seeds``: the vectorised call over that many stacked seed states. Returns (step, state,
    batches, agent config)."""
    spec = make_env(env_name).spec
    agent = apply_overrides(RunConfig(agent=preset(name)), list(overrides)).agent
    mixture, policy_net, critic_net = build_networks(agent, spec.action_dim)
    learner = Learner(agent, mixture, policy_net, critic_net)
    lp, T = agent.learner, agent.critic.retrace_steps
    replay = SequenceReplay(5000, spec.obs_dim, spec.action_dim, T)
    rng = np.random.default_rng(0)
    for _ in range(5000):
        replay.add(
            obs=rng.normal(size=spec.obs_dim),
            action=rng.uniform(-1, 1, spec.action_dim),
            reward=rng.uniform(),
            discount=1.0,
            end=float(rng.uniform() < 0.01),
            next_obs=rng.normal(size=spec.obs_dim),
            behaviour_log_prob=0.0,
        )
    if seeds is None:
        state = learner.init(jax.random.PRNGKey(0), spec.obs_dim)
        batches = jax.tree.map(jnp.asarray, replay.sample(rng, lp.batch_size, lp.updates_per_call))
    else:
        state = stack_seeds([learner.init(jax.random.PRNGKey(s), spec.obs_dim) for s in range(seeds)], jnp)
        batches = jax.tree.map(
            jnp.asarray, stack_seeds([replay.sample(rng, lp.batch_size, lp.updates_per_call) for _ in range(seeds)])
        )
    return learner.make_step(vectorised=seeds is not None), state, batches, agent


def learner_speed(name: str, env_name: str, calls: int, seeds: int | None = None, overrides: tuple = ()) -> dict:
    """Learner updates/s; ``seeds``: the vectorised call over that many stacked seed states."""
    step, state, batches, agent = update_inputs(name, env_name, seeds, overrides)
    lp, T = agent.learner, agent.critic.retrace_steps
    flops = step.lower(state, batches).compile().cost_analysis()
    # XLA counts the body of the scanned loop once: this is the cost of one update (of all seeds).
    flops = (flops[0] if isinstance(flops, list) else flops).get("flops", float("nan"))
    state, _ = step(state, batches)
    jax.block_until_ready(state)
    start = time.perf_counter()
    for _ in range(calls):
        state, metrics = step(state, batches)
    jax.block_until_ready(metrics)
    seconds = (time.perf_counter() - start) / (calls * lp.updates_per_call)
    return {
        "preset": name,
        "seeds": seeds,
        "updates_per_s": 1 / seconds,
        "ms_per_update": 1e3 * seconds,
        "gflop_per_update": flops / 1e9,
        "gflops": flops / seconds / 1e9,
        "batch": lp.batch_size,
        "sequence": T,
        "samples": agent.mpo.num_samples,
    }


def training_speed(
    name: str, env_name: str, steps: int, seeds: int = 1, breakdown: dict | None = None, overrides: tuple = ()
) -> float:
    """End-to-end env steps/s of each seed, ``seeds`` of them trained together (train_seeds).

    Compilation is left out: a short run first fills a persistent compilation cache, from which the
    measured run loads its programs. ``breakdown``: filled with the share of the measured time (after
    the step-0 evaluation) spent in each phase of the loop (train.PhaseTimer), "other" the rest."""

    def run(steps: int, timer: PhaseTimer) -> float:
        base = apply_overrides(
            RunConfig(
                env=env_name, preset=name, steps=steps, eval_every=10 * steps, eval_episodes=1, agent=preset(name)
            ),
            ["learner.min_replay=500", *overrides],
        )
        configs = [dataclasses.replace(base, seed=s) for s in range(seeds)]
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            results = train_seeds(configs, [Path(tmp) / f"seed_{s}" for s in range(seeds)], progress=False, timer=timer)
            total = time.perf_counter() - start
        return total - results[0][0]["wall_time_s"]  # less the step-0 evaluations (and what came before)

    with tempfile.TemporaryDirectory() as cache:
        compilation_cache.reset_cache()  # JAX keeps the first cache it opened: point it at this one
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        run(1200, PhaseTimer())  # compiles the loop's programs (learning starts at agent step 500)
        timer = PhaseTimer()
        measured = run(steps, timer)
        jax.config.update("jax_compilation_cache_dir", None)
        compilation_cache.reset_cache()
    if breakdown is not None:
        phases = {phase: seconds for phase, seconds in timer.seconds.items() if phase != "evaluation"}
        breakdown |= {phase: seconds / measured for phase, seconds in sorted(phases.items())}
        breakdown["other"] = 1.0 - sum(breakdown.values())
    return steps / measured


def seeds_cost(
    name: str, env_name: str, calls: int, counts: list[int], train_steps: int, overrides: tuple = ()
) -> list[dict]:
    """Time for S vectorised seeds / time for one seed (the same vectorised path with S = 1)."""
    rows = []
    for count in counts:
        row = learner_speed(name, env_name, calls, seeds=count, overrides=overrides)
        row["train_env_steps_per_s"] = (
            training_speed(name, env_name, train_steps, count, overrides=overrides) if train_steps else None
        )
        rows.append(row)
    one = next(r for r in rows if r["seeds"] == 1)
    for r in rows:
        r["learner_cost_vs_one_seed"] = one["updates_per_s"] / r["updates_per_s"]
        r["train_cost_vs_one_seed"] = one["train_env_steps_per_s"] / r["train_env_steps_per_s"] if train_steps else None
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=list(PRESETS))
    parser.add_argument("--env", default="dmc:cartpole-swingup")
    parser.add_argument("--calls", type=int, default=10)
    parser.add_argument("--train-steps", type=int, default=6000, help="env steps of the end-to-end measurement")
    parser.add_argument("--json", default="benchmarks/results/learner_speed.json", help="where to write the figures")
    parser.add_argument(
        "--seeds",
        nargs="*",
        type=int,
        default=[1, 4, 8],
        help="seed counts for the vectorised-seeds cost (1 is always added); none: skip",
    )
    parser.add_argument("--seeds-preset", default="hmp-nkcd")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config overrides for every measurement, e.g. --set profile=paper",
    )
    parser.add_argument("--seeds-train-steps", type=int, default=2000, help="env steps of each end-to-end run")
    args = parser.parse_args()

    ceiling = matmul_gflops()
    rows = []
    for name in args.presets:
        row = learner_speed(name, args.env, args.calls, overrides=args.overrides)
        row["phases"] = {}
        row["train_env_steps_per_s"] = (
            training_speed(name, args.env, args.train_steps, breakdown=row["phases"], overrides=args.overrides)
            if args.train_steps
            else None
        )
        rows.append(row)
    print(
        f"machine: {platform.node()} {platform.processor() or platform.machine()}, "
        f"{jax.device_count()} x {jax.devices()[0].device_kind}; env {args.env}"
    )
    print(f"float32 2048x2048 matmul: {ceiling:.1f} GFLOP/s")
    print(
        f"{'preset':10} {'updates/s':>10} {'ms/update':>10} {'GFLOP/upd':>10} {'GFLOP/s':>8} {'% matmul':>9} "
        f"{'train env steps/s':>18}"
    )
    for r in rows:
        e2e = f"{r['train_env_steps_per_s']:.0f}" if r["train_env_steps_per_s"] else "-"
        print(
            f"{r['preset']:10} {r['updates_per_s']:10.1f} {r['ms_per_update']:10.1f} {r['gflop_per_update']:10.2f} "
            f"{r['gflops']:8.1f} {100 * r['gflops'] / ceiling:8.1f}% {e2e:>18}"
        )
    if args.train_steps:
        phases = sorted({phase for r in rows for phase in r["phases"]})
        print("\nwhere a training second goes (share of the end-to-end time, step-0 evaluation excluded):")
        print(f"{'preset':10} " + " ".join(f"{p:>16}" for p in phases))
        for r in rows:
            print(f"{r['preset']:10} " + " ".join(f"{100 * r['phases'].get(p, 0.0):15.1f}%" for p in phases))
    seed_rows = []
    if args.seeds:
        counts = sorted(set(args.seeds) | {1})
        seed_rows = seeds_cost(args.seeds_preset, args.env, args.calls, counts, args.seeds_train_steps, args.overrides)
        print(
            f"\nvectorised seeds ({args.seeds_preset}): cost of S seeds in one process / one seed "
            f"(S separate runs would cost S)"
        )
        print(f"{'seeds':>5} {'updates/s':>10} {'learner cost':>13} {'train env steps/s/seed':>23} {'train cost':>11}")
        for r in seed_rows:
            e2e = f"{r['train_env_steps_per_s']:.0f}" if r["train_env_steps_per_s"] else "-"
            cost = f"{r['train_cost_vs_one_seed']:.2f}x" if r["train_cost_vs_one_seed"] else "-"
            print(
                f"{r['seeds']:5d} {r['updates_per_s']:10.1f} {r['learner_cost_vs_one_seed']:12.2f}x "
                f"{e2e:>23} {cost:>11}"
            )
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "env": args.env,
                "machine": platform.node(),
                "overrides": args.overrides,
                "devices": [str(d) for d in jax.devices()],
                "matmul_gflops": ceiling,
                "presets": rows,
                "vectorised_seeds": seed_rows,
            },
            indent=2,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
