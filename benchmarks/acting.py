"""Milliseconds per acting call under each behaviour (agent.behaviour), measured alternately in one process.

    python benchmarks/acting.py [--env dmc:cheetah-run] [--preset hmp-nkcd] [--seeds 3] [--steps 2000]
                                [--rounds 3] [--pause] [--json benchmarks/results/acting.json]

The call is the training loop's: ``Actor.make_act(behaviour)`` vmapped over ``--seeds`` seeds, one
observation each, on the actor's device (hmp.loop.actor_copier), its actions fetched to the host as
the loop fetches them. Behaviour "critic" adds the critic at each component's mode. The
observation and action sizes are the environment's; the parameters are freshly initialised (the
time does not depend on their values). Each round times every behaviour in turn; the figure is
the median over rounds. ``--pause`` stops this machine's running ``hmp.cli train`` processes
(SIGSTOP) for the measurement and resumes them after.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ab_learner import pause_trials, resume_trials  # noqa: E402

from hmp.actor import Actor, acting_params  # noqa: E402
from hmp.config import BEHAVIOURS  # noqa: E402
from hmp.envs import make_env  # noqa: E402
from hmp.loop import actor_copier  # noqa: E402
from hmp.networks import build_networks  # noqa: E402
from hmp.presets import preset  # noqa: E402


def callers(preset_name: str, env_name: str, seeds: int):
    """Per behaviour, a function running one acting step of every seed and fetching its result."""
    env = make_env(env_name, 0, 2)
    spec = env.spec
    env.close()
    mixture, policy_net, critic_net = build_networks(preset(preset_name), spec.action_dim)
    obs = np.random.default_rng(0).normal(size=(seeds, spec.obs_dim)).astype(np.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    policy = jax.vmap(policy_net.init)(keys, jnp.asarray(obs))
    critic = jax.vmap(critic_net.init)(keys, jnp.asarray(obs), jnp.zeros((seeds, spec.action_dim)))
    to_actor, actor = actor_copier(), Actor(mixture, policy_net, critic_net)
    out = {}
    for behaviour in BEHAVIOURS:
        act = actor.make_act(behaviour)
        step = jax.vmap(lambda p, o, k, t, act=act: act(p, o, jax.random.fold_in(k, t)), in_axes=(0, 0, 0, None))
        call = jax.jit(step)
        params, act_keys = to_actor(acting_params(behaviour, policy, critic)), to_actor(keys)
        out[behaviour] = lambda t, call=call, params=params, act_keys=act_keys: jax.device_get(
            call(params, obs, act_keys, t)
        )
    return out, spec


def time_calls(call, steps: int) -> float:
    """ms per call over ``steps`` calls, after compiling."""
    call(0)
    begin = time.perf_counter()
    for t in range(steps):
        call(t)
    return 1000 * (time.perf_counter() - begin) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="dmc:cheetah-run")
    parser.add_argument("--preset", default="hmp-nkcd")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--pause", action="store_true", help="SIGSTOP running `hmp.cli train` processes meanwhile")
    parser.add_argument("--json", default="benchmarks/results/acting.json")
    args = parser.parse_args()
    calls, spec = callers(args.preset, args.env, args.seeds)
    pids = pause_trials() if args.pause else []
    try:
        rounds = [{b: time_calls(call, args.steps) for b, call in calls.items()} for _ in range(args.rounds)]
    finally:
        resume_trials(pids)
    median = {b: statistics.median(r[b] for r in rounds) for b in calls}
    print(
        f"{args.preset} on {args.env} (O={spec.obs_dim}, D={spec.action_dim}), {args.seeds} seeds, "
        f"{platform.machine()} ({os.cpu_count()} cpus): ms per acting call, rounds in order, median"
    )
    for b in calls:
        print(f"{b:10s} " + "  ".join(f"{r[b]:.3f}" for r in rounds) + f"   {median[b]:.3f}")
    print(f"critic / selector: {median['critic'] / median['selector']:.2f}")
    result = {
        "env": args.env,
        "preset": args.preset,
        "seeds": args.seeds,
        "steps": args.steps,
        "paused": pids,
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "rounds": rounds,
        "ms_per_call": median,
        "critic_over_selector": median["critic"] / median["selector"],
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
