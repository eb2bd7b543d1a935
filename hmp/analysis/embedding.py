"""t-SNE of the states visited in a few episodes, coloured by the component that acted:
specialisation that is consistent across states shows as single-coloured clusters (paper Figure 2).

Observations are standardised per dimension first (t-SNE distances would otherwise follow the
dimensions with the largest scale).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from sklearn.manifold import TSNE
from threadpoolctl import threadpool_limits  # a dependency of scikit-learn

from hmp.analysis.episode import Episode
from hmp.analysis.plotting import component_colors, plt, save

MIN_STATES = 5


def embed_states(episodes: list[Episode], seed: int = 0) -> np.ndarray:
    """The episodes' observations, concatenated in order, embedded in 2-D: [sum of T, 2]."""
    obs = np.concatenate([e.obs for e in episodes]).astype(np.float64)
    if len(obs) < MIN_STATES:
        raise ValueError(f"t-SNE needs at least {MIN_STATES} states, got {len(obs)}")
    std = obs.std(axis=0)
    standardized = (obs - obs.mean(axis=0)) / np.where(std > 0, std, 1.0)
    perplexity = min(30.0, (len(obs) - 1) / 3)  # the default 30, below the number of states
    # One OpenMP thread: on a busy CPU the threaded gradient ran 10-70x slower (3 episodes of
    # 500 states take about 5 s on one core).
    with threadpool_limits(1):
        return TSNE(2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(standardized)


def plot_embedding(episodes: list[Episode], path: Path, title: str, seed: int = 0) -> Path:
    points = embed_states(episodes, seed)
    acted = np.concatenate([e.acted for e in episodes])
    labels = episodes[0].labels
    fig, ax = plt.subplots(figsize=(5, 5))
    for i, (label, color) in enumerate(zip(labels, component_colors(len(labels)))):
        chosen = acted == i
        if chosen.any():
            ax.scatter(points[chosen, 0], points[chosen, 1], s=4, color=color, label=label)
    ax.set(xticks=[], yticks=[], title=f"{title}\nt-SNE of {len(points)} states, {len(episodes)} episodes")
    ax.legend(fontsize=8, markerscale=3, title="acting component")
    return save(fig, path)
