"""A sweep: one run per algorithm over the same grid (``out/<algo>``, each one compiled program), then the
sweep's report, which the caller hands in (``mcpo sweep``: :func:`mcpo_jax.report.sweep_report.write_outputs`,
the tables and figures with the provenance of the code): the report reads the runs' results, and training
code does not import it. The runs resume like any run, and the sweep folder is locked while it runs."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from mcpo_jax.config import Config
from mcpo_jax.runner import distributed, lock, loggers, loop

#: ``report(out, results, env_name) -> files written``: a sweep's report from its results per algorithm.
Report = Callable[[Path, dict[str, dict[str, Any]], str], list[Path]]


def sweep(configs: Mapping[str, Config], env_name: str, grid: Mapping[str, Sequence[float]],
          env_overrides: Mapping[str, Any] | None, out: Path, *, log_names: Sequence[str] = (),
          say: Callable[[str], None] = print, report: Report | None = None,
          **run_kwargs: Any) -> tuple[dict[str, dict[str, Any]], list[Path]]:
    """``loop.run(config, env_name, env_overrides, grid=grid, out=out / algo, **run_kwargs)`` for every
    ``algo -> config`` of ``configs`` (``log_names``: the ``--log`` writers, one set per algorithm under
    ``out/<algo>``), a line per run through ``say``, then ``report(out, results, env_name)`` (``mcpo sweep``
    passes :func:`mcpo_jax.report.sweep_report.write_outputs`: ``sweep.csv``, ``sweep.json`` and the figures).
    Returns the results per algorithm and the files the report wrote (only process 0 writes)."""
    writer = distributed.is_writer()
    held = lock.hold(out, "sweep folder") if writer else contextlib.nullcontext()
    results: dict[str, dict[str, Any]] = {}
    with held:
        for algo, config in configs.items():
            logs = loggers.make(list(log_names), out / algo) if log_names else None
            try:
                res = loop.run(config, env_name, env_overrides, grid=grid, out=out / algo, label=f"{algo} {env_name}",
                               callback=logs, **run_kwargs)
            finally:
                if logs is not None:
                    logs.close()
            t = res["timing"]
            rate = f"{t['env_steps'] / t['run_s']:,.0f} env steps/s" if t["run_s"] > 0 else "already trained"
            say(f"{algo}: {res['rows']} runs on {res['num_devices']} device(s): compile {t['compile_s']:.1f}s, "
                f"train {t['run_s']:.1f}s ({rate}), eval {t['eval_s']:.1f}s")
            results[algo] = res
        written = report(out, results, env_name) if writer and report is not None else []
    return results, written
