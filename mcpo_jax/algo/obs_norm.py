"""Running observation statistics, for observation boxes with an infinite bound.

A box with finite bounds is mapped to [-1, 1] by a fixed affine map (:func:`normaliser`). Where a
bound is infinite there is no such map, so those dimensions are standardised by the running mean and
standard deviation of every observation collected so far: the statistics are merged with each rollout's
``[T, N, obs_dim]`` observations (Chan et al.'s parallel update of count, mean and sum of squared
deviations, exact in any batch order up to rounding), live in the train state, and so are checkpointed and
deterministic like everything else. The normaliser they give is carried with the policy parameters
(``params["policy"]["obs_norm"]``) so that any code that has the policy parameters (evaluation, a loaded
run) normalises exactly as training did. Before any data (count 0) the map is the identity. Dimensions with
finite bounds keep the box map.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mcpo_jax.algo.networks import ObsNorm

Array = jax.Array

#: Smallest standard deviation used (a dimension that barely varies is not blown up).
MIN_STD = 1e-3


class ObsStats(NamedTuple):
    count: Array  # [] float32, observations seen
    mean: Array  # [obs_dim]
    m2: Array  # [obs_dim], sum of squared deviations from the mean


def empty_stats(obs_dim: int) -> ObsStats:
    return ObsStats(jnp.zeros((), jnp.float32), jnp.zeros((obs_dim,), jnp.float32),
                    jnp.zeros((obs_dim,), jnp.float32))


def merge(stats: ObsStats, obs: Array) -> ObsStats:
    """``stats`` merged with the rows of ``obs`` ``[..., obs_dim]`` (Chan et al.'s pairwise update)."""
    x = obs.reshape((-1, obs.shape[-1])).astype(jnp.float32)
    n_b = jnp.float32(x.shape[0])
    mean_b = jnp.mean(x, axis=0)
    m2_b = jnp.sum(jnp.square(x - mean_b), axis=0)
    n = stats.count + n_b
    d = mean_b - stats.mean
    mean = stats.mean + d * (n_b / n)
    m2 = stats.m2 + m2_b + jnp.square(d) * (stats.count * n_b / n)
    return ObsStats(n, mean, m2)


def normaliser(stats: ObsStats, low: Array, high: Array) -> ObsNorm:
    """The map of the box where both its bounds are finite, the running standardisation elsewhere."""
    low, high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    finite = jnp.isfinite(low) & jnp.isfinite(high)
    box_center = jnp.where(finite, (high + low) / 2.0, 0.0)
    box_half = jnp.where(finite & (high > low), (high - low) / 2.0, 1.0)
    seen = stats.count > 0
    std = jnp.sqrt(stats.m2 / jnp.maximum(stats.count, 1.0))
    center = jnp.where(finite, box_center, jnp.where(seen, stats.mean, 0.0))
    half = jnp.where(finite, box_half, jnp.where(seen, jnp.maximum(std, MIN_STD), 1.0))
    return ObsNorm(center, half)
