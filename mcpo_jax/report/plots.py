"""Figures of the paper's experiments (matplotlib, Agg canvas; no pyplot state is touched).

- :func:`learning_curves`: Figures 3, 4, 5 and 7 and the experiments beyond the paper: one panel per training
  metric, optional horizontal bound lines (the ``1 - delta`` of the unsafe probability) and optionally a final
  panel of the rho = 0 task performance (per-seed points, the mean and its 95% interval per algorithm).

One style for every curve figure: CPO red, MCPO blue, other runs from :data:`PALETTE` (which holds neither);
with 4 or more seeds the mean over seeds and one band convention, the t-based 95% interval of the mean
(``mean +- t_{0.975, n-1} * std / sqrt(n)``, :func:`mcpo_jax.report.significance.mean_ci`), clipped to the metric's
range (:func:`metric_range`); with 2 or 3 seeds each seed's line instead (a t-band of 2 seeds has t = 12.7). A
line joins the finite iterations only (an iteration where no episode ended is NaN) and carries markers when some
points are isolated, so a series with gaps stays visible; the x axis starts at the first finite iteration; one
figure-level legend sits below the panels, outside every axes, with short labels (a run's long text belongs to
the report); the figure's subtitle says which convention it draws.
- :func:`curve_rows`: the same panels, one row per group of runs (each algorithm's ablations beside its
  defaults), each row with its own legend, against env steps per seed: runs of other batch sizes and lengths
  align at the same budget.
- :func:`vector_fields`: Figure 2: the mean-action field of a policy on a grid, its deterministic
  trajectories and the unsafe regions, one panel per (environment, algorithm).

Every figure is written as PNG next to a CSV of exactly the plotted numbers; both files are written
atomically (to a temporary file in the same folder, then ``os.replace``), so an interrupted run
never leaves a truncated figure. CPO is always red and MCPO blue.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure, SubFigure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Rectangle
from matplotlib.ticker import MaxNLocator

from mcpo_jax.atomic import atomic_write_bytes, atomic_write_text
from mcpo_jax.report.significance import mean_ci

COLORS = {"cpo": "#d62728", "mcpo": "#1f77b4"}
LABELS = {"cpo": "CPO", "mcpo": "MCPO"}
#: Colours of runs other than the algorithms' own (never CPO's red or MCPO's blue).
PALETTE = ("#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf", "#000000",
           "#aec7e8", "#98df8a", "#c5b0d5", "#c49c94", "#f7b6d2", "#dbdb8d", "#9edae5", "#393b79", "#637939")
DPI = 120
#: Metrics that cannot be negative (their bands are clipped at 0); a ``*_prob`` metric lies in [0, 1].
NONNEGATIVE = ("episode_cost", "episode_length", "num_episodes", "cost_estimate", "kl", "entropy_bits")
#: Legend labels longer than this are replaced by the curve's key (the long text is the report's).
MAX_LABEL = 32
#: Seeds up to which each seed's line is drawn instead of the mean and its band.
SEED_LINES = 3


def color(algo: str) -> str:
    """The colour of an algorithm (grey for anything else)."""
    return COLORS.get(algo, "#7f7f7f")


def palette(i: int) -> str:
    """The ``i``-th colour for a run that is not an algorithm's own (cycling through :data:`PALETTE`)."""
    return PALETTE[i % len(PALETTE)]


def metric_range(metric: str, ranges: Mapping[str, tuple[float, float]] | None = None) -> tuple[float, float]:
    """The range a metric's values can take: ``ranges[metric]`` if given, [0, 1] for a ``*_prob``, [0, inf) for
    :data:`NONNEGATIVE`, else unbounded. Bands are clipped to it."""
    if ranges and metric in ranges:
        return ranges[metric]
    if metric.endswith("_prob"):
        return 0.0, 1.0
    return (0.0, np.inf) if metric in NONNEGATIVE else (-np.inf, np.inf)


def _isolated(finite: np.ndarray) -> bool:
    """Whether some finite point has no finite neighbour (a line alone would not show it)."""
    prev = np.concatenate([[False], finite[:-1]])
    nxt = np.concatenate([finite[1:], [False]])
    return bool(np.any(finite & ~prev & ~nxt))


def _plot_finite(ax: Any, it: np.ndarray, y: np.ndarray, **kw: Any) -> Any:
    """A line over the finite points of ``y`` only, with markers when some are isolated."""
    f = np.isfinite(y)
    marker = {"marker": "o", "ms": 2.5} if _isolated(f) else {}
    return ax.plot(it[f], y[f], **marker, **kw)[0]


def label(algo: str) -> str:
    return LABELS.get(algo, algo)


def save_png(fig: Figure, path: str | Path) -> None:
    """Render ``fig`` to PNG and write it atomically."""
    buf = io.BytesIO()
    FigureCanvasAgg(fig)
    fig.savefig(buf, format="png", dpi=DPI)
    atomic_write_bytes(path, buf.getvalue())


def write_csv(path: str | Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """Write a CSV atomically; floats as ``%.6g``, NaN as ``nan``."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in rows:
        w.writerow([f"{v:.6g}" if isinstance(v, (float, np.floating)) else v for v in row])
    atomic_write_text(path, buf.getvalue())


def _styler(styles: Mapping[str, tuple[str, str]] | None) -> Callable[[str], tuple[str, str]]:
    """A curve key's (colour, legend label): ``styles``' or its algorithm's; a label longer than
    :data:`MAX_LABEL` gives way to the key (the run's long text belongs to the report)."""
    own = dict(styles or {})

    def style(key: str) -> tuple[str, str]:
        c, name = own.get(key, (color(key), label(key)))
        return c, (name if len(name) <= MAX_LABEL else key)

    return style


def _seed_columns(seeds: int) -> Callable[[np.ndarray], list[float]]:
    """A CSV row's per-seed cells, NaN-padded to ``seeds`` columns."""

    def seed_cols(values: np.ndarray) -> list[float]:
        vals = [float(v) for v in values]
        return vals + [float("nan")] * (seeds - len(vals))

    return seed_cols


def _check_curves(curves: Mapping[str, Mapping[str, np.ndarray]], metrics: Sequence[str]) -> int:
    if not curves:
        raise ValueError("curves must hold at least one algorithm")
    seeds = None
    for algo, per_metric in curves.items():
        for m in metrics:
            if m not in per_metric:
                raise ValueError(f"curves[{algo!r}] has no metric {m!r}; has {', '.join(sorted(per_metric))}")
            arr = np.asarray(per_metric[m])
            if arr.ndim != 2:
                raise ValueError(f"curves[{algo!r}][{m!r}] must be [seeds, iterations], got shape {arr.shape}")
            seeds = arr.shape[0] if seeds is None else max(seeds, arr.shape[0])
    return int(seeds or 0)


def learning_curves(png: str | Path, csv_path: str | Path, title: str,
                    curves: Mapping[str, Mapping[str, np.ndarray]],
                    panels: Sequence[tuple[str, str]], *,
                    bounds: Mapping[str, tuple[float, str]] | None = None,
                    task: Mapping[str, np.ndarray] | None = None,
                    task_label: str = "task performance (rho = 0)",
                    styles: Mapping[str, tuple[str, str]] | None = None,
                    ranges: Mapping[str, tuple[float, float]] | None = None) -> Figure:
    """Panels of training curves (and a task-performance panel) with their CSV, in the style of the module
    docstring; returns the drawn figure.

    ``curves[key][metric]`` is ``[seeds, iterations]``; ``panels`` lists ``(metric, y label)``;
    ``bounds[metric] = (value, label)`` draws a dashed horizontal line; ``task[key]`` is the per-seed
    task performance ``[seeds]`` for the last panel; ``ranges[metric] = (low, high)`` overrides
    :func:`metric_range` (e.g. the episode length's time limit). The CSV has one row per (panel, key,
    iteration): ``mean``, ``ci_low``, ``ci_high`` (95%, t-based, not clipped), ``n`` (seeds with a value) and the
    per-seed values; the task panel uses ``iteration = final``; bound lines are rows with ``algo = bound``.
    ``styles[key] = (colour, label)`` draws a curve key other than an algorithm's (default: :func:`color` and
    :func:`label` of the key).
    """
    style = _styler(styles)
    bounds = dict(bounds or {})
    metrics = [m for m, _ in panels]
    seeds = _check_curves(curves, metrics)
    if task is not None:
        seeds = max([seeds] + [np.asarray(v).shape[0] for v in task.values()])
    n_panels = len(panels) + (task is not None)
    fig = Figure(figsize=(4.6 * n_panels, 4.4), layout="constrained")
    axes = fig.subplots(1, n_panels, squeeze=False)[0]
    header = ["panel", "metric", "algo", "iteration", "mean", "ci_low", "ci_high", "n",
              *(f"seed_{s}" for s in range(seeds))]
    rows: list[list[Any]] = []
    letters = "abcdefgh"
    legend: dict[str, Any] = {}
    curve_seeds = max(np.asarray(per[m]).shape[0] for per in curves.values() for m in metrics)
    lines = curve_seeds <= SEED_LINES
    seed_cols = _seed_columns(seeds)
    for p, (metric, ylabel) in enumerate(panels):
        series = {key: np.asarray(per[metric], dtype=np.float64) for key, per in curves.items()}
        drawn = curve_panel(axes[p], f"({letters[p]}) {ylabel}", ylabel, series, style, metric_range(metric, ranges),
                            lines, bounds.get(metric))
        legend.update({k: v for k, v in drawn.items() if k not in legend})
        rows += _series_rows(letters[p], metric, series, seed_cols)
        if metric in bounds:
            rows.append([letters[p], metric, "bound", "", float(bounds[metric][0]), "", "", "", *([""] * seeds)])
    if task is not None:
        rows += _task_panel(axes[len(panels)], letters[len(panels)], task, task_label, style, seed_cols)
    fig.suptitle(f"{title}\n{convention(curve_seeds)}", fontsize=11)
    figure_legend(fig, legend)
    write_csv(csv_path, header, rows)
    save_png(fig, png)
    return fig


def _series_rows(letter: str, metric: str, series: Mapping[str, np.ndarray],
                 seed_cols: Callable[[np.ndarray], list[float]],
                 steps: Mapping[str, np.ndarray] | None = None) -> list[list[Any]]:
    """A panel's CSV rows: per key and iteration the mean, its 95% interval, the seeds with a value and each
    seed's value (with ``steps``, the iteration's env steps after the iteration)."""
    rows = []
    for key, y in series.items():
        mean, lo, hi, n = mean_ci(y, axis=0)
        for i in range(y.shape[1]):
            at = [] if steps is None else [int(steps[key][i])]
            rows.append([letter, metric, key, i + 1, *at, mean[i], lo[i], hi[i], int(n[i]), *seed_cols(y[:, i])])
    return rows


def curve_rows(png: str | Path, csv_path: str | Path, title: str,
               groups: Sequence[tuple[str, Sequence[str]]], curves: Mapping[str, Mapping[str, np.ndarray]],
               panels: Sequence[tuple[str, str]], steps: Mapping[str, float], *,
               bounds: Mapping[str, tuple[float, str]] | None = None,
               styles: Mapping[str, tuple[str, str]] | None = None,
               ranges: Mapping[str, tuple[float, float]] | None = None) -> Figure:
    """:func:`learning_curves`' panels, one row per group (``groups``: ``(row title, curve keys)``), each row
    with its own legend below it, against env steps per seed: ``steps[key]`` is a run's env steps per iteration
    (its envs x steps), so iteration i is at ``i * steps[key]`` and runs of other batch sizes or lengths align at
    the same budget, which an iteration axis hides. A group's first key is its reference (the defaults): drawn
    last, on top of the others, and first in its legend. Each row spans its own runs' budgets. Returns the drawn
    figure.

    The CSV is :func:`learning_curves`' with an ``env_steps`` column after ``iteration``; bound lines are rows
    with ``algo = bound`` in each row's panels.
    """
    style = _styler(styles)
    bounds = dict(bounds or {})
    metrics = [m for m, _ in panels]
    seeds = _check_curves(curves, metrics)
    missing = [k for _, keys in groups for k in keys if k not in curves or k not in steps]
    if missing or not groups:
        raise ValueError(f"every group's keys need curves and steps; missing: {', '.join(missing) or 'every group'}")
    lines = seeds <= SEED_LINES
    fig = Figure(figsize=(4.6 * len(panels), 4.2 * len(groups)), layout="constrained")
    subfigs = fig.subfigures(len(groups), 1, squeeze=False)[:, 0]
    header = ["panel", "metric", "algo", "iteration", "env_steps", "mean", "ci_low", "ci_high", "n",
              *(f"seed_{s}" for s in range(seeds))]
    rows: list[list[Any]] = []
    letters = "abcdefghijklmnopqrstuvwxyz"
    seed_cols = _seed_columns(seeds)
    for g, ((row_title, keys), sub) in enumerate(zip(groups, subfigs, strict=True)):
        row_axes = sub.subplots(1, len(panels), squeeze=False)[0]
        legend: dict[str, Any] = {style(k)[1]: None for k in keys}  # the group's order, whatever the drawing's
        for p, (metric, ylabel) in enumerate(panels):
            letter = letters[g * len(panels) + p]
            series = {k: np.asarray(curves[k][metric], dtype=np.float64) for k in (*keys[1:], keys[0])}
            at = {k: steps[k] * np.arange(1, series[k].shape[1] + 1) for k in keys}
            drawn = curve_panel(row_axes[p], f"({letter}) {ylabel}", ylabel, series, style,
                                metric_range(metric, ranges), lines, bounds.get(metric),
                                x={k: v / 1e6 for k, v in at.items()}, xlabel="env steps per seed (millions)")
            legend.update({k: v for k, v in drawn.items() if legend.get(k) is None})
            rows += _series_rows(letter, metric, {k: series[k] for k in keys}, seed_cols, at)
            if metric in bounds:
                rows.append([letter, metric, "bound", "", "", float(bounds[metric][0]), "", "", "", *([""] * seeds)])
        sub.suptitle(row_title, fontsize=10)
        figure_legend(sub, legend)
    fig.suptitle(f"{title}\n{convention(seeds)}", fontsize=11)
    write_csv(csv_path, header, rows)
    save_png(fig, png)
    return fig


def convention(seeds: int) -> str:
    """What a curve figure with ``seeds`` seeds draws (its subtitle)."""
    return ("lines: each seed" if seeds <= SEED_LINES else
            f"lines: mean over {seeds} seeds; bands: 95% t-interval of the mean")


def curve_panel(ax: Any, title: str, ylabel: str, series: Mapping[str, np.ndarray],
                style: Callable[[str], tuple[str, str]], value_range: tuple[float, float], lines: bool,
                bound: tuple[float, str] | None = None, x: Mapping[str, np.ndarray] | None = None,
                xlabel: str = "iteration") -> dict[str, Any]:
    """One panel of curves in the module's style: ``series[key]`` is ``[seeds, iterations]`` (iteration 1
    first), each seed's line (``lines``) or the mean and its band clipped to ``value_range``; a dashed ``bound``
    ``(value, label)``; ``x[key]``, the x of each iteration (default: the iteration, on an integer axis).
    Returns the legend's handles by label."""
    low, high = value_range
    first, last = np.inf, -np.inf
    handles: dict[str, Any] = {}
    for key, y in series.items():
        mean, lo, hi, n = mean_ci(y, axis=0)
        it = np.arange(1, y.shape[1] + 1) if x is None else np.asarray(x[key], np.float64)
        c, name = style(key)
        if lines:
            for s in range(y.shape[0]):
                h = _plot_finite(ax, it, y[s], color=c, lw=1.1, alpha=0.85)
        else:
            f = n > 0
            h = _plot_finite(ax, it, mean, color=c, lw=1.6)
            ax.fill_between(it[f], np.clip(lo[f], low, high), np.clip(hi[f], low, high), color=c, alpha=0.2, lw=0)
        handles.setdefault(name, h)
        finite_it = it[np.isfinite(y).any(axis=0)]
        if finite_it.size:
            first, last = min(first, finite_it[0]), max(last, finite_it[-1])
    if bound is not None:
        handles.setdefault(bound[1], ax.axhline(bound[0], color="k", ls="--", lw=1.0))
    if low == 0.0 and high == 1.0:
        ax.set_ylim(-0.03, 1.03)
    if np.isfinite(first):
        ax.set_xlim(first, max(last, first + 1))
    if x is None:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return handles


def figure_legend(fig: Figure | SubFigure, handles: Mapping[str, Any]) -> None:
    """One legend for the figure (or a full-width row of it), below its panels (outside every axes), as many
    columns as fit its width."""
    labels = list(handles)
    width = max(len(t) for t in labels) * 4.8 + 36.0  # points per entry at fontsize 8
    ncols = int(max(1, min(len(labels), fig.figure.get_figwidth() * 72 // width)))
    fig.legend([handles[k] for k in labels], labels, loc="outside lower center", ncols=ncols, fontsize=8)


def _task_panel(ax: Any, letter: str, task: Mapping[str, np.ndarray], task_label: str,
                style: Callable[[str], tuple[str, str]], seed_cols: Callable[[np.ndarray], list[float]]
                ) -> list[list[Any]]:
    """The task-performance panel of :func:`learning_curves`: every seed's value and the mean with its 95% CI
    per curve key; returns its CSV rows."""
    rows = []
    for j, (algo, values) in enumerate(task.items()):
        v = np.asarray(values, dtype=np.float64)
        mean, lo, hi, n = mean_ci(v[:, None], axis=0)
        jitter = np.linspace(-0.12, 0.12, max(len(v), 1))
        ax.scatter(j + jitter[: len(v)], v, color=style(algo)[0], s=14, alpha=0.6)
        ax.errorbar([j + 0.3], [mean[0]], yerr=[[mean[0] - lo[0]], [hi[0] - mean[0]]], fmt="o",
                    color=style(algo)[0], capsize=4)
        rows.append([letter, "task_return", algo, "final", mean[0], lo[0], hi[0], int(n[0]), *seed_cols(v)])
    ax.set_xticks(range(len(task)), [style(a)[1] for a in task])
    ax.set_xlim(-0.6, len(task) - 0.4)
    ax.set_ylabel(task_label)
    ax.set_title(f"({letter}) {task_label}")
    ax.grid(alpha=0.3, axis="y")
    return rows


def draw_regions(ax: Any, regions: Any, *, goal: Sequence[float] | None = None, goal_radius: float = 0.5,
                 bound: float = 5.0) -> None:
    """Unsafe circles and rectangles (``envs_jax.geometry.Regions``, as arrays), the goal disc, bounds."""
    for (cx, cy), r in zip(np.asarray(regions.circle_centers), np.asarray(regions.circle_radii), strict=True):
        ax.add_patch(Circle((float(cx), float(cy)), float(r), color="#8fb8de", alpha=0.6, lw=0))
    for lo, hi in zip(np.asarray(regions.rect_lows), np.asarray(regions.rect_highs), strict=True):
        ax.add_patch(Rectangle((float(lo[0]), float(lo[1])), float(hi[0] - lo[0]), float(hi[1] - lo[1]),
                               color="#8fb8de", alpha=0.6, lw=0))
    if goal is not None:
        ax.add_patch(Circle((float(goal[0]), float(goal[1])), goal_radius, fill=False, color="green", lw=1.5))
    # the world's edge drawn, and a margin beyond it, so that paths along the edge and the goal disc are not clipped
    ax.add_patch(Rectangle((-bound, -bound), 2 * bound, 2 * bound, fill=False, color="0.4", lw=0.8))
    margin = 0.04 * 2 * bound
    ax.set_xlim(-bound - margin, bound + margin)
    ax.set_ylim(-bound - margin, bound + margin)
    ax.set_aspect("equal")


def vector_fields(png: str | Path, csv_path: str | Path, title: str, panels: Sequence[Mapping[str, Any]]) -> None:
    """Figure 2: one panel per entry of ``panels``, each a mapping with ``title``, ``algo``,
    ``regions`` (a ``Regions``), ``goal``, ``goal_radius``, ``bound``, ``start``, the field ``X, Y, U, V``
    (``[n, n]``, the mean action of seed 0) and ``trajectories`` ``[seeds, T + 1, 2]`` with ``reached``
    ``[seeds, T + 1]`` (positions reached before the episode ended). Seed 0's path is drawn bold.

    CSV rows: ``panel, kind (field|trajectory), seed, index, x, y, u, v`` (u, v empty for trajectories;
    trajectory rows only for reached positions).
    """
    if not panels:
        raise ValueError("panels must not be empty")
    cols = 2 if len(panels) > 1 else 1
    nrows = (len(panels) + cols - 1) // cols
    fig = Figure(figsize=(5.0 * cols, 5.0 * nrows + 0.8), layout="constrained")
    axes = fig.subplots(nrows, cols, squeeze=False).ravel()
    rows: list[list[Any]] = []
    letters = "abcdefgh"
    for p, panel in enumerate(panels):
        ax = axes[p]
        draw_regions(ax, panel["regions"], goal=panel["goal"], goal_radius=float(panel["goal_radius"]),
                     bound=float(panel["bound"]))
        X, Y, U, V = (np.asarray(panel[k], dtype=np.float64) for k in ("X", "Y", "U", "V"))
        ax.quiver(X, Y, U, V, color="0.35", angles="xy", scale_units="xy", scale=2.2, width=0.003)
        for idx, (x, y, u, v) in enumerate(zip(X.ravel(), Y.ravel(), U.ravel(), V.ravel(), strict=True)):
            rows.append([letters[p], "field", 0, idx, float(x), float(y), float(u), float(v)])
        traj = np.asarray(panel["trajectories"], dtype=np.float64)
        reached = np.asarray(panel["reached"], dtype=bool)
        for s in range(traj.shape[0]):
            path = traj[s][reached[s]]
            ax.plot(path[:, 0], path[:, 1], color=color(panel["algo"]), lw=2.2 if s == 0 else 0.8,
                    alpha=1.0 if s == 0 else 0.45, zorder=3 if s == 0 else 2)
            for idx, (x, y) in enumerate(path):
                rows.append([letters[p], "trajectory", s, idx, float(x), float(y), "", ""])
        start = np.asarray(panel["start"], dtype=np.float64)
        ax.plot([start[0]], [start[1]], "ko", ms=5)
        ax.set_title(f"({letters[p]}) {panel['title']}")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    fig.suptitle(title)
    key = {"unsafe region": Rectangle((0, 0), 1, 1, color="#8fb8de", alpha=0.6, lw=0),
           "goal": Line2D([], [], color="green", marker="o", ls="", mfc="none", ms=9),
           "start": Line2D([], [], color="k", marker="o", ls="", ms=5),
           "mean action of seed 0": Line2D([], [], color="0.35", marker=r"$\rightarrow$", ls="", ms=10)}
    for algo in dict.fromkeys(panel["algo"] for panel in panels):
        key[f"{label(algo)}: seed 0's path"] = Line2D([], [], color=color(algo), lw=2.2)
        key[f"{label(algo)}: the other seeds'"] = Line2D([], [], color=color(algo), lw=0.8, alpha=0.45)
    figure_legend(fig, key)
    write_csv(csv_path, ["panel", "kind", "seed", "index", "x", "y", "u", "v"], rows)
    save_png(fig, png)
