"""Acting: the target policy picks actions and records the behaviour log-density for Retrace."""
from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from hmp.mixture import Mixture


@dataclasses.dataclass(frozen=True)
class Actor:
    mixture: Mixture
    policy_net: nn.Module

    def make_act(self):
        """Jitted ``(params, obs [O], key) -> (action [D], behaviour log-density, component)``."""

        def act(params, obs, key):
            dist = self.policy_net.apply(params, obs)
            action, component = self.mixture.sample(key, dist)
            return action, self.mixture.log_prob(dist, action), component

        return jax.jit(act)

    def make_greedy(self):
        """Jitted ``(params, obs [O]) -> (action [D], component)``: the mixture's expected action,
        the deterministic action every evaluation uses, and the most probable component (what the
        evaluation's usage counts)."""

        def greedy(params, obs):
            dist = self.policy_net.apply(params, obs)
            return self.mixture.mean(dist), jnp.argmax(dist["selector"], axis=-1)

        return jax.jit(greedy)


def component_usage(components, num_components: int) -> list[float]:
    """Fraction of steps on which each component acted."""
    counts = jnp.bincount(jnp.asarray(components, jnp.int32), length=num_components)
    return (counts / max(len(components), 1)).tolist()
