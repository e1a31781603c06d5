"""Shared fixtures."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="session")
def sub_env(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """Environment of the ``mcpo`` subprocesses of the tests: one persistent compilation cache for all
    of them (pytest's cache folder, or a temporary one under ``-p no:cacheprovider``), so a program that
    one test compiled is a cache hit in another, and XLA's backend optimisation off (compiles about
    twice as fast; every comparison is between runs with the same flags)."""
    cache_provider = getattr(request.config, "cache", None)
    cache = (cache_provider.mkdir("jax-compilation-cache") if cache_provider is not None
             else tmp_path_factory.mktemp("jax-compilation-cache"))
    env = dict(os.environ)
    env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
               XLA_FLAGS=(env.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip(),
               MPLBACKEND="Agg")
    return env
