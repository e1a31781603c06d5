#!/usr/bin/env python
"""Table 1 of the paper (Section 3): ``python scripts/table1.py [--out results/table1] [--search]`` is
``mcpo table1 ...`` (options parsed by ``mcpo_jax.cli``; the tables: ``mcpo_jax.experiments.table1_report``)."""

import sys

from mcpo_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["table1", *sys.argv[1:]]))
