"""Kumaraswamy head: a Beta-like density on [0, 1], mapped affinely onto [-1, 1].

f(x; a, b) = a b x^(a-1) (1 - x^a)^(b-1), x = (action + 1) / 2. Sampling is an exact inverse-CDF
transform, which makes the KL easy to estimate well: KL(p || q) = int_0^1 log p(x_u) - log q(x_u) du
with x_u = F_p^{-1}(u), computed per dimension by Gauss-Legendre quadrature in u (deterministic
and differentiable; evaluated in log space so that small shapes stay exact; tested against a
large Monte-Carlo estimate).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from hmp.heads.base import Constraint, Params, check_support, inside_box, scaled_softplus

# Actions within _EPS of an end of the range move inside the open interval before scoring: the
# density is 0 or infinite at the ends of [0, 1] when a shape parameter differs from 1, and
# bang-bang heads produce exactly +-1. Actions further outside are outside the support (density 0)
# under the default support "exact"; "clip" moves every action inside (the former behaviour).
_EPS = 1e-6
_NODES, _WEIGHTS = np.polynomial.legendre.leggauss(64)
_U_NODES = jnp.asarray((_NODES + 1.0) / 2.0, jnp.float32)  # [Q] quadrature points in (0, 1)
_U_WEIGHTS = jnp.asarray(_WEIGHTS / 2.0, jnp.float32)  # [Q], sum to 1
# The rule's value of E[log(1 - u)] = int_0^1 log(1 - u) du (exactly -1; the rule gives -0.99985, the
# singularity at u = 1 being what it integrates least well): the KL of a change in b alone is this
# rule's value in closed form (``KumaraswamyHead.kl``).
_LOG_ONE_MINUS_U = float(np.log1p(-(_NODES + 1.0) / 2.0) @ (_WEIGHTS / 2.0))


def _log_density_unit(a: jax.Array, b: jax.Array, x: jax.Array) -> jax.Array:
    """Elementwise log f(x; a, b) for x in (0, 1)."""
    x = jnp.clip(x, _EPS, 1.0 - _EPS)
    log_x = jnp.log(x)
    log_one_minus_xa = jnp.log(-jnp.expm1(a * log_x))
    return jnp.log(a) + jnp.log(b) + (a - 1.0) * log_x + (b - 1.0) * log_one_minus_xa


def _log1mexp(z: jax.Array) -> jax.Array:
    """log(1 - exp(z)) for z < 0, stable at both ends (double where keeps gradients finite)."""
    near_zero = z > -0.6931
    return jnp.where(
        near_zero,
        jnp.log(-jnp.expm1(jnp.where(near_zero, z, -1.0))),
        jnp.log1p(-jnp.exp(jnp.where(near_zero, -1.0, z))),
    )


def _inverse_cdf(a: jax.Array, b: jax.Array, u: jax.Array) -> jax.Array:
    """x = (1 - (1 - u)^(1/b))^(1/a), in a numerically stable form."""
    one_minus_t = -jnp.expm1(jnp.log1p(-u) / b)
    return jnp.clip(jnp.exp(jnp.log(one_minus_t) / a), _EPS, 1.0 - _EPS)


@dataclasses.dataclass(frozen=True)
class KumaraswamyHead:
    """Both shape parameters start at c_ini (c_ini = 1 is the uniform distribution)."""

    action_dim: int
    c_ini: float = 1.0
    bounded_support: str = "exact"  # base.BOUNDED_SUPPORTS
    groups: ClassVar[dict[str, Constraint]] = {"a": Constraint("epsilon_shape"), "b": Constraint("epsilon_shape")}

    def __post_init__(self):
        if not self.c_ini > 0:
            raise ValueError(f"kumaraswamy c_ini must be > 0, got {self.c_ini}")
        check_support(self.bounded_support)

    def raw_size(self) -> int:
        return 2 * self.action_dim

    def params(self, raw: jax.Array) -> Params:
        raw_a, raw_b = jnp.split(raw, 2, axis=-1)
        return {"a": scaled_softplus(raw_a, self.c_ini, 1e-2), "b": scaled_softplus(raw_b, self.c_ini, 1e-2)}

    def sample(self, key: jax.Array, params: Params) -> jax.Array:
        u = jax.random.uniform(key, params["a"].shape, minval=_EPS, maxval=1.0 - _EPS)
        return 2.0 * _inverse_cdf(params["a"], params["b"], u) - 1.0

    def log_prob(self, params: Params, action: jax.Array) -> jax.Array:
        """log f on [-1, 1]^D; -inf for an action outside the box by more than _EPS in any dimension
        (support "exact"). The -inf is a constant branch of a where: no NaN reaches a gradient, and a
        mixture's logsumexp gives the component zero weight for that action."""
        x = (action + 1.0) / 2.0
        log_density = jnp.sum(_log_density_unit(params["a"], params["b"], x) - jnp.log(2.0), axis=-1)
        if self.bounded_support == "clip":
            return log_density
        return jnp.where(inside_box(action, _EPS), log_density, -jnp.inf)

    def mode(self, params: Params) -> jax.Array:
        # The interior mode exists for a > 1 and b > 1; otherwise the density peaks at an end.
        a, b = params["a"], params["b"]
        interior = (a > 1.0) & (b > 1.0)
        safe = jnp.where(interior, (a - 1.0) / jnp.where(interior, a * b - 1.0, 1.0), 0.5**a)
        candidates = jnp.stack([safe ** (1.0 / a), jnp.full_like(a, _EPS), jnp.full_like(a, 1 - _EPS)])
        best = jnp.argmax(_log_density_unit(a, b, candidates), axis=0)  # [..., D]
        x = jnp.take_along_axis(candidates, best[None], axis=0)[0]
        return 2.0 * x - 1.0

    def median(self, params: Params) -> jax.Array:
        """F(x) = 1 - (1 - x^a)^b = 1/2 at x = (1 - 2^(-1/b))^(1/a), mapped onto [-1, 1]."""
        return 2.0 * _inverse_cdf(params["a"], params["b"], jnp.full_like(params["a"], 0.5)) - 1.0

    def mean(self, params: Params) -> jax.Array:
        # E[x] = b B(1 + 1/a, b), mapped onto [-1, 1].
        a, b = params["a"], params["b"]
        log_beta = (
            jax.scipy.special.gammaln(1.0 + 1.0 / a)
            + jax.scipy.special.gammaln(b)
            - jax.scipy.special.gammaln(1.0 + 1.0 / a + b)
        )
        return 2.0 * b * jnp.exp(log_beta) - 1.0

    def kl(self, p: Params, q: Params, group: str | None = None) -> jax.Array:
        # With u the quadrature nodes, x_u = F_p^{-1}(u) and y = log(1 - x_u^a_p) = log(1 - u) / b_p:
        # log p(x_u) - log q(x_u) = log(a_p b_p / (a_q b_q)) + (a_p - a_q) log x_u + (b_p - 1) y
        #                           - (b_q - 1) log(1 - x_u^a_q).
        if group == "b":  # a_q = a_p, so log(1 - x^a_q) = y, and the rule's sum of y is closed form:
            # log(b_p / b_q) + (b_p - b_q) E[y] = (t - log1p(t)) - t (1 + E[log(1 - u)]), t = b_q / b_p - 1,
            # written so that a small change in b keeps its precision (no difference of two logs).
            t = (q["b"] - p["b"]) / p["b"]
            return (t - jnp.log1p(t)) - t * (1.0 + _LOG_ONE_MINUS_U)  # [..., D]
        # In log space from u, without clipping, so that small shapes (mass piled at an end) stay
        # exact: log x = log(1 - e^y) / a_p.
        a_p, b_p = p["a"][..., None], p["b"][..., None]  # [..., D, 1]
        a_q, b_q = q["a"][..., None], q["b"][..., None]
        y = jnp.log1p(-_U_NODES) / b_p  # [..., D, Q]
        log_x = _log1mexp(y) / a_p
        # log(1 - x^a_q); where e^y underflows, 1 - x^a_q = 1 - (1 - e^y)^(a_q/a_p) ~ (a_q/a_p) e^y.
        deep = y < -20.0
        log_one_minus_xq = jnp.where(deep, jnp.log(a_q / a_p) + y, _log1mexp(jnp.where(deep, -1.0, a_q * log_x)))
        if group == "a":  # b_q = b_p: the log b terms cancel
            gap = jnp.log(a_p / a_q) + (a_p - a_q) * log_x + (b_p - 1.0) * (y - log_one_minus_xq)
            return gap @ _U_WEIGHTS  # [..., D]
        log_p = jnp.log(a_p) + jnp.log(b_p) + (a_p - 1.0) * log_x + (b_p - 1.0) * y
        log_q = jnp.log(a_q) + jnp.log(b_q) + (a_q - 1.0) * log_x + (b_q - 1.0) * log_one_minus_xq
        return (log_p - log_q) @ _U_WEIGHTS  # [..., D]
