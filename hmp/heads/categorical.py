"""Categorical head: independent bins per action dimension (n_bins = 2 is bang-bang)."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax

from hmp.heads.base import (
    Constraint,
    Params,
    categorical_kl,
    check_density,
    mean_bins,
    median_bins,
    mode_bins,
    pseudo_log_density,
    sample_bins,
)


@dataclasses.dataclass(frozen=True)
class CategoricalHead:
    """Logits [..., D, K] over K bin values evenly spread on [-1, 1]; scored by Eq. 9 (``discrete_density``)."""

    action_dim: int
    n_bins: int = 5
    discrete_density: str = "paper"  # base.DISCRETE_DENSITIES
    groups: ClassVar[dict[str, Constraint]] = {"logits": Constraint("epsilon_logits")}

    def __post_init__(self):
        if not (isinstance(self.n_bins, int) and self.n_bins >= 2):
            raise ValueError(f"categorical n_bins must be an integer >= 2, got {self.n_bins}")
        check_density(self.discrete_density)

    def raw_size(self) -> int:
        return self.action_dim * self.n_bins

    def params(self, raw: jax.Array) -> Params:
        logits = raw.reshape(raw.shape[:-1] + (self.action_dim, self.n_bins))
        return {"logits": jax.nn.log_softmax(logits, axis=-1)}

    def sample(self, key: jax.Array, params: Params) -> jax.Array:
        return sample_bins(key, params["logits"])

    def log_prob(self, params: Params, action: jax.Array) -> jax.Array:
        return pseudo_log_density(jax.nn.log_softmax(params["logits"], axis=-1), action, self.discrete_density)

    def mode(self, params: Params) -> jax.Array:
        return mode_bins(params["logits"])

    def median(self, params: Params) -> jax.Array:
        return median_bins(jax.nn.log_softmax(params["logits"], axis=-1))

    def mean(self, params: Params) -> jax.Array:
        return mean_bins(jax.nn.log_softmax(params["logits"], axis=-1))

    def kl(self, p: Params, q: Params, group: str | None = None) -> jax.Array:
        log_p = jax.nn.log_softmax(p["logits"], axis=-1)
        log_q = jax.nn.log_softmax(q["logits"], axis=-1)
        return categorical_kl(log_p, log_q)
