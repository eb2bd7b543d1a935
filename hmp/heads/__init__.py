"""Low-level heads of the mixture, one family per module, all behind ``hmp.heads.base.Head``."""
from hmp.heads.base import BOUNDED_SUPPORTS, DELTA, DISCRETE_DENSITIES, Head
from hmp.heads.categorical import CategoricalHead
from hmp.heads.deterministic import DeterministicHead
from hmp.heads.discrete_gaussian import DiscreteGaussianHead
from hmp.heads.gaussian import GaussianHead
from hmp.heads.kumaraswamy import KumaraswamyHead

HEAD_KINDS = ("gaussian", "kumaraswamy", "categorical", "discrete_gaussian", "deterministic")

__all__ = ["BOUNDED_SUPPORTS", "DELTA", "DISCRETE_DENSITIES", "HEAD_KINDS", "Head", "make_head", "CategoricalHead", "DeterministicHead", "DiscreteGaussianHead", "GaussianHead",
           "KumaraswamyHead"]


def make_head(kind: str, action_dim: int, *, sigma_ini: float = 1.0, c_ini: float = 1.0,
              n_bins: int = 5, discrete_density: str = "paper", bounded_support: str = "exact") -> Head:
    """Build a head of the named family with the hyperparameters it uses."""
    if kind == "gaussian":
        return GaussianHead(action_dim, sigma_ini=sigma_ini)
    if kind == "kumaraswamy":
        return KumaraswamyHead(action_dim, c_ini=c_ini, support=bounded_support)
    if kind == "categorical":
        return CategoricalHead(action_dim, n_bins=n_bins, density=discrete_density)
    if kind == "discrete_gaussian":
        return DiscreteGaussianHead(action_dim, n_bins=n_bins, sigma_ini=sigma_ini, density=discrete_density)
    if kind == "deterministic":
        return DeterministicHead(action_dim, sigma_ini=sigma_ini)
    raise ValueError(f"unknown head kind {kind!r}; choose from {', '.join(HEAD_KINDS)}")
