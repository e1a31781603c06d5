"""Benchmark entry point: ``python scripts/benchmark.py --what env --out bench.json`` is ``mcpo bench ...``
(options parsed by ``mcpo_jax.cli``; what is measured: ``mcpo_jax.bench``)."""

import sys

from mcpo_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
