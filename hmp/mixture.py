"""The mixture pi(a|s) = sum_i piH(i|s) piL(a|s, i) over diverse heads (paper Eq. 1).

Shape legend: ... batch dims, M components, D action dims.
Mixture parameters are a pytree ``{"selector": log-weights [..., M], "components": (params_i, ...)}``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from hmp.heads import Head
from hmp.heads.base import Constraint, sample_categorical

MixtureParams = dict


@dataclasses.dataclass(frozen=True)
class Mixture:
    heads: tuple[Head, ...]

    @property
    def num_components(self) -> int:
        return len(self.heads)

    def component_log_probs(self, params: MixtureParams, action: jax.Array) -> jax.Array:
        """log piL(a|s, i) for every component: action [..., D] -> [..., M]."""
        return jnp.stack([head.log_prob(p, action) for head, p in zip(self.heads, params["components"])], -1)

    def log_prob(self, params: MixtureParams, action: jax.Array) -> jax.Array:
        """log sum_i piH(i|s) piL(a|s, i), by log-sum-exp: [..., D] -> [...]."""
        return jax.nn.logsumexp(params["selector"] + self.component_log_probs(params, action), axis=-1)

    def sample(self, key: jax.Array, params: MixtureParams) -> tuple[jax.Array, jax.Array]:
        """Draw component i ~ piH, then a ~ piL(.|s, i). Returns action [..., D] and i [...]."""
        key_select, *keys = jax.random.split(key, self.num_components + 1)
        component = sample_categorical(key_select, params["selector"])  # [...]
        actions = jnp.stack(
            [head.sample(k, p) for head, k, p in zip(self.heads, keys, params["components"])], axis=-2
        )  # [..., M, D]
        action = jnp.take_along_axis(actions, component[..., None, None], axis=-2)[..., 0, :]
        return action, component

    def mode(self, params: MixtureParams) -> tuple[jax.Array, jax.Array]:
        """The mode of the most probable component (``eval_action=mode``; the critic's pick, the
        default, chooses among the components' modes instead), a member of the policy class (one
        component acts at a time, the paper's Figure 2 view).

        Returns action [..., D] and the component index [...].
        """
        return self._of_most_probable(params, lambda head, p: head.mode(p))

    def median(self, params: MixtureParams) -> tuple[jax.Array, jax.Array]:
        """The per-dimension median of the most probable component (``eval_action=median``): as
        ``mode``, except that a Kumaraswamy whose shape falls below 1 acts inside the range rather
        than at its end. Returns action [..., D] and the component index [...]."""
        return self._of_most_probable(params, lambda head, p: head.median(p))

    def _of_most_probable(self, params: MixtureParams, action_of) -> tuple[jax.Array, jax.Array]:
        """``action_of(head, head params)`` [..., D] of the most probable component, and its index."""
        component = jnp.argmax(params["selector"], axis=-1)
        actions = jnp.stack([action_of(head, p) for head, p in zip(self.heads, params["components"])], axis=-2)
        return jnp.take_along_axis(actions, component[..., None, None], axis=-2)[..., 0, :], component

    def mean(self, params: MixtureParams) -> jax.Array:
        """The mixture's expected action sum_i piH(i|s) E_i[a]: [..., D].

        Not a member of the policy class: it blends components and bins (a bang-bang head becomes a
        continuous controller). Evaluation uses it with ``eval_action=mean``; DDPG differentiates
        the critic through it.
        """
        means = jnp.stack([head.mean(p) for head, p in zip(self.heads, params["components"])], axis=-2)  # [..., M, D]
        return jnp.sum(jnp.exp(params["selector"])[..., None] * means, axis=-2)

    @staticmethod
    def group_key(component: int, group: str) -> str:
        """The name of component ``component``'s parameter group ``group``: "c{i}.{group}"."""
        return f"c{component}.{group}"

    def group_names(self) -> list[str]:
        """Names of the decoupled parameter groups: "selector", then "c{i}.{group}"."""
        return ["selector"] + list(self.constraints())

    def constraints(self) -> dict[str, Constraint]:
        """Every component group's key "c{i}.{group}" and the constraint its head declares for it."""
        return {self.group_key(i, g): c for i, head in enumerate(self.heads) for g, c in head.groups.items()}

    def sample_each(self, key: jax.Array, params: MixtureParams, n: int) -> jax.Array:
        """n actions from every component's own head: [M, n, ..., D] (component credit's E-step)."""
        keys = jax.random.split(key, self.num_components)
        return jnp.stack(
            [
                jax.vmap(lambda k, head=head, p=p: head.sample(k, p))(jax.random.split(k, n))
                for head, k, p in zip(self.heads, keys, params["components"])
            ]
        )
