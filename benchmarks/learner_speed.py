"""Learner and training throughput, next to the machine's float32 matmul ceiling.

    python benchmarks/learner_speed.py [--presets mpo hmp-nkcd] [--env dmc:cartpole-swingup] [--json out.json]

Prints a table and writes JSON: learner updates/s per preset at the default sizes, the update's
achieved GFLOP/s (XLA's FLOP count of the compiled update / measured time), a 2048x2048 float32
matmul's GFLOP/s measured in the same run, and end-to-end environment steps/s while training.
"""
from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hmp.config import PRESETS, RunConfig, apply_overrides, preset
from hmp.envs import make_env
from hmp.learner import Learner
from hmp.networks import build_networks
from hmp.replay import SequenceReplay
from hmp.train import train


def matmul_gflops(n: int = 2048, repeats: int = 20) -> float:
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    f(a).block_until_ready()
    start = time.perf_counter()
    for _ in range(repeats):
        f(a).block_until_ready()
    return 2 * n**3 * repeats / (time.perf_counter() - start) / 1e9


def learner_speed(name: str, env_name: str, calls: int) -> dict:
    spec = make_env(env_name).spec
    agent = preset(name)
    mixture, policy_net, critic_net = build_networks(agent, spec.action_dim)
    learner = Learner(agent, mixture, policy_net, critic_net)
    lp, T = agent.learner, agent.critic.retrace_steps
    replay = SequenceReplay(5000, spec.obs_dim, spec.action_dim, T)
    rng = np.random.default_rng(0)
    for _ in range(5000):  # random transitions: the cost of an update does not depend on the data
        replay.add(obs=rng.normal(size=spec.obs_dim), action=rng.uniform(-1, 1, spec.action_dim),
                   reward=rng.uniform(), discount=1.0, end=float(rng.uniform() < 0.01),
                   next_obs=rng.normal(size=spec.obs_dim), behaviour_log_prob=0.0)
    state = learner.init(jax.random.PRNGKey(0), spec.obs_dim)
    batches = jax.tree.map(jnp.asarray, replay.sample(rng, lp.batch_size, lp.updates_per_call))
    step = learner.make_step()
    flops = step.lower(state, batches).compile().cost_analysis()
    # XLA counts the body of the scanned loop once: this is the cost of one update.
    flops = (flops[0] if isinstance(flops, list) else flops).get("flops", float("nan"))
    state, _ = step(state, batches)
    jax.block_until_ready(state)
    start = time.perf_counter()
    for _ in range(calls):
        state, metrics = step(state, batches)
    jax.block_until_ready(metrics)
    seconds = (time.perf_counter() - start) / (calls * lp.updates_per_call)
    return {"preset": name, "updates_per_s": 1 / seconds, "ms_per_update": 1e3 * seconds,
            "gflop_per_update": flops / 1e9, "gflops": flops / seconds / 1e9,
            "batch": lp.batch_size, "sequence": T, "samples": agent.mpo.num_samples}


def training_speed(name: str, env_name: str, steps: int) -> float:
    cfg = apply_overrides(RunConfig(env=env_name, preset=name, steps=steps, eval_every=10 * steps, eval_episodes=1,
                                    agent=preset(name)), ["learner.min_replay=500"])
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        rows = train(cfg, Path(tmp), progress=False)
        total = time.perf_counter() - start
    eval_time = rows[0]["wall_time_s"]  # the step-0 evaluation and compilation happen before acting
    return steps / (total - eval_time)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=list(PRESETS))
    parser.add_argument("--env", default="dmc:cartpole-swingup")
    parser.add_argument("--calls", type=int, default=10)
    parser.add_argument("--train-steps", type=int, default=6000, help="env steps of the end-to-end measurement")
    parser.add_argument("--json", default="benchmarks/results/learner_speed.json")
    args = parser.parse_args()

    ceiling = matmul_gflops()
    rows = []
    for name in args.presets:
        row = learner_speed(name, args.env, args.calls)
        row["train_env_steps_per_s"] = training_speed(name, args.env, args.train_steps) if args.train_steps else None
        rows.append(row)
    print(f"machine: {platform.node()} {platform.processor() or platform.machine()}, "
          f"{jax.device_count()} x {jax.devices()[0].device_kind}; env {args.env}")
    print(f"float32 2048x2048 matmul: {ceiling:.1f} GFLOP/s")
    print(f"{'preset':10} {'updates/s':>10} {'ms/update':>10} {'GFLOP/upd':>10} {'GFLOP/s':>8} {'% matmul':>9} {'train env steps/s':>18}")
    for r in rows:
        e2e = f"{r['train_env_steps_per_s']:.0f}" if r["train_env_steps_per_s"] else "-"
        print(f"{r['preset']:10} {r['updates_per_s']:10.1f} {r['ms_per_update']:10.1f} {r['gflop_per_update']:10.2f} "
              f"{r['gflops']:8.1f} {100 * r['gflops'] / ceiling:8.1f}% {e2e:>18}")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"env": args.env, "matmul_gflops": ceiling, "presets": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
