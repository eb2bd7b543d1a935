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

    def make_policy(self, rule: str):
        """Jitted ``(params, obs [O], key, t) -> (action [D], component)``: how an evaluation acts.

        "mode": the mode of the most probable component, which is the component returned (one
        component acts at a time, the paper's Figure 2 view; the default). "mean": the mixture's
        expected action sum_i piH(i|s) E_i[a], with the most probable component. "median": the
        per-dimension median of the most probable component (inside the range where a bounded
        head's mode sits at an end). "sample": a
        component drawn from the selector, then an action from it, with the key folded with the
        evaluation step t.
        """
        if rule not in ("mode", "median", "mean", "sample"):
            raise ValueError(f"unknown evaluation action {rule!r}; choose from mode, median, mean, sample")

        def policy(params, obs, key, t):
            dist = self.policy_net.apply(params, obs)
            if rule == "sample":
                return self.mixture.sample(jax.random.fold_in(key, t), dist)
            if rule == "mode":
                return self.mixture.mode(dist)
            if rule == "median":
                return self.mixture.median(dist)
            return self.mixture.mean(dist), jnp.argmax(dist["selector"], axis=-1)

        return jax.jit(policy)


def component_usage(components, num_components: int) -> list[float]:
    """Fraction of steps on which each component acted."""
    counts = jnp.bincount(jnp.asarray(components, jnp.int32), length=num_components)
    return (counts / max(len(components), 1)).tolist()
