"""Random permutations for the value-fit minibatches, bit-identical to ``jax.random.permutation``.

``jax.random.permutation(key, n)`` shuffles by sorting with fresh random 32-bit keys for a few
rounds (a stable ``lax.sort_key_val`` per round). On XLA's CPU backend a sort with two operands
goes through a generic comparator and costs about 15 ms for 50,000 elements, while a sort of one
``uint32`` array takes a fast path (about 3 ms). The value fits draw ten permutations of the
50,000-sample batch per seed and update, so at paper settings the sorts alone were a quarter of an
update. Here each round's stable argsort is an LSD radix sort with two 16-bit digits, each digit
sorted by packing ``digit << 16 | position`` into one ``uint32``: two fast one-operand sorts that give
the same order as the stable two-operand sort, hence the same permutation bit for bit (tested
against ``jax.random.permutation``). Beyond 2**16 elements the position no longer fits in 16 bits
and the function defers to ``jax.random.permutation``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

_LOW16 = 0xFFFF
#: Largest ``n`` handled by the radix path (positions must fit in 16 bits).
MAX_FAST_SIZE = 1 << 16


def stable_argsort_u32(keys: Array) -> Array:
    """Stable argsort of a 1-D ``uint32`` array of length <= 2**16, by two one-operand sorts.

    Pass 1 orders positions by the low 16 bits of the key (ties by position), pass 2 re-orders that
    sequence by the high 16 bits (ties by their pass-1 rank): the LSD radix argument makes the result
    the order by the full key with ties by position, which is what a stable sort gives.
    """
    n = keys.shape[0]
    if n > MAX_FAST_SIZE:
        raise ValueError(f"stable_argsort_u32 handles at most {MAX_FAST_SIZE} keys, got {n}")
    keys = keys.astype(jnp.uint32)
    pos = jnp.arange(n, dtype=jnp.uint32)
    low = jnp.uint32(_LOW16)
    by_low = jnp.sort(((keys & low) << 16) | pos) & low
    by_high = jnp.sort(((keys[by_low] >> 16) << 16) | pos) & low
    return by_low[by_high].astype(jnp.int32)


def permutation(key: Array, n: int) -> Array:
    """A random permutation of ``arange(n)``: the same bits as ``jax.random.permutation(key, n)``.

    Follows that function's shuffle (the same number of rounds, the same key splits and random bits
    per round) with the sort of each round done by :func:`stable_argsort_u32`.
    """
    if not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n must be a non-negative int, got {n!r}")
    n = int(n)
    if n > MAX_FAST_SIZE:
        return jax.random.permutation(key, n)
    rounds = int(np.ceil(3 * np.log(max(1, n)) / np.log(np.iinfo(np.uint32).max)))
    x = jnp.arange(n)
    for _ in range(rounds):
        key, sub = jax.random.split(key)
        x = x[stable_argsort_u32(jax.random.bits(sub, (n,), jnp.uint32))]
    return x
