"""A check of Figure 7's finished runs on ANYmal run: where each policy's return goes.

    python docs/results/scripts/anymal-run-fig7-check.py SWEEP_TASK_FOLDER

SWEEP_TASK_FOLDER: a sweep's anymal-run folder holding its variants' seed_<s> runs with their
parameters, such as RUNS/fig7-anymal/anymal-run of docs/results/scripts/paper-figures.sh (the
committed record keeps metrics, not parameters); any sweep's anymal-run folder will do. Per
variant (its sub-folders) and seed, 5 episodes by the
deterministic rule (the mode of the most probable component) and 5 sampled: their lengths in
decisions (500 at the action repeat of 2, fewer where the robot falls) and returns; for the
deterministic episodes, the mean over steps of each reward factor (the environment's
``reward_*`` info) and the share of action dimensions at an end of [-1, 1] (|a| >= 0.99); at
their states, each Gaussian's median scale and the share of its mean's dimensions beyond ±1.
Output: docs/results/anymal-run-fig7-check.txt.

The runs trained on 9a5f56c, whose ANYmal observation took the base's orientation one physics
substep early; this script needs the later environment (it reports the reward factors), which
observes the state after the step, so its episodes differ a little from those the runs'
evaluation saw.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hmp.evaluate import load_saved, run_episodes

FACTORS = ("move", "upright", "steady", "effort", "limits")


def recording(policy):
    """``policy`` that also records, per step, the share of action dimensions at +-1 and the state."""
    saturated, states = [], []

    def recorded(params, obs, key, t):
        action, component = policy(params, obs, key, t)
        saturated.append(np.mean(np.abs(np.asarray(action)) >= 0.99))
        states.append(obs)
        return action, component

    return recorded, saturated, states


if len(sys.argv) != 2:
    sys.exit(__doc__)
folder = Path(sys.argv[1])
print("deterministic: factor means over steps " + ", ".join(FACTORS) + "; share of action dims at +-1")
for variant in sorted(p.name for p in folder.iterdir() if p.is_dir()):
    for run in sorted((folder / variant).glob("seed_*")):
        seed = int(run.name.removeprefix("seed_"))
        saved = load_saved(run, seed)
        actor, mixture, env = saved.actor, saved.mixture, saved.env
        recorded, saturated, states = recording(actor.make_policy("mode"))

        mode = run_episodes(env, recorded, saved.params, 5, mixture.num_components)
        sampled = run_episodes(
            env, actor.make_policy("sample"), saved.params, 5, mixture.num_components, jax.random.PRNGKey(seed)
        )
        factors = " ".join(f"{mode.info['reward_' + name]:.3f}" for name in FACTORS)
        print(
            f"{variant} seed {seed}: mode lengths {mode.lengths} returns {[round(r) for r in mode.returns]}; "
            f"sampled lengths {sampled.lengths} returns {[round(r) for r in sampled.returns]}"
        )
        print(
            f"  deterministic: factors {factors}; at +-1 {np.mean(saturated):.2f}; "
            f"forward velocity {mode.info['forward_velocity']:.2f} m/s"
        )
        components = saved.policy_net.apply(saved.params, jnp.asarray(np.stack(states)))["components"]  # [S, 12] each
        print(
            "  at those states: "
            + "; ".join(
                f"{head.kind} {i} (sigma_ini {head.sigma_ini}) median scale {np.median(c['scale']):.3f}, "
                f"mean beyond +-1 {np.mean(np.abs(np.asarray(c['mean'])) > 1):.2f}"
                for i, (head, c) in enumerate(zip(saved.config.agent.components, components))
            ),
            flush=True,
        )
