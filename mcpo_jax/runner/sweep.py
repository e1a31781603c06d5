"""A sweep: one run per algorithm over the same grid (``out/<algo>``, each one compiled program), then the
sweep's tables and figures (:mod:`mcpo_jax.report.sweep_report`) with the provenance of the code. This is
``mcpo sweep``; the runs resume like any run, and the sweep folder is locked while it runs."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mcpo_jax.atomic import atomic_write_bytes
from mcpo_jax.config import Config
from mcpo_jax.report import sweep_report
from mcpo_jax.runner import distributed, lock, loggers, loop
from mcpo_jax.runner.folder import load_run


def sweep(configs: Mapping[str, Config], env_name: str, grid: Mapping[str, Sequence[float]],
          env_overrides: Mapping[str, Any] | None, out: Path, *, log_names: Sequence[str] = (),
          say: Callable[[str], None] = print, **run_kwargs: Any) -> tuple[dict[str, dict[str, Any]], list[Path]]:
    """``loop.run(config, env_name, env_overrides, grid=grid, out=out / algo, **run_kwargs)`` for every
    ``algo -> config`` of ``configs`` (``log_names``: the ``--log`` writers, one set per algorithm under
    ``out/<algo>``), a line per run through ``say``, then ``sweep.csv``, ``sweep.json`` and the figures.
    Returns the results per algorithm and the files written (only process 0 writes)."""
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
        written = sweep_report.write_outputs(out, results, env_name) if writer else []
    return results, written


def redraw(out: Path) -> list[Path]:
    """Redraw the figures of a finished sweep folder from its run folders (``<out>/<algo>/``: metrics, final
    parameters' evaluation ``eval.json``, spec), no training and no other file rewritten; returns the PNGs."""
    out = Path(out)
    meta = json.loads((out / "sweep.json").read_text())
    results = {}
    for algo in meta["algos"]:
        run = load_run(out / algo)
        if run.eval is None or not run.complete:
            raise ValueError(f"{out / algo} is not a finished, evaluated run: rerun the sweep instead")
        res = {"axes": run.axes, "grid": run.grid, "shape": run.shape, "seeds": run.seeds, "spec": run.spec,
               "config": run.config, "metrics": run.metrics, "params": run.params}
        res.update({part: {f: np.asarray(v, np.float64) for f, v in run.eval[part].items()}
                    for part in ("task", "eval") if part in run.eval})
        results[algo] = res
    written = []
    for axis in [n for n in results[meta["algos"][0]]["axes"] if len(results[meta["algos"][0]]["grid"][n]) > 1]:
        path = out / f"{axis}.png"
        atomic_write_bytes(path, sweep_report.plot_axis(results, axis, meta["env"]))
        written.append(path)
    return written
