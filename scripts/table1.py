#!/usr/bin/env python
"""Table 1 of the paper (Sec. 3): thin entry point for :func:`mcpo_jax.table1.main`.

Usage: ``python scripts/table1.py [--out results/table1] [--search]``.
"""

from __future__ import annotations

import sys

from mcpo_jax.table1 import main

if __name__ == "__main__":
    sys.exit(main())
