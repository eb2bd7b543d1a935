"""Discrete Gaussian head: a categorical over bins whose probabilities come from a Gaussian."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp

from hmp.heads.base import (
    Constraint,
    Params,
    bin_centres,
    categorical_kl,
    check_density,
    mean_bins,
    median_bins,
    mode_bins,
    pseudo_log_density,
    sample_bins,
    scaled_softplus,
)


@dataclasses.dataclass(frozen=True)
class DiscreteGaussianHead:
    """p(bin k) proportional to N(centre_k; mean, scale^2) per dimension; scored by Eq. 9.

    The KL per group is the exact categorical KL over the bins.
    """

    action_dim: int
    n_bins: int = 5
    sigma_ini: float = 1.0
    discrete_density: str = "paper"  # base.DISCRETE_DENSITIES
    # Five coarse bins need a looser scale bound than the Gaussian's to sharpen at all.
    groups: ClassVar[dict[str, Constraint]] = {
        "mean": Constraint("epsilon_mean"),
        "scale": Constraint("epsilon_discrete_scale", "init_scale_multiplier"),
    }

    def __post_init__(self):
        if not (isinstance(self.n_bins, int) and self.n_bins >= 2):
            raise ValueError(f"discrete_gaussian n_bins must be an integer >= 2, got {self.n_bins}")
        if not self.sigma_ini > 0:
            raise ValueError(f"discrete_gaussian sigma_ini must be > 0, got {self.sigma_ini}")
        check_density(self.discrete_density)

    def raw_size(self) -> int:
        return 2 * self.action_dim

    def params(self, raw: jax.Array) -> Params:
        mean, raw_scale = jnp.split(raw, 2, axis=-1)
        return {"mean": mean, "scale": scaled_softplus(raw_scale, self.sigma_ini, 1e-3)}

    def bin_log_probs(self, params: Params) -> jax.Array:
        """[..., D, K] normalised log-probabilities of the bins."""
        z = (bin_centres(self.n_bins) - params["mean"][..., None]) / params["scale"][..., None]
        return jax.nn.log_softmax(-0.5 * z**2, axis=-1)

    def sample(self, key: jax.Array, params: Params) -> jax.Array:
        return sample_bins(key, self.bin_log_probs(params))

    def log_prob(self, params: Params, action: jax.Array) -> jax.Array:
        return pseudo_log_density(self.bin_log_probs(params), action, self.discrete_density)

    def mode(self, params: Params) -> jax.Array:
        return mode_bins(self.bin_log_probs(params))

    def median(self, params: Params) -> jax.Array:
        return median_bins(self.bin_log_probs(params))

    def mean(self, params: Params) -> jax.Array:
        return mean_bins(self.bin_log_probs(params))

    def kl(self, p: Params, q: Params, group: str | None = None) -> jax.Array:
        return categorical_kl(self.bin_log_probs(p), self.bin_log_probs(q))
