"""Diagonal Gaussian head (the MPO policy), sigma_ini sets the initial scale."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp

from hmp.heads.base import Constraint, Params, scaled_softplus

_LOG_SQRT_2PI = 0.5 * jnp.log(2.0 * jnp.pi)


@dataclasses.dataclass(frozen=True)
class GaussianHead:
    """N(mean, scale^2) per action dimension, run as the reference MPO runs it.

    Samples are left unbounded: replay stores them as sampled and every density scores that value,
    at acting and at learning time alike; only the environment and the critic clip them to
    [-1, 1]. MPO's action penalisation (on by default) keeps the means inside the bounds.
    """

    action_dim: int
    sigma_ini: float = 1.0
    groups: ClassVar[dict[str, Constraint]] = {
        "mean": Constraint("epsilon_mean"),
        "scale": Constraint("epsilon_scale", "init_scale_multiplier"),
    }

    def __post_init__(self):
        if not self.sigma_ini > 0:
            raise ValueError(f"gaussian sigma_ini must be > 0, got {self.sigma_ini}")

    def raw_size(self) -> int:
        return 2 * self.action_dim

    def params(self, raw: jax.Array) -> Params:
        mean, raw_scale = jnp.split(raw, 2, axis=-1)
        return {"mean": mean, "scale": scaled_softplus(raw_scale, self.sigma_ini, 1e-6)}

    def sample(self, key: jax.Array, params: Params) -> jax.Array:
        noise = jax.random.normal(key, params["mean"].shape)
        return params["mean"] + params["scale"] * noise

    def log_prob(self, params: Params, action: jax.Array) -> jax.Array:
        z = (action - params["mean"]) / params["scale"]
        return jnp.sum(-0.5 * z**2 - jnp.log(params["scale"]) - _LOG_SQRT_2PI, axis=-1)

    def mode(self, params: Params) -> jax.Array:
        return jnp.clip(params["mean"], -1.0, 1.0)

    def median(self, params: Params) -> jax.Array:
        """The executed action clip(a) has median clip(mean): the mode."""
        return self.mode(params)

    def mean(self, params: Params) -> jax.Array:
        """E[clip(a, -1, 1)] in closed form: the action the environment executes, on average."""
        mean, scale = params["mean"], params["scale"]
        lo, hi = (-1.0 - mean) / scale, (1.0 - mean) / scale
        cdf_lo, cdf_hi = jax.scipy.stats.norm.cdf(lo), jax.scipy.stats.norm.cdf(hi)
        inside = mean * (cdf_hi - cdf_lo) + scale * (jax.scipy.stats.norm.pdf(lo) - jax.scipy.stats.norm.pdf(hi))
        return inside - cdf_lo + (1.0 - cdf_hi)

    def kl(self, p: Params, q: Params, group: str | None = None) -> jax.Array:
        if group == "mean":  # equal scales: only the means' gap counts
            return 0.5 * ((p["mean"] - q["mean"]) / p["scale"]) ** 2
        var_ratio = (p["scale"] / q["scale"]) ** 2
        if group == "scale":  # equal means
            return 0.5 * (var_ratio - 1.0 - jnp.log(var_ratio))
        mean_term = ((p["mean"] - q["mean"]) / q["scale"]) ** 2
        return 0.5 * (var_ratio + mean_term - 1.0 - jnp.log(var_ratio))  # [..., D]
