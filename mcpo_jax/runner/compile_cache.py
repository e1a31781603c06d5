"""JAX's persistent compilation cache, on for every ``mcpo`` command.

A restarted or repeated run loads its executables from disk instead of compiling them again (minutes
for the paper-size programs on a CPU). The folder is, in order: the ``path`` given (``--jax-cache DIR``),
the environment variable ``MCPO_JAX_CACHE``, or ``~/.cache/mcpo-jax/jax``; ``none`` disables the cache.
A cache JAX is already configured with (``JAX_COMPILATION_CACHE_DIR``) is left alone.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

DEFAULT_DIR = Path("~/.cache/mcpo-jax/jax")


def cache_dir(path: str | os.PathLike | None = None) -> Path | None:
    """The folder :func:`enable` would use (``None``: disabled)."""
    value = str(path) if path is not None else os.environ.get("MCPO_JAX_CACHE", str(DEFAULT_DIR))
    if value.strip().lower() == "none":
        return None
    return Path(value).expanduser()


def enable(path: str | os.PathLike | None = None) -> Path | None:
    """Turn the persistent cache on (see the module docstring); returns the folder in use, or ``None``."""
    configured = jax.config.jax_compilation_cache_dir
    if configured:
        return Path(configured)
    folder = cache_dir(path)
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"--jax-cache (or MCPO_JAX_CACHE): cannot use {folder} as the compilation cache folder "
                         f"({err.strerror}); give a writable folder, or 'none' to run without the cache") from None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # Every program of a run is worth keeping: the smallest compile in seconds, not the default 1 s.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return folder
