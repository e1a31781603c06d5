"""The figure of run folders (``mcpo plot``): learning curves side by side and, for navigation envs, the
deterministic paths of the final policies over the layout."""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import jax
import numpy as np

from mcpo_jax.algo.evaluate import deterministic_trajectory
from mcpo_jax.algo.update import make_static, policy
from mcpo_jax.report import plots

#: The learning-curve panels of :func:`plot_runs`: (metric, y label).
PLOT_PANELS = (("return", "return"), ("unsafe_prob", "unsafe probability"), ("safe_return", "safe return"))


def _curve_label(run: Any, idx: tuple[int, ...], names: dict[Path, str]) -> str:
    name, point = names[run.path], run.point_label(idx)
    extra = [x for x in (run.config.algo if run.config.algo not in name.split("/")[-1] else "", point) if x]
    return f"{name} ({', '.join(extra)})" if extra else name


def plot_runs(runs: Sequence[Any], png: str | Path, title: str | None = None) -> Path:
    """One PNG of ``runs``: a row of learning-curve panels (return, unsafe probability with the bound
    ``1 - delta`` of every run, safe return; mean over seeds with a t-based 95% band, one curve per run and
    grid point) and, when the runs are navigation envs, a row with the deterministic paths (risks off, from
    the env's start) of every seed's final policy over the layout, one panel per run and grid point (seed 0
    bold). Written atomically; returns ``png``."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    from mcpo_jax.report.significance import mean_ci

    if not runs:
        raise ValueError("plot_runs needs at least one run")
    names: dict[Path, str] = {}
    for r in runs:
        name = r.path.name
        names[r.path] = name if sum(x.path.name == name for x in runs) == 1 else f"{r.path.parent.name}/{name}"
    curves = [(r, idx) for r in runs for idx in r.points]
    nav = [(r, idx) for r, idx in curves if hasattr(r.env_params, "regions")]
    cols = max(len(PLOT_PANELS), min(len(nav), 6))
    fig = Figure(figsize=(4.6 * cols, 3.9 * (2 if nav else 1)))
    axes = fig.subplots(2 if nav else 1, cols, squeeze=False)
    cycle = [f"C{i}" for i in range(10)]
    for p, (metric, ylabel) in enumerate(PLOT_PANELS):
        ax = axes[0][p]
        bounds: set[float] = set()
        for c, (r, idx) in enumerate(curves):
            y = np.asarray(r.metrics[metric][idx], np.float64)  # [seeds, done]
            mean, lo, hi, _ = mean_ci(y, axis=0)
            it = np.arange(y.shape[1])
            ax.plot(it, mean, color=cycle[c % 10], lw=1.6, label=_curve_label(r, idx, names))
            ax.fill_between(it, lo, hi, color=cycle[c % 10], alpha=0.2, lw=0)
            bounds.add(round(1.0 - r.point(idx)[0].delta, 12))
        if metric == "unsafe_prob":
            for b in sorted(bounds):
                ax.axhline(b, color="k", ls="--", lw=1.0, label=f"1 - delta = {b:g}")
            ax.set_ylim(-0.03, 1.03)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("iteration")
        ax.set_ylabel(ylabel)
        ax.set_title(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes[0][len(PLOT_PANELS):]:
        ax.set_visible(False)
    for p, (r, idx) in enumerate(nav[:cols]):
        ax = axes[1][p]
        config, ep = r.point(idx)
        static = make_static(config, r.env, ep)

        def path(policy_params: Any, ep: Any = ep, static: Any = static) -> tuple[jax.Array, jax.Array]:
            return deterministic_trajectory(static.env, ep, partial(policy, static), policy_params, start=ep.start)

        pp = jax.tree_util.tree_map(lambda x, idx=idx: x[idx], r.params["policy"])
        pos, reached = jax.device_get(jax.jit(jax.vmap(path))(pp))
        plots.draw_regions(ax, jax.device_get(ep.regions), goal=np.asarray(ep.goal),
                           goal_radius=float(np.asarray(ep.goal_radius)), bound=float(np.asarray(ep.bound)))
        color = cycle[curves.index((r, idx)) % 10]
        for s in range(pos.shape[0]):
            xy = np.asarray(pos[s])[np.asarray(reached[s], bool)]
            ax.plot(xy[:, 0], xy[:, 1], color=color, lw=2.2 if s == 0 else 0.8, alpha=1.0 if s == 0 else 0.5)
        start = np.asarray(ep.start)
        ax.plot([start[0]], [start[1]], "ko", ms=5)
        ax.set_title(f"{_curve_label(r, idx, names)}: paths", fontsize=9)
    if nav:
        for ax in axes[1][len(nav[:cols]):]:
            ax.set_visible(False)
    fig.suptitle(title or ", ".join(f"{names[r.path]}: {r.env_name}" for r in runs))
    fig.tight_layout()
    plots.save_png(fig, png)
    return Path(png)
