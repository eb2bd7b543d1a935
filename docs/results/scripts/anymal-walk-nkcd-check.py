"""A check of ANYmal walk hmp-nkcd's finished runs (Figure 4): how long their evaluation episodes
last under each rule, and how often the Kumaraswamy's shapes put its mode at an end of [-1, 1].

    python docs/results/scripts/anymal-walk-nkcd-check.py SWEEP_TASK_FOLDER

SWEEP_TASK_FOLDER: a sweep's anymal-walk folder holding hmp-nkcd/seed_0..2 with their parameters,
such as RUNS/fig4-anymal/anymal-walk of docs/results/scripts/paper-figures.sh (the committed
record keeps metrics, not parameters). Per seed: 3 episodes by the deterministic
rule (the mode of the most probable component) and 3 sampled, their lengths in decisions (500 at
the action repeat of 2) and returns; then, at the 201 states of a zero-action rollout (the robot
standing), the Kumaraswamy's median shapes per joint and the share of (state, joint) pairs with a
shape below 1, where its mode is an end of the range. Output: docs/results/anymal-walk-nkcd-check.txt.

The output was written with the ANYmal environment of the runs' code (9a5f56c, as at 7c393d7).
Since 27f04d7 the environment observes the base's orientation one physics substep later (from
its quaternion), so on later code the episodes, which the policy was trained on the old
observation for, come out differently; the shapes at the standing states do not.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hmp.evaluate import load_saved, run_episodes

if len(sys.argv) != 2:
    sys.exit(__doc__)
folder = Path(sys.argv[1]) / "hmp-nkcd"
for seed in range(3):
    run = folder / f"seed_{seed}"
    saved = load_saved(run, 0)
    config, env, mixture, policy_net, params, actor = (
        saved.config,
        saved.env,
        saved.mixture,
        saved.policy_net,
        saved.params,
        saved.actor,
    )
    mode = run_episodes(env, actor.make_policy("mode"), params, 3, mixture.num_components)
    sampled = run_episodes(env, actor.make_policy("sample"), params, 3, mixture.num_components, jax.random.PRNGKey(1))
    observations = [env.reset()]
    for _ in range(200):
        observations.append(env.step(np.zeros(env.spec.action_dim, np.float32)).obs)
    k = next(i for i, head in enumerate(config.agent.components) if head.kind == "kumaraswamy")
    kumaraswamy = policy_net.apply(params, jnp.asarray(np.stack(observations)))["components"][k]  # [201, 12] each
    a, b = np.asarray(kumaraswamy["a"]), np.asarray(kumaraswamy["b"])
    print(
        f"seed {seed}: mode lengths {mode.lengths} returns {[round(r) for r in mode.returns]}; "
        f"sampled lengths {sampled.lengths} returns {[round(r) for r in sampled.returns]}"
    )
    for name, shape in (("a", a), ("b", b)):
        print(f"  Kumaraswamy median {name} per joint: {' '.join(f'{x:.2f}' for x in np.median(shape, 0))}")
    print(f"  share of (state, joint) pairs with a < 1 or b < 1: {np.mean((a < 1) | (b < 1)):.2f}")
