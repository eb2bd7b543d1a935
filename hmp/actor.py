"""Acting: the target policy picks actions and records the behaviour log-density for Retrace."""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from hmp.config import BEHAVIOURS, EVAL_ACTIONS  # Actor.make_act and Actor.make_policy say what each does
from hmp.mixture import Mixture


def acting_params(rule: str, policy, critic):
    """What a policy of ``Actor.make_policy(rule)`` takes as its params: the policy's parameters,
    with the critic's beside them, ``(policy, critic)``, for the rule "critic". The same for
    ``Actor.make_act`` under a behaviour (hmp.config.BEHAVIOURS: "critic" takes both)."""
    return (policy, critic) if rule == "critic" else policy


@dataclasses.dataclass(frozen=True)
class Actor:
    mixture: Mixture
    policy_net: nn.Module
    critic_net: nn.Module | None = None  # for the rule "critic"

    def make_act(self, behaviour: str):
        """Jitted ``(params, obs [O], key) -> (action [D], behaviour log-density, component)``: a
        training step's action and the log-density of the policy that drew it, for Retrace.

        ``behaviour`` (hmp.config.BEHAVIOURS): "selector", component i ~ piH(i|s), then a ~
        piL(.|s, i), whose density is the mixture's; "critic", the component whose mode the critic
        values highest, i = argmax_i Q(s, mode_i(s)), then a ~ piL(.|s, i): the choice of i is a
        function of s, so the behaviour density is that component's own, piL(a|s, i). Its params
        are ``(policy, critic)`` (``acting_params``).
        """
        if behaviour not in BEHAVIOURS:
            raise ValueError(f"unknown behaviour {behaviour!r}; choose from {', '.join(BEHAVIOURS)}")
        if behaviour == "critic" and self.critic_net is None:
            raise ValueError("the behaviour critic chooses the component by the critic: it needs the critic")

        def by_selector(params, obs, key):
            dist = self.policy_net.apply(params, obs)
            action, component = self.mixture.sample(key, dist)
            return action, self.mixture.log_prob(dist, action), component

        def by_critic(params, obs, key):
            policy, critic = params
            dist = self.policy_net.apply(policy, obs)
            component = self._critics_pick(critic, obs, dist)[1]
            keys = jax.random.split(key, self.mixture.num_components)
            samples = jnp.stack([h.sample(k, p) for h, k, p in zip(self.mixture.heads, keys, dist["components"])])
            action = samples[component]  # [D] of the [M, D] samples
            return action, self.mixture.component_log_probs(dist, action)[component], component

        def one_component(params, obs, key):
            # The critic's pick is the one component: act as the selector does, the same actions
            # from the same keys, so a one-component run is the same under either behaviour.
            return by_selector(params[0], obs, key)

        if behaviour == "selector":
            return jax.jit(by_selector)
        return jax.jit(by_critic if self.mixture.num_components > 1 else one_component)

    def _critics_pick(self, critic, obs, dist):
        """The modes of every component [M, ..., D] and the index [...] of the one whose mode the
        critic values highest, argmax_i Q(s, mode_i(s))."""
        modes = jnp.stack([head.mode(p) for head, p in zip(self.mixture.heads, dist["components"])])  # [M, ..., D]
        return modes, jnp.argmax(self.critic_net.apply(critic, obs, modes), axis=0)  # Q [M, ...] -> [...]

    def make_policy(self, rule: str, component: int | None = None):
        """Jitted ``(params, obs [O], key, t) -> (action [D], component)``: how an evaluation acts.

        "mode": the mode of the most probable component, which is the component returned (one
        component acts at a time, the paper's Figure 2 view). "mean": the mixture's
        expected action sum_i piH(i|s) E_i[a], with the most probable component. "median": the
        per-dimension median of the most probable component (inside the range where a bounded
        head's mode sits at an end). "sample": a
        component drawn from the selector, then an action from it, with the key folded with the
        evaluation step t. "critic": the mode of the component whose mode the critic values
        highest, argmax_i Q(s, mode_i(s)), which is the component returned; its params are
        ``(policy, critic)`` (``acting_params``). Like "mode" it is a member of the policy class;
        it is RunConfig's default.

        ``component``: component i acts on every step by the same rule applied to its head alone
        (its mode, median, mean or a sample), whatever the selector says: what that component
        learned inside the mixture.
        """
        if rule not in EVAL_ACTIONS + ("sample",):
            raise ValueError(f"unknown evaluation action {rule!r}; choose from {', '.join(EVAL_ACTIONS)}, sample")
        M = self.mixture.num_components
        if component is not None and not 0 <= component < M:
            raise ValueError(f"component must be in [0, {M - 1}] for this {M}-component mixture, got {component}")
        if rule == "critic" and (component is not None or self.critic_net is None):
            raise ValueError(
                "the rule critic chooses the component by the critic: it needs the critic, and no component"
            )

        def alone(params, obs, key, t):
            head = self.mixture.heads[component]
            dist = self.policy_net.apply(params, obs)["components"][component]
            if rule == "sample":
                return head.sample(jax.random.fold_in(key, t), dist), jnp.int32(component)
            return getattr(head, rule)(dist), jnp.int32(component)

        if component is not None:
            return jax.jit(alone)

        def by_critic(params, obs, key, t):
            policy, critic = params
            modes, best = self._critics_pick(critic, obs, self.policy_net.apply(policy, obs))
            return jnp.take_along_axis(modes, best[None, ..., None], axis=0)[0], best

        if rule == "critic":
            return jax.jit(by_critic)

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
