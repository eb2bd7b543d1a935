"""Optional dependencies: each feature beyond the core imports its packages through ``require``,
so a missing one is one line naming the ``pip install`` that brings it (exit status 2)."""

from __future__ import annotations

import importlib

DISTRIBUTION = "hmp-jax"


def require(module: str, extra: str, feature: str):
    """Import ``module`` or raise ValueError: '<feature> needs <module>: pip install "hmp-jax[<extra>]"'."""
    try:
        return importlib.import_module(module)
    except ImportError as error:
        raise ValueError(f'{feature} needs {error.name or module}: pip install "{DISTRIBUTION}[{extra}]"') from None
