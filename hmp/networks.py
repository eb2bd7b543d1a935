"""Flax networks: one MLP per mixture component, a selector, and the critic.

Every MLP is Linear -> LayerNorm -> activation for the first layer (the reference's LayerNorm
torso keeps the input scale in check) and Linear -> activation after it. Output layers start
near zero, so every head starts at its configured initial distribution (sigma_ini, c_ini,
uniform bins) whatever the state.
"""
from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from hmp.config import AgentConfig
from hmp.heads import Head, make_head
from hmp.mixture import Mixture

_ACTIVATIONS = {"elu": nn.elu, "leaky_relu": nn.leaky_relu, "tanh": jnp.tanh, "relu": nn.relu}
_SMALL_INIT = nn.initializers.variance_scaling(1e-4, "fan_in", "truncated_normal")


class MLP(nn.Module):
    layers: Sequence[int]
    activation: str = "elu"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = _ACTIVATIONS[self.activation]
        for i, width in enumerate(self.layers):
            x = nn.Dense(width)(x)
            if i == 0:
                x = nn.LayerNorm()(x)
            x = act(x)
        return x


class Component(nn.Module):
    """Observation [..., O] -> raw head output [..., raw_size]."""

    layers: Sequence[int]
    activation: str
    raw_size: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return nn.Dense(self.raw_size, kernel_init=_SMALL_INIT)(MLP(self.layers, self.activation)(obs))


class Selector(nn.Module):
    """Observation [..., O] -> selector log-weights [..., M]; free logits when unconditional."""

    num_components: int
    conditional: bool
    layers: Sequence[int]
    activation: str

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        if self.conditional:
            logits = nn.Dense(self.num_components, kernel_init=_SMALL_INIT)(MLP(self.layers, self.activation)(obs))
        else:
            free = self.param("logits", nn.initializers.zeros, (self.num_components,))
            logits = jnp.broadcast_to(free, obs.shape[:-1] + (self.num_components,))
        return jax.nn.log_softmax(logits, axis=-1)


class Policy(nn.Module):
    """Observation [..., O] -> mixture parameters. Top-level parameter names are the optimiser
    labels: "selector" and "component_{i}"."""

    config: AgentConfig
    heads: tuple[Head, ...]

    @nn.compact
    def __call__(self, obs: jax.Array) -> dict:
        sel = self.config.selector
        log_weights = Selector(len(self.heads), sel.conditional, sel.layers, sel.activation, name="selector")(obs)
        components = tuple(
            head.params(Component(cfg.layers, cfg.activation, head.raw_size(), name=f"component_{i}")(obs))
            for i, (cfg, head) in enumerate(zip(self.config.components, self.heads)))
        return {"selector": log_weights, "components": components}


class Critic(nn.Module):
    """Q(s, a): observation [..., O] and action [..., D] (clipped to [-1, 1]) -> [...]."""

    layers: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, jnp.clip(action, -1.0, 1.0)], axis=-1)
        return nn.Dense(1)(MLP(self.layers, "elu")(x))[..., 0]


def build_mixture(config: AgentConfig, action_dim: int) -> Mixture:
    """Heads as configured, discrete ones scored by ``config.discrete_density``."""
    return Mixture(tuple(make_head(c.kind, action_dim, sigma_ini=c.sigma_ini, c_ini=c.c_ini, n_bins=c.n_bins,
                                   discrete_density=config.discrete_density) for c in config.components))


def build_networks(config: AgentConfig, action_dim: int) -> tuple[Mixture, Policy, Critic]:
    mixture = build_mixture(config, action_dim)
    return mixture, Policy(config, mixture.heads), Critic(config.critic.layers)
