"""Benchmark entry point: ``python scripts/benchmark.py --what env --out bench.json`` (see mcpo_jax.bench)."""

from mcpo_jax.bench import main

if __name__ == "__main__":
    main()
