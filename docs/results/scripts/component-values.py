"""What the critic says of each component of a finished mixture: on states from the run's replay
buffer, the target critic's mean value at the component's mode action, over its own samples
(mean), and the soft value eta log mean exp(Q / eta) that the selector's default target uses, with
the run's E-step temperature eta; and how far the E-step's weights over the component's own samples
move from uniform, KL(softmax_j(Q_j / eta) || 1/n) over n = the learner's samples per component
(``estep_kl``; MPO's dual holds that KL to epsilon for one component). Prints one JSON object per
run folder.

    python docs/results/scripts/component-values.py RUN_FOLDER... [--states 4000] [--samples 10]

RUN_FOLDER: a finished run (its checkpoint.msgpack holds the learner and the replay buffer).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import flax
import jax
import jax.numpy as jnp
import numpy as np

from hmp import checkpoint, losses
from hmp.heads.base import categorical_kl
from hmp.learner import Learner
from hmp.networks import build_networks


def component_values(run: Path, states: int, samples: int) -> dict:
    saved = checkpoint.load(run)
    config, spec = saved.config, json.loads((run / "config.json").read_text())["env_spec"]
    mixture, policy_net, critic_net = build_networks(config.agent, spec["action_dim"])
    learner = Learner(config.agent, mixture, policy_net, critic_net)
    state = flax.serialization.from_state_dict(learner.init(jax.random.PRNGKey(0), spec["obs_dim"]), saved.learner)
    size = int(saved.replay["size"])
    rows = np.random.default_rng(0).choice(size, min(states, size), replace=False)
    obs = jnp.asarray(np.asarray(saved.replay["obs"])[rows], jnp.float32)
    params = policy_net.apply(state.target_policy, obs)
    duals = state.duals
    eta = float(losses.positive(jnp.asarray(duals["temperature"] if isinstance(duals, dict) else duals.temperature)))
    n = learner.samples_per_component()
    out = {
        "run": str(run),
        "env_steps": saved.env_steps,
        "temperature": eta,
        "samples_per_component": n,
        "components": [],
    }
    for i, (head, p) in enumerate(zip(mixture.heads, params["components"])):

        def sampled_q(seed: int, count: int, head=head, p=p):  # critic at `count` samples of the head: [count, B]
            keys = jax.random.split(jax.random.PRNGKey(seed), count)
            return jax.vmap(lambda k: critic_net.apply(state.target_critic, obs, head.sample(k, p)))(keys)

        q_mode = critic_net.apply(state.target_critic, obs, head.mode(p))
        q = sampled_q(i, samples)
        soft = eta * (jax.nn.logsumexp(q / eta, axis=0) - np.log(samples))
        log_w = jax.nn.log_softmax(sampled_q(1000 + i, n).T / eta, axis=-1)  # [B, n]
        estep_kl = categorical_kl(log_w, jnp.full_like(log_w, -np.log(n)))  # [B]
        out["components"].append(
            {
                "component": i,
                "kind": config.agent.components[i].kind,
                "selector": float(jnp.exp(params["selector"][:, i]).mean()),
                "q_mode": float(q_mode.mean()),
                "q_samples_mean": float(q.mean()),
                "q_samples_soft": float(soft.mean()),
                "estep_kl": float(estep_kl.mean()),
            }
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--states", type=int, default=4000)
    parser.add_argument("--samples", type=int, default=10)
    args = parser.parse_args()
    for run in args.runs:
        print(json.dumps(component_values(run, args.states, args.samples)))


if __name__ == "__main__":
    main()
