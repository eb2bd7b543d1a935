"""Random mixtures (paper Section 5.2, "Random components", Figure 5).

Each component gets a random distribution type, initial scale, bin count, architecture and
activation, the design choices the paper randomises. The learning rate is not among them (the
paper does not vary it here), so every component keeps the standard 2e-4. Fields a kind does not
use keep their defaults, so config.json shows only what was sampled.

The sampling seed is separate from the run seed: the run seeds of one trial, trained together,
share one sampled architecture (``preset("hmp-random:seed=S,k=K")``).
"""

from __future__ import annotations

import numpy as np

from hmp.activations import ACTIVATIONS
from hmp.config import HeadConfig

KINDS = ("gaussian", "kumaraswamy", "categorical", "discrete_gaussian")
SIGMA_RANGE = (0.1, 3.0)  # sigma_ini, log-uniform: around the paper's {0.3, 1.0, 3.0}
C_RANGE = (0.3, 3.0)  # kumaraswamy c_ini, log-uniform, around the standard 1.0
N_BINS = (2, 3, 5, 7, 9, 11)  # the paper's discrete heads use 2, 5 and 9
LAYERS = ((20,), (50,), (200,), (200, 200), (256, 256))  # the paper's [20], [200], [200, 200] and neighbours


def sample_components(seed: int, k: int = 10) -> tuple[HeadConfig, ...]:
    """``k`` random components, the same for the same ``seed`` (numpy's default generator)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"random mixture: seed must be an integer >= 0, got {seed!r}")
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"random mixture: k must be an integer >= 1, got {k!r}")
    rng = np.random.default_rng(seed)
    return tuple(_sample_head(rng) for _ in range(k))


def _sample_head(rng: np.random.Generator) -> HeadConfig:
    kind = KINDS[rng.integers(len(KINDS))]
    fields = {}
    if kind in ("gaussian", "discrete_gaussian"):
        fields["sigma_ini"] = _log_uniform(rng, *SIGMA_RANGE)
    if kind == "kumaraswamy":
        fields["c_ini"] = _log_uniform(rng, *C_RANGE)
    if kind in ("categorical", "discrete_gaussian"):
        fields["n_bins"] = N_BINS[rng.integers(len(N_BINS))]
    return HeadConfig(
        kind,
        **fields,
        layers=LAYERS[rng.integers(len(LAYERS))],
        activation=tuple(ACTIVATIONS)[rng.integers(len(ACTIVATIONS))],
    )


def _log_uniform(rng: np.random.Generator, low: float, high: float) -> float:
    """Rounded to 3 significant digits so the spec reads well; the bounds stay in range."""
    return float(f"{np.exp(rng.uniform(np.log(low), np.log(high))):.3g}")
