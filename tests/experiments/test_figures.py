"""Curve figures as a reader sees them (``plots.learning_curves``), drawn from small data with NaN gaps, isolated
points, 2 seeds and long labels: every series has visible marks, the legend covers no axes, every axes keeps a
sensible share of the figure's width, and bands stay within the metric's range. Measured on the laid-out figure
(matplotlib's own extents after a draw), not on the code's inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.collections import PolyCollection
from matplotlib.lines import Line2D

from mcpo_jax.report import plots

PANELS = [("return", "episode return"), ("episode_cost", "episode cost"), ("unsafe_prob", "fall probability")]
LONG = "a run label of about a hundred characters, as the ablation tables write them, far wider than a panel is"


def _data(seeds: int, its: int = 60, every: int = 10) -> dict[str, dict[str, np.ndarray]]:
    """Three runs. ``sparse``: an episode ends every ``every``-th iteration only (NaN between), as on HalfCheetah;
    ``gappy``: NaN gaps with some isolated points; ``dense``: values near the ends of each metric's range, with
    a spread, so that a t-band would leave it."""
    rng = np.random.default_rng(1)
    nan = np.full((seeds, its), np.nan)
    sparse = {m: nan.copy() for m, _ in PANELS}
    for m, _ in PANELS:
        sparse[m][:, every - 1::every] = rng.uniform(0.2, 0.8, size=(seeds, its // every))
    gappy = {m: rng.uniform(0.3, 0.7, size=(seeds, its)) for m, _ in PANELS}
    for m, _ in PANELS:
        gappy[m][:, 5:9] = np.nan
        gappy[m][:, 10:20:2] = np.nan  # 11, 13, ... isolated between NaN
    dense = {"return": rng.normal(size=(seeds, its)),
             "episode_cost": np.abs(rng.normal(0.0, 3.0, size=(seeds, its))),
             "unsafe_prob": np.clip(rng.normal(0.97, 0.05, size=(seeds, its)), 0, 1)}
    return {"sparse": sparse, "gappy": gappy, "mcpo": dense}


def _draw(tmp_path: Path, seeds: int):
    styles = {"sparse": (plots.palette(0), LONG), "gappy": (plots.palette(1), "gappy")}
    fig = plots.learning_curves(tmp_path / "f.png", tmp_path / "f.csv", "a title", _data(seeds), PANELS,
                                bounds={"unsafe_prob": (0.5, "1 - delta = 0.5")}, styles=styles)
    fig.canvas.draw()
    return fig


def _segments(line: Line2D) -> list[int]:
    """Lengths of the runs of finite points a line is drawn through (NaN breaks a matplotlib line)."""
    y = np.asarray(line.get_ydata(), np.float64)
    out, n = [], 0
    for v in y:
        if np.isfinite(v):
            n += 1
        elif n:
            out.append(n)
            n = 0
    return out + ([n] if n else [])


@pytest.mark.parametrize("seeds", [2, 6])
def test_every_series_has_visible_marks(tmp_path: Path, seeds: int) -> None:
    fig = _draw(tmp_path, seeds)
    for ax in fig.axes:
        series = [ln for ln in ax.get_lines() if ln.get_linestyle() != "--"]
        assert len(series) == (3 * seeds if seeds <= plots.SEED_LINES else 3), ax.get_title()
        for ln in series:
            seg = _segments(ln)
            assert seg, f"{ax.get_title()}: a series with no finite point"
            if min(seg) == 1 or len(ln.get_xdata()) == 1:  # a lone point shows only as a marker
                assert ln.get_marker() not in (None, "None", "", " "), f"{ax.get_title()}: an invisible point"


@pytest.mark.parametrize("seeds", [2, 6])
def test_the_legend_covers_no_axes_and_the_axes_keep_their_width(tmp_path: Path, seeds: int) -> None:
    fig = _draw(tmp_path, seeds)
    renderer = fig.canvas.get_renderer()
    legends = fig.legends + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    assert len(legends) == 1 and legends[0] in fig.legends  # one figure-level legend
    box = legends[0].get_window_extent(renderer)
    width = fig.bbox.width
    for ax in fig.axes:
        ab = ax.get_window_extent(renderer)
        assert not box.overlaps(ab), f"the legend covers {ax.get_title()}"
        assert ab.width >= 0.5 * width / len(fig.axes), f"{ax.get_title()} crushed to {ab.width / width:.0%}"
    assert box.x0 >= -1 and box.x1 <= width + 1  # the legend itself fits in the figure
    texts = [t.get_text() for t in legends[0].get_texts()]
    assert LONG not in texts and "sparse" in texts  # a long label gives way to the short key


def test_bands_stay_within_the_metrics_range(tmp_path: Path) -> None:
    fig = _draw(tmp_path, 6)
    ranges = {"return": (-np.inf, np.inf), "episode_cost": (0.0, np.inf), "unsafe_prob": (0.0, 1.0)}
    bands = 0
    for ax, (metric, _) in zip(fig.axes, PANELS, strict=True):
        lo, hi = ranges[metric]
        for coll in ax.collections:
            if isinstance(coll, PolyCollection):
                ys = np.concatenate([p.vertices[:, 1] for p in coll.get_paths()])
                assert ys.min() >= lo - 1e-9 and ys.max() <= hi + 1e-9, metric
                bands += 1
    assert bands == 9  # a band per run and panel with 6 seeds


def test_two_seeds_draw_their_lines_not_a_band(tmp_path: Path) -> None:
    fig = _draw(tmp_path, 2)
    assert not any(isinstance(c, PolyCollection) for ax in fig.axes for c in ax.collections)
    assert "each seed" in fig.get_suptitle()


def test_the_x_axis_starts_where_the_data_start(tmp_path: Path) -> None:
    data = _data(2)
    data = {k: {m: v[:, 9:] * 0 + np.where(np.arange(v.shape[1] - 9) < 20, np.nan, 1.0) for m, v in d.items()}
            for k, d in data.items()}  # the first finite iteration is 21
    fig = plots.learning_curves(tmp_path / "g.png", tmp_path / "g.csv", "t", data, PANELS)
    assert all(ax.get_xlim()[0] == 21 for ax in fig.axes)


def test_rows_by_group_align_runs_on_env_steps_and_keep_their_own_legends(tmp_path: Path) -> None:
    """``plots.curve_rows`` (the diagnosis figure): a row per algorithm, x in env steps, so a run of 4x the envs
    for a quarter of the iterations ends where the defaults end; each row's legend lists only its runs and covers
    no axes; the reference (a group's first key) is drawn on top; the CSV says each iteration's env steps."""
    import csv

    rng = np.random.default_rng(2)
    panels = PANELS[:2]
    curves = {key: {m: rng.uniform(size=(4, its)) for m, _ in panels}
              for key, its in (("cpo", 40), ("cpo-batch-4x", 10), ("cpo-long", 80), ("mcpo", 40), ("mcpo-x", 40))}
    steps = {"cpo": 100.0, "cpo-batch-4x": 400.0, "cpo-long": 100.0, "mcpo": 100.0, "mcpo-x": 100.0}
    groups = [("CPO", ("cpo", "cpo-batch-4x", "cpo-long")), ("MCPO", ("mcpo", "mcpo-x"))]
    fig = plots.curve_rows(tmp_path / "r.png", tmp_path / "r.csv", "t", groups, curves, panels, steps)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    assert len(fig.subfigs) == 2 and not fig.legends
    for sub, (_, keys) in zip(fig.subfigs, groups, strict=True):
        (legend,) = sub.legends
        assert [t.get_text() for t in legend.get_texts()] == [plots.label(keys[0]), *keys[1:]]
        box = legend.get_window_extent(renderer)
        for ax in sub.axes:
            assert not box.overlaps(ax.get_window_extent(renderer)), ax.get_title()
            assert ax.get_xlabel().startswith("env steps")
            drawn = [ln for ln in ax.get_lines() if ln.get_linestyle() != "--"]
            assert drawn[-1].get_color() == plots.color(keys[0])  # the reference on top
            ends = {ln.get_color(): float(np.max(ln.get_xdata())) for ln in drawn}
            assert ends[plots.color(keys[0])] == pytest.approx(40 * 100 / 1e6)
    cpo_ends = sorted(float(np.max(ln.get_xdata())) for ln in fig.subfigs[0].axes[0].get_lines())
    assert cpo_ends == pytest.approx([4e-3, 4e-3, 8e-3])  # the 4x batch ends with the defaults, the long run later
    with open(tmp_path / "r.csv") as f:
        rows = list(csv.DictReader(f))
    last = [r for r in rows if r["algo"] == "cpo-batch-4x" and r["panel"] == "a"][-1]
    assert (last["iteration"], last["env_steps"]) == ("10", "4000")
    assert {r["panel"] for r in rows} == {"a", "b", "c", "d"}
