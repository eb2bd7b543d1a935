"""Low-level heads of the mixture, one family per module, all behind ``hmp.heads.base.Head``.

``HEADS`` is the kind registry: a kind's name (``HeadConfig.kind``, ``--mixture KIND:...``) and
its head class. A head class is a frozen dataclass whose first field is ``action_dim``; its other
fields are hyperparameters taken by name from the head's config (HeadConfig's fields, and the
agent-wide ``discrete_density`` and ``bounded_support``). A new kind is one module defining such a
class (its groups, with the constraint each uses, are its own) and ``register_head``.
"""

from __future__ import annotations

import dataclasses

from hmp.heads.base import BOUNDED_SUPPORTS, DELTA, DISCRETE_DENSITIES, Constraint, Head
from hmp.heads.categorical import CategoricalHead
from hmp.heads.deterministic import DeterministicHead
from hmp.heads.discrete_gaussian import DiscreteGaussianHead
from hmp.heads.gaussian import GaussianHead
from hmp.heads.kumaraswamy import KumaraswamyHead

HEADS: dict[str, type] = {
    "gaussian": GaussianHead,
    "kumaraswamy": KumaraswamyHead,
    "categorical": CategoricalHead,
    "discrete_gaussian": DiscreteGaussianHead,
    "deterministic": DeterministicHead,
}

# What a head's config offers every kind (HeadConfig's hyperparameters and the agent-wide scoring
# options); a kind takes those it has fields for.
SHARED_HYPERPARAMETERS = {"sigma_ini", "c_ini", "n_bins", "discrete_density", "bounded_support"}

__all__ = [
    "BOUNDED_SUPPORTS",
    "DELTA",
    "DISCRETE_DENSITIES",
    "HEADS",
    "CategoricalHead",
    "Constraint",
    "DeterministicHead",
    "DiscreteGaussianHead",
    "GaussianHead",
    "Head",
    "KumaraswamyHead",
    "make_head",
    "register_head",
]


def register_head(kind: str, head_class: type) -> None:
    """Make ``kind`` a head kind built by ``head_class`` (see the module docstring)."""
    if not (dataclasses.is_dataclass(head_class) and dataclasses.fields(head_class)[0].name == "action_dim"):
        raise TypeError(
            f"head kind {kind!r}: {head_class.__name__} must be a dataclass whose first field is action_dim"
        )
    HEADS[kind] = head_class


def make_head(kind: str, action_dim: int, **hyperparameters) -> Head:
    """A head of the named kind; of ``hyperparameters`` (sigma_ini=, c_ini=, n_bins=, discrete_density=,
    bounded_support=, ...) it takes those its class has fields for, the rest keep their defaults."""
    if kind not in HEADS:
        raise ValueError(f"unknown head kind {kind!r}; choose from {', '.join(HEADS)}")
    head_class = HEADS[kind]
    names = {field.name for field in dataclasses.fields(head_class)} - {"action_dim"}
    unknown = set(hyperparameters) - names - SHARED_HYPERPARAMETERS
    if unknown:
        raise TypeError(f"make_head: unknown hyperparameter {sorted(unknown)[0]!r}")
    return head_class(action_dim, **{k: v for k, v in hyperparameters.items() if k in names})
