"""A deterministic rule that lets the critic choose (`hmp eval --action critic`): per state, the mode
of the component whose mode the run's critic values highest, argmax_i Q(s, mode_i) (the selector's
own target under the default selector_target="mode" weighs the same values), against the default
rule, the mode of the selector's most probable component. Both are members of the policy class:
one component's mode acts.

    python docs/results/scripts/critic-chosen-mode.py [--episodes 5] RUN_FOLDER...

Per run: the mean return of each rule over the episodes (environment seed 12345, as `hmp eval`),
and the share of steps on which the two rules pick a different component. Tab-separated.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hmp.evaluate import load_saved, run_episodes


def compare(run: Path, episodes: int) -> tuple[float, float, float]:
    """The two rules' mean returns on the same episodes, and the share of steps they pick differently."""
    saved = load_saved(run, 12345)
    mixture, policy_net, actor = saved.mixture, saved.policy_net, saved.actor
    chosen_by_critic = actor.make_policy("critic")  # `hmp eval --action critic`

    def by_critic(params, obs, key, t):  # the critic's pick; as "component", whether the selector's differs
        action, best = chosen_by_critic(params, obs, key, t)
        return action, best != jnp.argmax(policy_net.apply(params[0], obs)["selector"])

    default = run_episodes(saved.env, actor.make_policy("mode"), saved.params, episodes, mixture.num_components)
    chosen = run_episodes(
        load_saved(run, 12345).env, jax.jit(by_critic), saved.acting_params("critic"), episodes, 2
    )  # the same episodes
    return float(np.mean(default.returns)), float(np.mean(chosen.returns)), chosen.usage[1]


parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("runs", nargs="+", type=Path)
parser.add_argument("--episodes", type=int, default=5)
args = parser.parse_args()
print("run\tdefault (most probable component's mode)\tcritic-chosen mode\tsteps where they differ")
for run in args.runs:
    default, chosen, differ = compare(run, args.episodes)
    print(f"{run}\t{default:.1f}\t{chosen:.1f}\t{differ:.2f}", flush=True)
