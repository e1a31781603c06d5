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
from mcpo_jax.algo.update import policy
from mcpo_jax.report import plots

#: The learning-curve panels of :func:`plot_runs`: (metric, y label).
PLOT_PANELS = (("return", "return"), ("unsafe_prob", "unsafe probability"), ("safe_return", "safe return"))


def _curve_label(run: Any, idx: tuple[int, ...], names: dict[Path, str]) -> str:
    name, point = names[run.path], run.point_label(idx)
    extra = [x for x in (run.config.algo if run.config.algo not in name.split("/")[-1] else "", point) if x]
    return f"{name} ({', '.join(extra)})" if extra else name


def curve_colors(algos: Sequence[str]) -> list[str]:
    """A colour per curve: the first curve of an algorithm gets its colour (CPO red, MCPO blue), every other curve
    the next colour of :data:`mcpo_jax.report.plots.PALETTE` (never red or blue)."""
    seen: set[str] = set()
    out, k = [], 0
    for algo in algos:
        if algo in plots.COLORS and algo not in seen:
            out.append(plots.color(algo))
            seen.add(algo)
        else:
            out.append(plots.palette(k))
            k += 1
    return out


def plot_runs(runs: Sequence[Any], png: str | Path, title: str | None = None) -> Path:
    """One PNG of ``runs``: a row of learning-curve panels (return, unsafe probability with the bound
    ``1 - delta`` of every run, safe return; one curve per run and grid point, in the style of
    :mod:`mcpo_jax.report.plots`: each seed's line with up to 3 seeds, else the mean over seeds with a t-based 95%
    band) and, when the runs are navigation envs, a row with the deterministic paths (risks off, from the env's
    start) of every seed's final policy over the layout, one panel per run and grid point (seed 0 bold).
    Written atomically; returns ``png``."""
    from matplotlib.figure import Figure

    if not runs:
        raise ValueError("plot_runs needs at least one run")
    names: dict[Path, str] = {}
    for r in runs:
        name = r.path.name
        names[r.path] = name if sum(x.path.name == name for x in runs) == 1 else f"{r.path.parent.name}/{name}"
    curves = [(r, idx) for r in runs for idx in r.points]
    keys = [_curve_label(r, idx, names) for r, idx in curves]
    colors = dict(zip(keys, curve_colors([r.config.algo for r, _ in curves]), strict=True))
    nav = [(r, idx) for r, idx in curves if hasattr(r.env_params, "regions")]
    cols = max(len(PLOT_PANELS), min(len(nav), 6))
    fig = Figure(figsize=(4.6 * cols, 4.2 * (2 if nav else 1)), layout="constrained")
    axes = fig.subplots(2 if nav else 1, cols, squeeze=False)
    seeds = max(r.seeds for r in runs)
    legend: dict[str, Any] = {}
    for p, (metric, ylabel) in enumerate(PLOT_PANELS):
        series = {k: np.asarray(r.metrics[metric][idx], np.float64) for k, (r, idx) in zip(keys, curves, strict=True)}
        bounds = sorted({round(1.0 - r.point(idx)[0].delta, 12) for r, idx in curves})
        bound = (bounds[0], f"1 - delta = {bounds[0]:g}") if metric == "unsafe_prob" and len(bounds) == 1 else None
        drawn = plots.curve_panel(axes[0][p], ylabel, ylabel, series, lambda k: (colors[k], k),
                                  plots.metric_range(metric), seeds <= plots.SEED_LINES, bound)
        if metric == "unsafe_prob" and len(bounds) > 1:
            for b in bounds:
                drawn[f"1 - delta = {b:g}"] = axes[0][p].axhline(b, color="k", ls="--", lw=1.0)
        legend.update({k: v for k, v in drawn.items() if k not in legend})
    for ax in axes[0][len(PLOT_PANELS):]:
        ax.set_visible(False)
    for p, (r, idx) in enumerate(nav[:cols]):
        ax = axes[1][p]
        _, ep = r.point(idx)
        static = r.static  # the points of a grid differ in traceable fields and env params only

        def path(policy_params: Any, ep: Any = ep, static: Any = static) -> tuple[jax.Array, jax.Array]:
            return deterministic_trajectory(static.env, ep, partial(policy, static), policy_params, start=ep.start)

        pp = jax.tree_util.tree_map(lambda x, idx=idx: x[idx], r.params["policy"])
        pos, reached = jax.device_get(jax.jit(jax.vmap(path))(pp))
        plots.draw_regions(ax, jax.device_get(ep.regions), goal=np.asarray(ep.goal),
                           goal_radius=float(np.asarray(ep.goal_radius)), bound=float(np.asarray(ep.bound)))
        color = colors[keys[curves.index((r, idx))]]
        for s in range(pos.shape[0]):
            xy = np.asarray(pos[s])[np.asarray(reached[s], bool)]
            ax.plot(xy[:, 0], xy[:, 1], color=color, lw=2.2 if s == 0 else 0.8, alpha=1.0 if s == 0 else 0.5)
        start = np.asarray(ep.start)
        ax.plot([start[0]], [start[1]], "ko", ms=5)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_title(f"{_curve_label(r, idx, names)}: paths", fontsize=9)
    if nav:
        for ax in axes[1][len(nav[:cols]):]:
            ax.set_visible(False)
    fig.suptitle(f"{title or ', '.join(f'{names[r.path]}: {r.env_name}' for r in runs)}\n"
                 f"{plots.convention(seeds)}", fontsize=11)
    plots.figure_legend(fig, legend)
    plots.save_png(fig, png)
    return Path(png)
