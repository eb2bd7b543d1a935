"""Flax networks: one MLP per mixture component, a selector, and the critic.

Every MLP is Linear -> LayerNorm -> activation for the first layer (the reference's LayerNorm
torso keeps the input scale in check) and Linear -> activation after it. Output layers start
near zero, so every head starts at its configured initial distribution (sigma_ini, c_ini,
uniform bins) whatever the state.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from hmp.activations import ACTIVATIONS
from hmp.config import AgentConfig
from hmp.heads import Head, make_head
from hmp.mixture import Mixture

_SMALL_INIT = nn.initializers.variance_scaling(1e-4, "fan_in", "truncated_normal")


class JoinedDense(nn.Module):
    """nn.Dense on the concatenation of its inputs, with the same parameters, without building it:
    inputs [..., I_k] -> sum_k x_k @ kernel[rows of k] + bias, [..., width]. Leading dims broadcast,
    so an input with fewer of them (an observation [T, B, O] beside actions [N, T, B, D]) is
    multiplied once, not once per sample.

    ``split=True`` (two inputs) returns the parts instead of their sum: (x_0 @ kernel_0 + bias,
    kernel_1), for a LayerNorm that takes its statistics from them and x_1 (``SumLayerNorm``)."""

    width: int

    @nn.compact
    def __call__(self, *inputs: jax.Array, split: bool = False):
        sizes = [x.shape[-1] for x in inputs]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (sum(sizes), self.width))
        bias = self.param("bias", nn.initializers.zeros, (self.width,))
        if split:
            (x0, _), (s0, s1) = inputs, sizes
            return x0 @ kernel[:s0] + bias, kernel[s0 : s0 + s1]
        starts = [sum(sizes[:k]) for k in range(len(sizes))]
        return sum(x @ kernel[start : start + size] for x, start, size in zip(inputs, starts, sizes)) + bias


class SumLayerNorm(nn.Module):
    """nn.LayerNorm (the same parameters, epsilon 1e-6) of h = u + a @ W, from its parts: u [..., F]
    with fewer leading dims than a [S, ..., D], W [D, F].

    With u and the rows of W centred over the F features (u', W'), h - mean(h) = u' + a @ W' and
    var(h) = (|u'|^2 + 2 a . (W' u') + a^T (W' W'^T) a) / F: per sample O(D^2) work instead of two
    reductions over F, and one elementwise pass for the output. For the critic's pass over the
    E-step samples (N*T*B rows of width F, D small), where the LayerNorm's reductions cost about
    half the pass's largest matmul on XLA:CPU (docs/BENCHMARKS.md)."""

    epsilon: float = 1e-6

    @nn.compact
    def __call__(self, u: jax.Array, a: jax.Array, kernel: jax.Array) -> jax.Array:
        width = u.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (width,))
        bias = self.param("bias", nn.initializers.zeros, (width,))
        u = u - u.mean(axis=-1, keepdims=True)  # [..., F]
        kernel = kernel - kernel.mean(axis=-1, keepdims=True)  # [D, F]
        # Each statistic kept as [S, ..., 1]: the same sums with the axis dropped and re-added were
        # miscompiled by XLA:CPU's YNN fusions (jax 0.10; tests/test_networks.py checks the result).
        cross = jnp.sum(a * (u @ kernel.T), axis=-1, keepdims=True)  # a . (W' u')
        quad = jnp.sum(a * (a @ (kernel @ kernel.T)), axis=-1, keepdims=True)  # a^T W' W'^T a
        var = jnp.maximum((jnp.sum(u * u, axis=-1, keepdims=True) + 2.0 * cross + quad) / width, 0.0)
        v = a * kernel[0] if a.shape[-1] == 1 else a @ kernel  # one action dim: a product, not a matmul
        return (u + v) * jax.lax.rsqrt(var + self.epsilon) * scale + bias


class MLP(nn.Module):
    """inputs [..., I_k] (joined as by concatenation) -> [..., layers[-1]]."""

    layers: Sequence[int]
    activation: str = "elu"

    @nn.compact
    def __call__(self, *inputs: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        # Named as nn.Dense's and nn.LayerNorm's would be, so parameter trees (and checkpoints) keep
        # their layout.
        first = JoinedDense(self.layers[0], name="Dense_0")
        if len(inputs) == 2 and inputs[0].ndim < inputs[1].ndim:  # [T, B, O] beside [S, T, B, D]
            u, action_kernel = first(*inputs, split=True)
            x = act(SumLayerNorm(name="LayerNorm_0")(u, inputs[1], action_kernel))
        else:
            x = act(nn.LayerNorm(name="LayerNorm_0")(first(*inputs)))
        for i, width in enumerate(self.layers[1:], start=1):
            x = act(nn.Dense(width, name=f"Dense_{i}")(x))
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
            for i, (cfg, head) in enumerate(zip(self.config.components, self.heads))
        )
        return {"selector": log_weights, "components": components}


class Critic(nn.Module):
    """Q(s, a): observation [..., O] and action [..., D] (clipped to [-1, 1]) -> [...].

    The leading dims broadcast: observations [T, B, O] with actions [N, T, B, D] give [N, T, B],
    the observation's share of the first layer computed once per state."""

    layers: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        return nn.Dense(1)(MLP(self.layers, "elu")(obs, jnp.clip(action, -1.0, 1.0)))[..., 0]


def build_mixture(config: AgentConfig, action_dim: int) -> Mixture:
    """Heads as configured, discrete ones scored by ``config.discrete_density``, bounded continuous
    ones by ``config.bounded_support``."""
    return Mixture(
        tuple(
            make_head(
                c.kind,
                action_dim,
                sigma_ini=c.sigma_ini,
                c_ini=c.c_ini,
                n_bins=c.n_bins,
                discrete_density=config.discrete_density,
                bounded_support=config.bounded_support,
            )
            for c in config.components
        )
    )


def build_networks(config: AgentConfig, action_dim: int) -> tuple[Mixture, Policy, Critic]:
    mixture = build_mixture(config, action_dim)
    return mixture, Policy(config, mixture.heads), Critic(config.critic.layers)
