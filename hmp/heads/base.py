"""The interface every low-level head implements, and helpers shared by the discrete heads.

Shape legend: ... any batch dims (states, samples), D action dims, K bins per dimension.

A head is a frozen dataclass holding hyperparameters only. Its *distribution parameters* are a
dict ``{group name: array}``; each group is one decoupled KL constraint in the M-step
(paper Eq. 8). Every head scores every action in R^D, because E-step samples, replayed actions
and Retrace ratios come from the whole mixture: discrete heads map an action into their support
(paper Eq. 9); a bounded continuous head gives density 0 (log -inf) outside [-1, 1]^D
(docs/ALGORITHM.md, "Actions, supports and densities").
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar, NamedTuple, Protocol

import jax
import jax.numpy as jnp

Params = dict[str, jax.Array]


class Constraint(NamedTuple):
    """How the M-step constrains one parameter group of a head: the names of the MPOConfig fields
    that hold its KL bound (per action dimension) and its multiplier's initial stored value."""

    epsilon: str
    init_multiplier: str = "init_multiplier"


# Radius of the ball around each bin value inside which an action takes that bin's mass (paper Eq. 9).
DELTA = 0.1
# How a discrete head scores an action (AgentConfig.discrete_density): "paper" is Eq. 9 as printed,
# the bin's mass; "ball" divides it by the ball's length 2 DELTA (a density per unit action, the
# normalisation this project used before; kept for the ablation).
DISCRETE_DENSITIES = ("paper", "ball")
# How a bounded continuous head (the Kumaraswamy) scores an action outside [-1, 1]^D
# (AgentConfig.bounded_support): "exact", density 0 there, as the density is; "clip", the density
# at the nearest point inside (every action clipped into the box first; kept for the ablation: it
# credits the head with an unbounded Gaussian's samples beyond the bounds, docs/ALGORITHM.md).
BOUNDED_SUPPORTS = ("exact", "clip")


class Head(Protocol):
    action_dim: int
    # The parameter groups, each one decoupled KL constraint of the M-step (Eq. 8), in order.
    groups: ClassVar[Mapping[str, Constraint]]

    def raw_size(self) -> int:
        """Width of the network output this head reads."""

    def params(self, raw: jax.Array) -> Params:
        """Network output [..., raw_size] -> distribution parameters (the groups)."""

    def sample(self, key: jax.Array, params: Params) -> jax.Array:
        """One action [..., D]: inside [-1, 1]^D, except the Gaussian's, which is unbounded."""

    def log_prob(self, params: Params, action: jax.Array) -> jax.Array:
        """Log-density (pseudo-density for discrete heads) of action [..., D] -> [...]; -inf where a
        bounded continuous head's density is 0 (outside its support)."""

    def mode(self, params: Params) -> jax.Array:
        """Deterministic action [..., D] that maximises the (pseudo-)density."""

    def median(self, params: Params) -> jax.Array:
        """Per-dimension median [..., D] of the executed action (a deterministic action that, unlike
        the mode, stays inside the range when a bounded density piles up at an end)."""

    def mean(self, params: Params) -> jax.Array:
        """Expected sampled action [..., D] (what the environment executes, on average)."""

    def kl(self, p: Params, q: Params, group: str | None = None) -> jax.Array:
        """KL(p || q) per action dimension -> [..., D] (every head factorises over dimensions).

        ``group``: the one parameter group in which q differs from p, as in the decoupled M-step's
        terms (q is p with that group online); a head may skip what then cancels, and must return
        the same values as for ``group=None``, where q may differ from p in every group."""


def scaled_softplus(raw: jax.Array, initial: float, minimum: float = 1e-4) -> jax.Array:
    """Positive value equal to ``initial`` (+ minimum) at raw = 0, as the reference's Gaussian scale."""
    return jax.nn.softplus(raw) * (initial / jnp.log(2.0)) + minimum


def bin_centres(n_bins: int) -> jax.Array:
    """[K] bin values spread evenly over [-1, 1] (n_bins = 2 gives bang-bang {-1, 1})."""
    return jnp.linspace(-1.0, 1.0, n_bins)


def nearest_bin(action: jax.Array, n_bins: int) -> jax.Array:
    """Index [..., D] of the bin centre closest to each action coordinate.

    Inside a ball of radius DELTA this is the ball's bin; outside every ball it maps the action to
    the nearest ball (paper Sec. 4.3). At 11 bins the balls touch, from 12 on they overlap; the
    nearest centre then decides, so every action belongs to exactly one bin and no mass is counted
    twice.
    """
    position = (jnp.clip(action, -1.0, 1.0) + 1.0) / 2.0 * (n_bins - 1)
    return jnp.clip(jnp.round(position), 0, n_bins - 1).astype(jnp.int32)


def inside_box(action: jax.Array, tolerance: float) -> jax.Array:
    """Whether action [..., D] lies in [-1 - tolerance, 1 + tolerance]^D -> bool [...]."""
    return jnp.all(jnp.abs(action) <= 1.0 + tolerance, axis=-1)


def check_support(support: str) -> None:
    if support not in BOUNDED_SUPPORTS:
        raise ValueError(f"unknown bounded_support {support!r}; choose from {', '.join(BOUNDED_SUPPORTS)}")


def check_density(density: str) -> None:
    if density not in DISCRETE_DENSITIES:
        raise ValueError(f"unknown discrete_density {density!r}; choose from {', '.join(DISCRETE_DENSITIES)}")


def pseudo_log_density(log_probs: jax.Array, action: jax.Array, density: str = "paper") -> jax.Array:
    """Eq. 9 per dimension, product over dimensions.

    log_probs [..., D, K] bin log-probabilities; action [..., D] -> [...]:
    sum_d log p_d(nearest bin), the bin masses as printed ("paper"), or with - log(2 DELTA) per
    dimension ("ball"). The "ball" values are 5x larger per dimension, which hands discrete heads
    most of the M-step responsibility for continuous heads' samples (docs/ALGORITHM.md).
    """
    n_bins = log_probs.shape[-1]
    index = nearest_bin(action, n_bins)  # [..., D]
    # Parameters broadcast over extra leading sample dims of the action (E-step samples [N, B, D]
    # against parameters [B, D, K]). A gather, not a one-hot product: the same values, and its
    # gradient is a scatter of [N, B, D] rather than a product of [N, B, D, K] (about 20x faster on
    # XLA:CPU at ANYmal's 12 dimensions).
    shape = jnp.broadcast_shapes(log_probs.shape[:-1], index.shape)  # [..., D]
    picked = jnp.take_along_axis(
        jnp.broadcast_to(log_probs, shape + (n_bins,)), jnp.broadcast_to(index, shape)[..., None], axis=-1
    )[..., 0]  # [..., D]
    if density == "ball":
        picked = picked - jnp.log(2.0 * DELTA)
    return jnp.sum(picked, axis=-1)


def sample_categorical(key: jax.Array, log_probs: jax.Array) -> jax.Array:
    """Index [...] drawn from log_probs [..., K], by inverting the CDF at one uniform per draw.

    The same law as jax.random.categorical, which draws K Gumbel variates per draw: with one
    uniform, the learner's E-step sampling (N x T x B draws per head, every update) costs less.
    """
    cdf = jnp.cumsum(jnp.exp(log_probs), axis=-1)  # [..., K]
    u = jax.random.uniform(key, log_probs.shape[:-1]) * cdf[..., -1]  # [...], in [0, total mass)
    return jnp.minimum(jnp.sum(cdf <= u[..., None], axis=-1), log_probs.shape[-1] - 1)


def sample_bins(key: jax.Array, log_probs: jax.Array) -> jax.Array:
    """Sample a bin per dimension from log_probs [..., D, K] and return its value [..., D]."""
    return bin_centres(log_probs.shape[-1])[sample_categorical(key, log_probs)]


def median_bins(log_probs: jax.Array) -> jax.Array:
    """Value [..., D] of the median bin per dimension: the first whose cumulative mass reaches 1/2."""
    cdf = jnp.cumsum(jnp.exp(log_probs), axis=-1)
    index = jnp.minimum(jnp.sum(cdf < 0.5, axis=-1), log_probs.shape[-1] - 1)
    return bin_centres(log_probs.shape[-1])[index]


def mean_bins(log_probs: jax.Array) -> jax.Array:
    """Expected bin value [..., D] under log_probs [..., D, K]."""
    return jnp.sum(jnp.exp(log_probs) * bin_centres(log_probs.shape[-1]), axis=-1)


def mode_bins(log_probs: jax.Array) -> jax.Array:
    """Value [..., D] of the most probable bin per dimension."""
    return bin_centres(log_probs.shape[-1])[jnp.argmax(log_probs, axis=-1)]


def categorical_kl(log_p: jax.Array, log_q: jax.Array) -> jax.Array:
    """Exact KL(p || q) over the last axis: [..., K] -> [...]."""
    return jnp.sum(jnp.exp(log_p) * (log_p - log_q), axis=-1)
