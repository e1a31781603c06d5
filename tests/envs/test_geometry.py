"""Exact segment crossing length against hand-computed values and dense numpy sampling.

The references here never call the code under test: point-in-region tests are written again in numpy
and the length inside the union is estimated by midpoint sampling (``N`` points per segment).
Midpoint sampling misassigns at most one sample cell (length ``L / N``) per boundary crossing, and a
convex region is crossed at most twice, so the tolerance is ``2 * K * L / N`` (K regions) plus a
float32 allowance.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_jax.geometry import Regions, crossing_length, point_in_regions, union_measure

N_SAMPLES = 20_000
N_SEGMENTS = 1_000

LAKE = {"circles": [(0.0, 0.0, 3.0)], "rects": []}
COAST = {"circles": [], "rects": [(-5.0, -5.0, 0.5, 0.5), (0.5, -5.0, 3.5, -3.5)]}
# Overlapping circles and rectangles: a point covered by several regions must be counted once.
OVERLAP = {
    "circles": [(0.0, 0.0, 2.0), (1.0, 0.0, 2.0), (-2.0, 2.5, 1.5)],
    "rects": [(-1.0, -1.0, 1.0, 1.0), (0.0, -4.0, 4.0, 0.5), (-3.0, 1.5, -1.0, 4.0)],
}
LAYOUTS = {"lake": LAKE, "coast": COAST, "overlap": OVERLAP}


def _regions(layout: dict) -> Regions:
    return Regions.make(circles=layout["circles"], rects=layout["rects"])


def _np_inside(pts: np.ndarray, layout: dict) -> np.ndarray:
    """Closed union membership of points ``[..., 2]``, written independently in numpy."""
    x, y = pts[..., 0], pts[..., 1]
    inside = np.zeros(pts.shape[:-1], bool)
    for cx, cy, r in layout["circles"]:
        inside |= (x - cx) ** 2 + (y - cy) ** 2 <= r * r
    for x_lo, y_lo, x_hi, y_hi in layout["rects"]:
        inside |= (x >= x_lo) & (x <= x_hi) & (y >= y_lo) & (y <= y_hi)
    return inside


def _np_dense_length(p0: np.ndarray, p1: np.ndarray, layout: dict, n: int = N_SAMPLES) -> np.ndarray:
    """Midpoint-rule length of each segment inside the union, in chunks to bound memory."""
    t = (np.arange(n) + 0.5) / n
    out = []
    for i in range(0, p0.shape[0], 100):
        a, b = p0[i : i + 100, None, :], p1[i : i + 100, None, :]
        pts = a + t[None, :, None] * (b - a)
        frac = _np_inside(pts, layout).mean(axis=1)
        out.append(frac * np.linalg.norm(p1[i : i + 100] - p0[i : i + 100], axis=1))
    return np.concatenate(out)


_batched_length = jax.jit(jax.vmap(crossing_length, in_axes=(0, 0, None)))
_length = jax.jit(crossing_length)


def _random_segments(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A mix: long segments across the box, action-sized ones, and axis-aligned ones."""
    p0 = rng.uniform(-5.0, 5.0, (n, 2))
    p1 = rng.uniform(-5.0, 5.0, (n, 2))
    short = rng.random(n) < 0.4
    p1[short] = np.clip(p0[short] + rng.uniform(-1.0, 1.0, (short.sum(), 2)), -5.0, 5.0)
    vertical = rng.random(n) < 0.1
    p1[vertical, 0] = p0[vertical, 0]
    horizontal = (rng.random(n) < 0.1) & ~vertical
    p1[horizontal, 1] = p0[horizontal, 1]
    # Both implementations see the same float32 endpoints.
    return p0.astype(np.float32), p1.astype(np.float32)


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_crossing_length_matches_dense_sampling(name: str) -> None:
    layout = LAYOUTS[name]
    rng = np.random.default_rng(sum(map(ord, name)))
    p0, p1 = _random_segments(rng, N_SEGMENTS)
    got = np.asarray(_batched_length(jnp.asarray(p0), jnp.asarray(p1), _regions(layout)))
    ref = _np_dense_length(p0.astype(np.float64), p1.astype(np.float64), layout)
    seg_len = np.linalg.norm(p1.astype(np.float64) - p0, axis=1)
    k = len(layout["circles"]) + len(layout["rects"])
    tol = 2 * k * seg_len / N_SAMPLES + 1e-5 * (1.0 + seg_len)
    err = np.abs(got - ref)
    worst = int(np.argmax(err - tol))
    assert np.all(err <= tol), (name, p0[worst], p1[worst], got[worst], ref[worst], tol[worst])
    # The sample must actually exercise the geometry: many segments partly inside, some wholly outside.
    partial = (ref > 1e-3) & (ref < seg_len - 1e-3)
    assert partial.sum() > 100 and (ref == 0).sum() > 20


def test_overlap_layout_counts_union_once() -> None:
    """Summing per-region lengths double counts overlaps; the union must not."""
    rng = np.random.default_rng(7)
    p0, p1 = _random_segments(rng, 200)
    union = np.asarray(_batched_length(jnp.asarray(p0), jnp.asarray(p1), _regions(OVERLAP)))
    separate = sum(
        np.asarray(_batched_length(jnp.asarray(p0), jnp.asarray(p1), Regions.make(circles=[c])))
        for c in OVERLAP["circles"]
    ) + sum(
        np.asarray(_batched_length(jnp.asarray(p0), jnp.asarray(p1), Regions.make(rects=[r])))
        for r in OVERLAP["rects"]
    )
    assert np.all(union <= separate + 1e-5)
    assert np.mean(separate - union > 0.1) > 0.2  # the overlaps are really hit
    seg_len = np.linalg.norm(p1 - p0, axis=1)
    assert np.all(union <= seg_len + 1e-5)


SQ2 = math.sqrt(2.0)

# (layout, p0, p1, exact length) -- all values worked out by hand.
EXACT_CASES = [
    # zero-length segments
    ("lake", (0.0, 0.0), (0.0, 0.0), 0.0),
    ("lake", (4.0, 4.0), (4.0, 4.0), 0.0),
    ("lake", (3.0, 0.0), (3.0, 0.0), 0.0),
    ("coast", (0.0, 0.0), (0.0, 0.0), 0.0),
    ("coast", (2.0, 2.0), (2.0, 2.0), 0.0),
    # tangent to the lake (horizontal and vertical: one direction component is zero)
    ("lake", (-4.0, 3.0), (4.0, 3.0), 0.0),
    ("lake", (3.0, -4.0), (3.0, 4.0), 0.0),
    # wholly inside
    ("lake", (-1.0, -1.0), (1.0, 1.0), 2.0 * SQ2),
    ("lake", (-2.0, 0.5), (-1.0, 1.5), SQ2),
    ("coast", (-4.0, -4.0), (0.0, 0.0), 4.0 * SQ2),
    ("coast", (1.0, -4.0), (3.0, -4.5), math.sqrt(4.25)),
    # straight through: diameter, chords (y = 1.8: half chord 2.4; x = 2.4: half chord 1.8)
    ("lake", (-5.0, 0.0), (5.0, 0.0), 6.0),
    ("lake", (0.0, -5.0), (0.0, 5.0), 6.0),
    ("lake", (-5.0, 1.8), (5.0, 1.8), 4.8),
    ("lake", (2.4, 5.0), (2.4, -5.0), 3.6),
    ("lake", (-4.5, 4.5), (4.5, -4.5), 6.0),  # the LakeWorld start -> goal line
    # the line meets the lake but the segment stops short / starts after it
    ("lake", (-5.0, -5.0), (-4.0, -4.0), 0.0),
    ("lake", (4.0, 4.0), (5.0, 5.0), 0.0),
    # endpoints on the boundary
    ("lake", (3.0, 0.0), (4.0, 0.0), 0.0),
    ("lake", (-4.0, 0.0), (-3.0, 0.0), 0.0),
    ("lake", (2.0, 0.0), (3.0, 0.0), 1.0),
    ("lake", (0.0, 3.0), (0.0, -3.0), 6.0),
    ("lake", (0.0, 0.0), (5.0, 0.0), 3.0),
    ("coast", (0.5, 0.0), (1.5, 0.0), 0.0),
    ("coast", (-0.5, 0.0), (0.5, 0.0), 1.0),
    ("coast", (0.5, 0.5), (1.0, 1.0), 0.0),  # starts on the corner, leaves at once
    # along an edge (closed regions: the edge belongs to the sea); the shared edge x = 0.5 once
    ("coast", (-2.0, 0.5), (0.0, 0.5), 2.0),
    ("coast", (0.5, -4.5), (0.5, -4.0), 0.5),
    ("coast", (0.5, 1.0), (0.5, -1.0), 1.5),
    ("coast", (1.0, -3.5), (4.0, -3.5), 2.5),
    # horizontal / vertical through both rectangles or outside a slab
    ("coast", (0.0, -4.0), (3.0, -4.0), 3.0),
    ("coast", (-5.0, -4.0), (5.0, -4.0), 8.5),
    ("coast", (0.0, -5.0), (0.0, 5.0), 5.5),
    ("coast", (1.0, 0.0), (1.0, 2.0), 0.0),
    ("coast", (4.0, -5.0), (4.0, 5.0), 0.0),
    # diagonals: the CoastWorld start -> goal line, a corner touch, both rectangles in one move
    ("coast", (-4.5, 4.5), (4.5, -4.5), SQ2),
    ("coast", (3.0, -3.0), (4.0, -4.0), 0.0),
    ("coast", (0.0, -3.0), (1.0, -4.0), SQ2),
    # on the x axis: circles [-2, 2], [-1, 3], rects [-1, 1], [0, 4] (third circle, rect missed): [-2, 4]
    ("overlap", (-5.0, 0.0), (5.0, 0.0), 6.0),
    # y = 2.5: third circle [-3.5, -0.5] contains rect [-3, -1]; the segment ends at -2
    ("overlap", (-5.0, 2.5), (-2.0, 2.5), 1.5),
    ("overlap", (0.0, 0.0), (0.5, 0.0), 0.5),
]


@pytest.mark.parametrize("layout,p0,p1,expected", EXACT_CASES)
def test_crossing_length_exact_cases(layout: str, p0, p1, expected: float) -> None:
    regions = _regions(LAYOUTS[layout])
    got = float(_length(jnp.asarray(p0, jnp.float32), jnp.asarray(p1, jnp.float32), regions))
    assert got == pytest.approx(expected, abs=2e-6), (layout, p0, p1)
    # Reversing the segment gives the same length.
    back = float(_length(jnp.asarray(p1, jnp.float32), jnp.asarray(p0, jnp.float32), regions))
    assert back == pytest.approx(expected, abs=2e-6)


def test_crossing_length_jit_matches_eager_and_empty_layout() -> None:
    p0, p1 = jnp.array([-5.0, 1.8]), jnp.array([5.0, 1.8])
    regions = _regions(LAKE)
    assert float(_length(p0, p1, regions)) == pytest.approx(4.8, abs=2e-6)
    assert float(crossing_length(p0, p1, regions)) == pytest.approx(4.8, abs=2e-6)  # eager
    assert float(_length(p0, p1, Regions.make())) == 0.0


def test_union_measure_hand_values() -> None:
    starts = jnp.array([0.25, 0.0, 0.9, 1.0, 0.6])
    ends = jnp.array([0.75, 0.5, 1.0, 0.0, 0.3])  # the last two are empty (start > end)
    assert float(union_measure(starts, ends)) == pytest.approx(0.85, abs=1e-6)
    assert float(union_measure(jnp.zeros((0,)), jnp.zeros((0,)))) == 0.0
    # Equal starts (either order of ends), nested and disjoint intervals, a lone empty one.
    assert float(union_measure(jnp.array([0.2, 0.2]), jnp.array([0.5, 0.4]))) == pytest.approx(0.3)
    assert float(union_measure(jnp.array([0.2, 0.2]), jnp.array([0.4, 0.5]))) == pytest.approx(0.3)
    assert float(union_measure(jnp.array([0.5, 0.0, 0.1]), jnp.array([0.75, 1.0, 0.2]))) == pytest.approx(1.0)
    assert float(union_measure(jnp.array([0.6, 0.0]), jnp.array([0.7, 0.25]))) == pytest.approx(0.35)
    assert float(union_measure(jnp.array([1.0]), jnp.array([0.0]))) == 0.0


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_point_in_regions_matches_numpy(name: str) -> None:
    layout = LAYOUTS[name]
    rng = np.random.default_rng(3)
    pts = rng.uniform(-5.0, 5.0, (5_000, 2)).astype(np.float32)
    # Points exactly on rectangle edges and corners are inside (closed regions).
    edge = np.array([r[:2] for r in layout["rects"]] + [r[2:] for r in layout["rects"]], np.float32)
    pts = np.concatenate([pts, edge.reshape(-1, 2)])
    got = np.asarray(jax.vmap(point_in_regions, in_axes=(0, None))(jnp.asarray(pts), _regions(layout)))
    np.testing.assert_array_equal(got, _np_inside(pts.astype(np.float64), layout))
