"""Deterministic head (the DDPG actor): a bounded action mu(s) with fixed Gaussian exploration noise."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp

from hmp.heads.base import Constraint, Params

_LOG_SQRT_2PI = 0.5 * jnp.log(2.0 * jnp.pi)


@dataclasses.dataclass(frozen=True)
class DeterministicHead:
    """mu(s) = tanh(raw) in [-1, 1]^D; acting adds N(0, sigma_ini^2) noise and clips to [-1, 1].

    The noise scale is a fixed hyperparameter, not learned: the head's only parameter group is the
    mean. ``log_prob`` is the density of that noisy behaviour (the Gaussian density at the bound for
    a clipped sample; the baseline keeps TD3's clipped noise), which Retrace needs for its ratios;
    ``mean`` and ``mode`` are mu(s), the action DDPG evaluates and differentiates the critic through.
    """

    action_dim: int
    sigma_ini: float = 0.2
    groups: ClassVar[dict[str, Constraint]] = {"mean": Constraint("epsilon_mean")}

    def __post_init__(self):
        if not self.sigma_ini > 0:
            raise ValueError(f"deterministic sigma_ini (exploration noise) must be > 0, got {self.sigma_ini}")

    def raw_size(self) -> int:
        return self.action_dim

    def params(self, raw: jax.Array) -> Params:
        return {"mean": jnp.tanh(raw)}

    def sample(self, key: jax.Array, params: Params) -> jax.Array:
        noise = jax.random.normal(key, params["mean"].shape)
        return jnp.clip(params["mean"] + self.sigma_ini * noise, -1.0, 1.0)

    def log_prob(self, params: Params, action: jax.Array) -> jax.Array:
        z = (action - params["mean"]) / self.sigma_ini
        return jnp.sum(-0.5 * z**2 - jnp.log(self.sigma_ini) - _LOG_SQRT_2PI, axis=-1)

    def mode(self, params: Params) -> jax.Array:
        return params["mean"]

    def median(self, params: Params) -> jax.Array:
        return params["mean"]

    def mean(self, params: Params) -> jax.Array:
        return params["mean"]

    def kl(self, p: Params, q: Params, group: str | None = None) -> jax.Array:
        """KL between the two noisy behaviours: equal scales, so only the means count."""
        return 0.5 * ((p["mean"] - q["mean"]) / self.sigma_ini) ** 2
