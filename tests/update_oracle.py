"""Fingerprints of one learner update on fixed inputs, for every preset: the losses, every KL and
multiplier, and the gradients, so that a change meant to leave the update's math as it is can be
checked against the implementation it replaces (tests/test_update_oracle.py).

    PYTHONPATH=REFERENCE_CHECKOUT python tests/update_oracle.py --write tests/data/update_oracle.json

records them with the ``hmp`` package of REFERENCE_CHECKOUT (a worktree at the reference commit);
the test recomputes them with the code under test. Only APIs that both share are used here.

The inputs: a learner initialised from a fixed key, its online policy moved off the target by small
noise (so that every KL and its gradient is non-zero), and a batch [T, B] of random transitions
whose actions come from every component (inside the box, at its ends, and beyond it).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hmp.config import RunConfig

try:
    from hmp.overrides import apply_overrides
except ImportError:  # a reference checkout from before hmp/overrides.py
    from hmp.config import apply_overrides
from hmp.learner import Learner
from hmp.networks import build_networks
from hmp.presets import PRESETS, preset

OBS_DIM, ACTION_DIM, T, B = 5, 4, 3, 6
# (preset, --set overrides): every preset under the defaults, the mixtures with the selector scored
# over the components' samples, and under Eq. 8's credit.
MIXTURES = ("hmp-nkcd", "hmp-nc", "rhpo")
CASES = (
    [(name, ()) for name in PRESETS]
    + [("hmp-random:seed=3,k=5", ())]
    + [(name, ("agent.selector_target=samples",)) for name in MIXTURES]
    + [(name, ("agent.credit=mixture", "agent.selector_target=samples")) for name in MIXTURES]
)


def case_name(name: str, overrides: tuple) -> str:
    return " ".join((name,) + overrides)


def fixed_inputs(name: str, overrides: tuple):
    agent = apply_overrides(RunConfig(agent=preset(name)), list(overrides)).agent
    mixture, policy_net, critic_net = build_networks(agent, ACTION_DIM)
    learner = Learner(agent, mixture, policy_net, critic_net)
    state = learner.init(jax.random.PRNGKey(0), OBS_DIM)
    rng = np.random.default_rng(0)
    # Online parameters off the target: each leaf moved by 5% of its own scale (at least 1e-3).
    policy = jax.tree.map(
        lambda x: x + rng.normal(0.0, 0.05, x.shape).astype(np.float32) * max(float(np.std(x)), 1e-3 / 0.05),
        state.policy,
    )
    actions = rng.choice([-1.0, 1.0, 0.0], (T, B, ACTION_DIM)) * rng.uniform(0.2, 1.6, (T, B, ACTION_DIM))
    actions[0, 0] = 1.0  # exactly at an end, as a bang-bang head acts
    batch = {
        "obs": rng.normal(size=(T, B, OBS_DIM)),
        "next_obs": rng.normal(size=(T, B, OBS_DIM)),
        "action": actions,
        "reward": rng.uniform(size=(T, B)),
        "discount": np.ones((T, B)),
        "end": (rng.uniform(size=(T, B)) < 0.2).astype(np.float64),
        "behaviour_log_prob": rng.normal(-2.0, 1.0, (T, B)),
    }
    batch = {k: jnp.asarray(v, jnp.float32) for k, v in batch.items()}
    return learner, state, policy, batch


def former_optimizers(agent, policy: dict) -> tuple:
    """The learner's three optimisers as they were before each Adam worked on the parameter tree:
    each through optax.flatten (one vector of its parameters' leaves). Returns (policy, critic,
    duals) optax transformations."""
    clip = agent.learner.grad_clip
    rates = {"selector": agent.selector.learning_rate}
    rates |= {f"component_{i}": c.learning_rate for i, c in enumerate(agent.components)}
    flat_adams = {
        name: optax.flatten(optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr))) for name, lr in rates.items()
    }
    return (
        optax.multi_transform(flat_adams, {"params": {name: name for name in policy["params"]}}),
        optax.flatten(optax.chain(optax.clip_by_global_norm(clip), optax.adam(agent.critic.learning_rate))),
        optax.flatten(optax.adam(agent.mpo.dual_learning_rate)),
    )


def fingerprint(name: str, overrides: tuple = ()) -> dict:
    """The values of ``Learner._loss`` and its gradient on the fixed inputs of this case: the total
    loss, the policy and critic losses, every KL and multiplier, and per gradient leaf (by path) its
    sum, its norm and its dot product with a fixed random vector."""
    learner, state, policy, batch = fixed_inputs(name, overrides)
    trainable = (policy, state.critic, state.duals)
    (total, metrics), grads = jax.jit(jax.value_and_grad(learner._loss, has_aux=True))(
        trainable, state, batch, jax.random.PRNGKey(1)
    )
    out = {
        "total": float(total),
        "policy_loss": float(metrics.policy_loss),
        "critic_loss": float(metrics.critic_loss),
        "temperature": float(metrics.temperature),
        "responsibility": np.asarray(metrics.responsibility).tolist(),
    }
    out |= {f"kl/{k}": float(v) for k, v in metrics.kl.items()}
    out |= {f"multiplier/{k}": float(v) for k, v in metrics.multiplier.items()}
    for path, leaf in jax.tree_util.tree_leaves_with_path(grads):
        key = "grad/" + jax.tree_util.keystr(path)
        flat = np.asarray(leaf, np.float64).ravel()
        direction = np.random.default_rng(flat.size).normal(size=flat.size)
        out[key] = [float(flat.sum()), float(np.linalg.norm(flat)), float(flat @ direction)]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", required=True, help="JSON file to write the fingerprints to")
    args = parser.parse_args()
    import subprocess

    import hmp

    commit = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=Path(hmp.__file__).parent, capture_output=True, text=True
    ).stdout.strip()
    result = {"commit": commit, "cases": {case_name(n, o): fingerprint(n, o) for n, o in CASES}}
    Path(args.write).parent.mkdir(parents=True, exist_ok=True)
    Path(args.write).write_text(json.dumps(result, indent=1))
    print(f"wrote {len(result['cases'])} cases to {args.write}", file=sys.stderr)


if __name__ == "__main__":
    main()
