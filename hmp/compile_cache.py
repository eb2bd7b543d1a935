"""JAX's persistent compilation cache for ``hmp train`` and ``hmp sweep``, on by default.

A run compiles its learner for ten seconds or more; with the cache, a second run of the same
configuration on the same machine (a resume, another seed, a sweep's next trial of the same
shape) reads the compiled programs back. The folder: ``HMP_COMPILE_CACHE`` if set (``off``
turns the cache off), else ``$XDG_CACHE_HOME/hmp/jax`` (``~/.cache/hmp/jax``). A cache folder
already chosen through JAX's own ``JAX_COMPILATION_CACHE_DIR`` is left as it is.
"""

from __future__ import annotations

import os
from pathlib import Path

OFF = ("off", "0", "false", "no", "")


def cache_folder() -> Path | None:
    """The folder the cache uses, or None when HMP_COMPILE_CACHE turns it off."""
    chosen = os.environ.get("HMP_COMPILE_CACHE")
    if chosen is not None:
        return None if chosen.strip().lower() in OFF else Path(chosen).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "hmp" / "jax"


def enable() -> Path | None:
    """Point JAX's persistent cache at ``cache_folder()``; returns the folder in use (None: off).
    A folder that cannot be made leaves the cache off: compiling again is slower, never wrong."""
    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    folder = cache_folder()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    return folder
