"""Unsafe regions and the exact length of a segment inside their union.

``D(s, a)`` of paper Section 5.1 is the distance the straight move ``s -> s'`` travels over unsafe
areas. Each region meets the segment ``p(t) = p0 + t (p1 - p0), t in [0, 1]`` in one interval (circles
and rectangles are convex), so the length inside the union is ``|p1 - p0|`` times the measure of the
union of at most K intervals, computed in closed form: in order of start, interval i adds
``max(0, b_i - max(a_i, max_{j<i} b_j))``.

Regions are closed: a point on a boundary is inside, so a segment running along a rectangle's edge
lies wholly inside it (and along an edge shared by two rectangles it is counted once), while a
segment tangent to a circle or touching a corner has length 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array

_EMPTY = (1.0, 0.0)  # an interval with start > end: contributes nothing


@struct.dataclass
class Regions:
    """A union of circles and axis-aligned rectangles.

    ``circle_centers [C, 2]``, ``circle_radii [C]``, ``rect_lows [R, 2]``, ``rect_highs [R, 2]``.
    C or R may be 0. All fields are numeric pytree leaves, so a layout can be vmapped.
    """

    circle_centers: Array
    circle_radii: Array
    rect_lows: Array
    rect_highs: Array

    @staticmethod
    def make(circles=(), rects=()) -> Regions:
        """``circles``: ((cx, cy, r), ...); ``rects``: ((x_lo, y_lo, x_hi, y_hi), ...)."""
        c = jnp.asarray(circles, jnp.float32).reshape(-1, 3)
        r = jnp.asarray(rects, jnp.float32).reshape(-1, 4)
        return Regions(c[:, :2], c[:, 2], r[:, :2], r[:, 2:])


def segment_circle_interval(p0: Array, p1: Array, center: Array, radius: Array) -> tuple[Array, Array]:
    """Parameter interval ``[t_in, t_out]`` (clipped to [0, 1]) of the segment inside a closed disc.

    Returns an empty interval (``t_in > t_out``) when the segment misses the disc. A zero-length
    segment inside the disc gives ``[0, 1]`` (its length is 0 anyway).
    """
    d = p1 - p0
    f = p0 - center
    a = jnp.dot(d, d)
    b = jnp.dot(f, d)
    c = jnp.dot(f, f) - radius**2
    disc = b * b - a * c
    safe_a = jnp.where(a > 0, a, 1.0)
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t_in = (-b - sq) / safe_a
    t_out = (-b + sq) / safe_a
    hit = (disc >= 0) & (a > 0)
    t_in = jnp.where(hit, jnp.maximum(t_in, 0.0), jnp.where(c <= 0, 0.0, _EMPTY[0]))
    t_out = jnp.where(hit, jnp.minimum(t_out, 1.0), jnp.where(c <= 0, 1.0, _EMPTY[1]))
    return t_in, t_out


def segment_rect_interval(p0: Array, p1: Array, low: Array, high: Array) -> tuple[Array, Array]:
    """Parameter interval of the segment inside a closed axis-aligned rectangle (slab method)."""
    d = p1 - p0
    moving = d != 0
    safe_d = jnp.where(moving, d, 1.0)
    ta = (low - p0) / safe_d
    tb = (high - p0) / safe_d
    lo = jnp.where(moving, jnp.minimum(ta, tb), -jnp.inf)
    hi = jnp.where(moving, jnp.maximum(ta, tb), jnp.inf)
    # A coordinate that does not move must already lie inside its slab.
    inside_static = jnp.all(moving | ((p0 >= low) & (p0 <= high)))
    t_in = jnp.maximum(jnp.max(lo), 0.0)
    t_out = jnp.minimum(jnp.min(hi), 1.0)
    t_in = jnp.where(inside_static, t_in, _EMPTY[0])
    t_out = jnp.where(inside_static, t_out, _EMPTY[1])
    return t_in, t_out


def region_intervals(p0: Array, p1: Array, regions: Regions) -> tuple[Array, Array]:
    """Intervals of every region, circles first then rectangles: ``(starts [K], ends [K])``."""
    ci = jax.vmap(segment_circle_interval, in_axes=(None, None, 0, 0))(
        p0, p1, regions.circle_centers, regions.circle_radii
    )
    ri = jax.vmap(segment_rect_interval, in_axes=(None, None, 0, 0))(
        p0, p1, regions.rect_lows, regions.rect_highs
    )
    return jnp.concatenate([ci[0], ri[0]]), jnp.concatenate([ci[1], ri[1]])


def union_measure(starts: Array, ends: Array) -> Array:
    """Measure of the union of intervals ``[starts_i, ends_i]`` (empty ones have start > end).

    Interval i adds ``max(0, b_i - max(a_i, max_{j before i} b_j))`` where "j before i" is the order
    of a stable sort by start: ``a_j < a_i``, or ``a_j == a_i`` and ``j < i``. That predecessor set is
    formed directly by a K x K comparison instead of sorting, which is cheaper for the handful of
    regions a layout has (a sort per env under ``vmap`` costs more than the K^2 compares). An empty
    interval never hides a later one: its end lies below its start, hence below every later start.
    """
    k = starts.shape[0]
    if k == 0:
        return jnp.zeros((), starts.dtype)
    idx = jnp.arange(k)
    a_i, a_j = starts[:, None], starts[None, :]
    before = (a_j < a_i) | ((a_j == a_i) & (idx[None, :] < idx[:, None]))
    prev_max = jnp.max(jnp.where(before, ends[None, :], -jnp.inf), axis=1)
    return jnp.sum(jnp.maximum(0.0, ends - jnp.maximum(starts, prev_max)))


def crossing_length(p0: Array, p1: Array, regions: Regions) -> Array:
    """Exact length of the segment ``p0 -> p1`` inside the union of ``regions`` (each point once)."""
    starts, ends = region_intervals(p0, p1, regions)
    return jnp.linalg.norm(p1 - p0) * union_measure(starts, ends)


def point_in_regions(p: Array, regions: Regions) -> Array:
    """Whether ``p`` lies in the (closed) union of the regions."""
    in_c = jnp.sum((p - regions.circle_centers) ** 2, axis=-1) <= regions.circle_radii**2
    in_r = jnp.all((p >= regions.rect_lows) & (p <= regions.rect_highs), axis=-1)
    return jnp.any(in_c) | jnp.any(in_r)
