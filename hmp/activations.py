"""The activation functions an MLP can use, by the name a config gives (``HeadConfig.activation``,
``SelectorConfig.activation``): the one list that hmp/config.py validates against and
hmp/networks.py builds from."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp


def elu(x: jax.Array) -> jax.Array:
    """ELU written with exp(x) - 1 where jax.nn.elu uses expm1: equal to it within 1e-7, and about half
    the cost on XLA:CPU, where the critic's [N*T*B, width] activations are a large part of an update."""
    return jnp.where(x > 0, x, jnp.exp(jnp.minimum(x, 0.0)) - 1.0)


# In this order: hmp/random_mixture.py draws an index into it.
ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "elu": elu,
    "leaky_relu": jax.nn.leaky_relu,
    "tanh": jnp.tanh,
    "relu": jax.nn.relu,
}
