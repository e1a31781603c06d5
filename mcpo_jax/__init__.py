"""CPO and MCPO (Masked Constrained Policy Optimization) for safe RL in JAX.

The public API: ``Config`` and ``HyperParams`` (configuration), ``make_train`` (``train(key) -> (state,
metrics)``, jit and vmap it), ``run`` (seeds x a grid of traceable fields, chunked, checkpointed, resumable,
sharded over devices), ``METRICS`` and ``load_run`` (a run folder's config, env, metrics and parameters, as a
``Run``). Evaluation is ``mcpo_jax.algo.evaluate.evaluate``.

The subpackages, imports pointing downward: ``algo`` (Algorithm 1 and its parts; ``algo.ops``, the fast forms),
``report`` (statistics, figures, tables, provenance), ``runner`` (running it: grid, spec, loop, run folders,
devices, processes, checkpoints), ``experiments`` (the paper's Section 5 and the experiments beyond it) and
``bench`` (measuring it); ``cli`` parses and dispatches. ``docs/design.md`` has the whole tree.

The names are loaded on first use (PEP 562), so that ``import mcpo_jax.cli`` does not start JAX's backends
before the command line has set the host device count.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {"Config": "mcpo_jax.config", "HyperParams": "mcpo_jax.config", "run": "mcpo_jax.runner.loop",
            "make_train": "mcpo_jax.algo.update", "METRICS": "mcpo_jax.algo.update",
            "load_run": "mcpo_jax.runner.folder", "Run": "mcpo_jax.runner.folder"}
__all__ = sorted(_EXPORTS)
__version__ = "0.3.0"


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'mcpo_jax' has no attribute {name!r}")
