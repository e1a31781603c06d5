"""Shared fixtures."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

# XLA's legacy CPU kernel emitters compile a training program in about 40% of the time of the MLIR fusion
# emitters (6.7 s against 15.7 s for a small MCPO training here, at the same run time), but they do not give the
# bits of one program to another that computes the same values in other fusions (a vmap of 4 seeds against one
# seed; a wrapped env against the bare one: last-place differences). The tests of those bits run without it,
# with the default emitters that users run (``bits_env``).
LEGACY_EMITTERS = "--xla_cpu_use_fusion_emitters=false"
FAST_XLA_FLAGS = f"--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true {LEGACY_EMITTERS}"


def pytest_configure(config: pytest.Config) -> None:
    """The fast suite compiles every program with XLA's backend (LLVM) optimisation off and the legacy kernel
    emitters (``FAST_XLA_FLAGS``): a third of the compile time, which is most of the suite's time on a CPU.
    Its tests compare against references with tolerances or against runs compiled the same way (the bit tests
    across layouts with the default emitters, ``bits_env``). A run of the slow tests (``-m slow``: paper-size
    training, where run time matters) keeps XLA's defaults. Set here, before any test module imports JAX and
    so before its backends start."""
    marks = config.getoption("markexpr", "") or ""
    if "slow" in marks and "not slow" not in marks:
        return
    if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_XLA_FLAGS}".strip()


# The test files that take longest (compilations and subprocesses; ``pytest --durations=0``), run first: with
# ``--dist loadfile --no-loadscope-reorder`` the two workers take files in this order (xdist would otherwise order
# them by their number of tests), so the long ones do not start last and leave one worker running alone at the
# end (longest first is the classic rule for balancing a fixed set of jobs).
LONGEST_FIRST = ("tests/run/test_bits.py", "tests/algo/test_update.py", "tests/run/test_run_folders.py",
                 "tests/algo/test_episode_starts.py", "tests/run/test_runner.py", "tests/algo/test_cost_limit.py",
                 "tests/algo/test_learning_smoke.py", "tests/envs/test_env_contract.py",
                 "tests/run/test_distributed.py", "tests/algo/test_cost_options.py", "tests/algo/test_value_fit.py",
                 "tests/envs/test_navigation.py", "tests/algo/test_evaluate_costs.py", "tests/envs/test_foraging.py",
                 "tests/algo/test_trust_region.py", "tests/run/test_streaming.py", "tests/run/test_cli.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Order the test files longest first (``LONGEST_FIRST``), the others after them as collected; the tests of
    a file stay together and in their order (the sort is stable)."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    root = Path(str(config.rootpath))

    def key(item: pytest.Item) -> int:
        try:
            name = Path(str(item.path)).relative_to(root).as_posix()
        except ValueError:
            return len(rank)
        return rank.get(name, len(rank))

    items.sort(key=key)


def aot(fn: Any, *args: Any) -> Any:
    """``jax.jit(fn)`` compiled ahead of time for ``args`` (with the suite's XLA flags; a call with other shapes
    or dtypes raises instead of compiling again)."""
    import jax

    return jax.jit(fn).lower(*args).compile()


@pytest.fixture(scope="session")
def jax_cache_dir(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One persistent JAX compilation cache folder for the whole test session: pytest's cache folder (kept
    between sessions), or a temporary one under ``-p no:cacheprovider``."""
    cache_provider = getattr(request.config, "cache", None)
    return Path(cache_provider.mkdir("jax-compilation-cache") if cache_provider is not None
                else tmp_path_factory.mktemp("jax-compilation-cache"))


@pytest.fixture(scope="session")
def sub_env(jax_cache_dir: Path) -> dict[str, str]:
    """Environment of the ``mcpo`` subprocesses of the tests: the session's persistent compilation cache, so
    that a program one test compiled is a cache hit in another, and the test process's XLA flags."""
    # XLA_FLAGS as this process has them (pytest_configure's; none under -m slow): the subprocesses compile
    # the test process's programs, so a program compiled in one is a cache hit in the other (JAX's cache
    # key hashes the flag list) and a run in this process has the bits of the same run in a subprocess.
    env = dict(os.environ)
    env.update(JAX_COMPILATION_CACHE_DIR=str(jax_cache_dir), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0", MPLBACKEND="Agg")
    return env


@pytest.fixture(scope="session")
def bits_env(sub_env: dict[str, str]) -> dict[str, str]:
    """``sub_env`` with XLA's default kernel emitters: for the subprocesses whose runs are compared to the bit
    across programs (seeds alone and beside others, devices, processes), as users compile them."""
    return dict(sub_env, XLA_FLAGS=" ".join(f for f in sub_env["XLA_FLAGS"].split() if f != LEGACY_EMITTERS))


@pytest.fixture(scope="module")
def persistent_cache(jax_cache_dir: Path) -> Iterator[Path]:
    """The session's persistent compilation cache in this process, for one test module: a run that a test
    repeats (interrupted and resumed, the API and the command) loads its programs instead of compiling them
    again. The previous settings are restored afterwards, so other modules are unaffected."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    names = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
             "jax_persistent_cache_min_entry_size_bytes")
    before = {name: getattr(jax.config, name) for name in names}
    for name, value in zip(names, (str(jax_cache_dir), 0.0, 0), strict=True):
        jax.config.update(name, value)
    compilation_cache.reset_cache()  # picked up at the next compilation
    try:
        yield jax_cache_dir
    finally:
        for name, value in before.items():
            jax.config.update(name, value)
        compilation_cache.reset_cache()


@pytest.fixture(autouse=True)
def _jax_cache_setting_left_alone() -> Iterator[None]:
    """A test must leave JAX's compilation cache setting as it found it (a command run in the test's process
    without ``--jax-cache none`` turns the user's cache on for every later test of that worker)."""
    import sys

    jax = sys.modules.get("jax")
    before = jax.config.jax_compilation_cache_dir if jax is not None else None
    yield
    jax = sys.modules.get("jax")
    after = jax.config.jax_compilation_cache_dir if jax is not None else None
    if after != before:
        jax.config.update("jax_compilation_cache_dir", before)
        pytest.fail(f"the test left jax_compilation_cache_dir set to {after!r} (give in-process commands "
                    "--jax-cache none)")
