"""Matplotlib on the Agg backend (files only, no display), and one colour per component."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def component_colors(count: int) -> list:
    """The same colour for component (or variant) i in every figure."""
    cycle = plt.get_cmap("tab10").colors
    return [cycle[i % len(cycle)] for i in range(count)]


def save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
