"""Sums over a batch computed block by block, so that the hidden activations of a block stay in cache.

The line search evaluates ``line_search_steps`` candidate policies on every sample of the batch; with
10 seeds vmapped that is 5e6 forward passes whose (64, 32) activations would otherwise make several
round trips through main memory (a [10, 10, 50000, 64] float32 layer is 1.3 GB). Scanning over blocks of
rows bounds the live activations by the block size; the arithmetic is unchanged, only the order of the
final summation differs (float rounding).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp

Array = jax.Array


def blocked_sum(per_sample: Callable[..., Array], data: Sequence[Array], block: int) -> Array:
    """``sum_i per_sample(*rows_i)`` over the leading axis of ``data``, ``block`` rows at a time.

    ``per_sample(*arrays)`` maps arrays with a leading axis of ``m`` rows to values ``[m, ...]``.
    ``block <= 0`` or ``block >= n`` sums the whole batch at once. Otherwise the batch is padded with rows
    of zeros to a multiple of ``block`` (padded rows are masked out of the sum, so ``per_sample`` must only
    be finite on them, which zeros are for the surrogates and KLs here) and reduced with a ``lax.scan``.
    """
    data = tuple(jnp.asarray(d) for d in data)
    n = data[0].shape[0]
    if block <= 0 or block >= n:
        return jnp.sum(per_sample(*data), axis=0)
    nb = -(-n // block)
    pad = nb * block - n
    blocks = tuple(jnp.pad(d, [(0, pad)] + [(0, 0)] * (d.ndim - 1)).reshape((nb, block) + d.shape[1:])
                   for d in data)
    mask = (jnp.arange(nb * block) < n).reshape(nb, block)
    out_shape = jax.eval_shape(per_sample, *(b[0] for b in blocks))

    def body(acc: Array, xs: tuple[Array, ...]) -> tuple[Array, None]:
        *rows, m = xs
        values = per_sample(*rows)
        m = m.reshape((block,) + (1,) * (values.ndim - 1))
        return acc + jnp.sum(jnp.where(m, values, 0.0), axis=0), None

    acc, _ = jax.lax.scan(body, jnp.zeros(out_shape.shape[1:], out_shape.dtype), blocks + (mask,))
    return acc
