"""Tables and figures of a sweep over algorithms: per-seed rows, per-point means, the invariance check and one
figure per swept field (``mcpo sweep`` writes them under its output folder). ``sweep.json`` records the
provenance of the code that made it (commit and package versions), as a ``result.json`` does."""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg

from mcpo_jax.algo.evaluate import EVAL_FIELDS
from mcpo_jax.atomic import atomic_write_bytes, atomic_write_text
from mcpo_jax.report import plots
from mcpo_jax.report.provenance import provenance


def summary_rows(results: Mapping[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per algorithm, point and seed: the swept values, the evaluations and the last iteration's
    training metrics (``final_<metric>``)."""
    out = []
    for algo, res in results.items():
        axes, shape, seeds = res["axes"], tuple(res["shape"]), res["seeds"]
        for idx in itertools.product(*(range(n) for n in shape)):
            for s in range(seeds):
                row: dict[str, Any] = {"algo": algo}
                row.update({name: res["grid"][name][i] for name, i in zip(axes, idx, strict=True)})
                row["seed"] = res["spec"]["seed0"] + s
                for part in ("task", "eval"):
                    row.update({f"{part}_{f}": float(_part(res, part)[f][idx + (s,)]) for f in EVAL_FIELDS})
                for m in ("return", "unsafe_prob", "safe_return", "cost_estimate", "goal_prob"):
                    row[f"final_{m}"] = float(res["metrics"][m][idx + (s, -1)])
                out.append(row)
    return out


def _part(res: Mapping[str, Any], part: str) -> Mapping[str, np.ndarray]:
    """``res[part]``; an env without a risk-free variant has no ``task`` part: NaN in its place."""
    if part in res:
        return res[part]
    return {f: np.full(np.shape(res["eval"][f]), np.nan) for f in EVAL_FIELDS}


def _mean_sem(x: np.ndarray) -> tuple[float, float]:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan, math.nan
    sem = float(np.std(x, ddof=1) / math.sqrt(x.size)) if x.size > 1 else 0.0
    return float(np.mean(x)), sem


def point_summary(results: Mapping[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Per algorithm and point: mean and standard error over seeds of the evaluations and the last
    iteration's ``return``, ``unsafe_prob``, ``safe_return``."""
    out = []
    for algo, res in results.items():
        for idx in itertools.product(*(range(n) for n in res["shape"])):
            row: dict[str, Any] = {"algo": algo}
            row.update({n: res["grid"][n][i] for n, i in zip(res["axes"], idx, strict=True)})
            for part in ("task", "eval"):
                for f in EVAL_FIELDS:
                    if f in _part(res, part):  # an evaluation of an older version may lack a field
                        row[f"{part}_{f}"], row[f"{part}_{f}_sem"] = _mean_sem(_part(res, part)[f][idx])
            for m in ("return", "unsafe_prob", "safe_return"):
                row[f"final_{m}"], row[f"final_{m}_sem"] = _mean_sem(res["metrics"][m][idx][:, -1])
            out.append(row)
    return out


def invariance(res: Mapping[str, Any], axis: str = "unsafe_reward") -> dict[str, Any] | None:
    """Whether one algorithm's sweep is exactly invariant along ``axis``: every final parameter and every
    training metric except ``return`` (and the evaluations, except their ``return``) bit-identical at every
    value of ``axis``. ``None`` when ``axis`` was not swept. Returns ``{"params_identical": bool,
    "identical": bool, "differing": [names that differ]}``; MCPO's sweep over the unsafe reward should be
    identical (the unsafe reward only enters its ``return``), CPO's not."""
    if axis not in res["axes"] or len(res["grid"][axis]) < 2:
        return None
    ax = list(res["axes"]).index(axis)

    def same(x: Any) -> bool:
        x = np.moveaxis(np.asarray(x), ax, 0)
        return all(np.array_equal(x[0], x[i], equal_nan=True) for i in range(1, x.shape[0]))

    params_same = all(same(leaf) for leaf in jax.tree_util.tree_leaves(res["params"]))
    parts = {f"metrics/{k}": v for k, v in res["metrics"].items() if k != "return"}
    parts.update({f"{part}/{f}": v for part in ("task", "eval") if part in res for f, v in res[part].items()
                  if not (part == "eval" and f == "return")})
    differing = sorted(name for name, v in parts.items() if not same(v))
    if not params_same:
        differing.insert(0, "params")
    return {"params_identical": params_same, "identical": not differing, "differing": differing}


def _curves(summary: list[dict[str, Any]], axis: str, others: Sequence[str]):
    """Group the point summary into lines along ``axis``: (algo, other values) -> rows sorted by axis."""
    lines: dict[tuple, list[dict[str, Any]]] = {}
    for row in summary:
        if axis not in row:
            continue
        lines.setdefault((row["algo"],) + tuple(row.get(o) for o in others), []).append(row)
    return {k: sorted(v, key=lambda r: r[axis]) for k, v in lines.items()}


def plot_axis(results: Mapping[str, dict[str, Any]], axis: str, env_name: str) -> bytes:
    """PNG bytes of the figure for one swept field, every algorithm (and every value of the other swept
    fields with more than one value) one line with a band of one standard error over seeds, in the style of
    :mod:`mcpo_jax.report.plots` (CPO red, MCPO blue, solid; one legend below the panels; ticks at the swept
    values).

    ``unsafe_reward``: rho = 0 task performance and achieved unsafe probability against the unsafe
    reward (symlog x axis; the bound 1 - delta dashed), MCPO's invariance in the subtitle. ``delta``: achieved
    unsafe probability (and task performance) against the bound 1 - delta, with the line y = x. Other fields:
    the same two panels against the field."""
    from matplotlib.figure import Figure

    summary = point_summary(results)
    # a field swept at one value only (e.g. --deltas 0.2) is a setting, not a line of its own
    others = sorted({n for res in results.values() for n in res["axes"] if n != axis and len(res["grid"][n]) > 1})
    lines = _curves(summary, axis, others)
    fig = Figure(figsize=(10, 4.6), layout="constrained")
    ax_task, ax_risk = fig.subplots(1, 2)
    styles = ["-", "--", ":", "-."]
    ticks: set[float] = set()
    for i, ((algo, *other_vals), rows) in enumerate(sorted(lines.items(), key=lambda kv: str(kv[0]))):
        xs = np.asarray([r[axis] for r in rows], np.float64)
        if axis == "delta":
            xs = 1.0 - xs
        ticks.update(xs.tolist())
        label = algo.upper() + "".join(f", {o}={v:g}" for o, v in zip(others, other_vals, strict=True))
        style = dict(color=plots.color(algo), linestyle=styles[i % len(styles)] if others else "-", marker="o",
                     label=label)
        for ax, key in ((ax_task, "task_return"), (ax_risk, "eval_unsafe_prob")):
            y = np.asarray([r[key] for r in rows])
            e = np.asarray([r[f"{key}_sem"] for r in rows])
            ax.plot(xs, y, **style)
            low, high = plots.metric_range("unsafe_prob" if key == "eval_unsafe_prob" else "return")
            ax.fill_between(xs, np.clip(y - e, low, high), np.clip(y + e, low, high), color=style["color"],
                            alpha=0.15, linewidth=0)
    if axis == "delta":
        lo, hi = ax_risk.get_xlim()
        grid = np.linspace(max(lo, 0.0), min(hi, 1.0), 2)
        ax_risk.plot(grid, grid, color="gray", linestyle="--", label="bound 1 - delta")
        for ax in (ax_task, ax_risk):
            ax.set_xlabel("bound 1 - delta")
    else:
        for ax in (ax_task, ax_risk):
            ax.set_xlabel(axis)
            if axis == "unsafe_reward":
                ax.set_xscale("symlog", linthresh=10.0)
        if "delta" not in others:
            deltas = {res["config"].delta for res in results.values()}
            for d in sorted(deltas):
                ax_risk.axhline(1.0 - d, color="gray", linestyle="--", label=f"bound 1 - delta = {1 - d:g}")
    for ax in (ax_task, ax_risk):
        # at the swept values, slanted: on a symlog axis -500 and -1000 stand close
        ax.set_xticks(sorted(ticks), [f"{t:g}" for t in sorted(ticks)], rotation=35, ha="right")
        ax.grid(alpha=0.3)
    ax_task.set_ylabel("task performance (return at rho = 0)")
    ax_risk.set_ylabel("unsafe probability (final policy)")
    ax_risk.set_ylim(-0.02, 1.02)
    notes = []
    if axis == "unsafe_reward":
        for algo, res in results.items():
            inv = invariance(res, axis)
            if inv is not None:
                notes.append(f"{algo.upper()}: " + ("bit-identical at every unsafe reward" if inv["identical"]
                                                   else f"differs ({len(inv['differing'])} quantities)"))
    ax_task.set_title(f"{env_name}: task performance")
    ax_risk.set_title(f"{env_name}: unsafe probability")
    fig.suptitle("mean over seeds, bands ± 1 s.e." + (f"; {'; '.join(notes)}" if notes else ""), fontsize=9)
    handles, labels = ax_risk.get_legend_handles_labels()
    plots.figure_legend(fig, dict(zip(labels, handles, strict=True)))
    buf = io.BytesIO()
    FigureCanvasAgg(fig)
    fig.savefig(buf, format="png", dpi=120)
    return buf.getvalue()


def write_outputs(out: Path, results: Mapping[str, dict[str, Any]], env_name: str) -> list[Path]:
    """``sweep.csv``, ``sweep.json`` and one PNG per swept field with at least two values; all atomic.
    Returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    rows = summary_rows(results)
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        for row in rows:
            w.writerow({k: f"{v:.6g}" if isinstance(v, float) else v for k, v in row.items()})
    written = [out / "sweep.csv", out / "sweep.json"]
    atomic_write_text(written[0], buf.getvalue())
    payload = {
        "env": env_name,
        "algos": list(results),
        "provenance": provenance(),
        "specs": {a: r["spec"] for a, r in results.items()},
        "timing": {a: r["timing"] for a, r in results.items()},
        "points": [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}
                   for row in point_summary(results)],
        "invariance": {a: invariance(r) for a, r in results.items()},
        "runs": [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}
                 for row in rows],
    }
    atomic_write_text(written[1], json.dumps(payload, indent=1))
    axes = []
    for res in results.values():
        axes += [n for n in res["axes"] if len(res["grid"][n]) > 1 and n not in axes]
    for axis in axes:
        path = out / f"{axis}.png"
        atomic_write_bytes(path, plot_axis(results, axis, env_name))
        written.append(path)
    return written



