"""The fast permutation is ``jax.random.permutation`` bit for bit; its argsort is a stable argsort."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcpo_jax.algo.ops.fast_permutation import MAX_FAST_SIZE, permutation, stable_argsort_u32


@pytest.mark.parametrize("n", [0, 1, 2, 3, 17, 1000, 50_000, MAX_FAST_SIZE])
def test_fast_permutation_equals_jax_random_permutation(n):
    fast = jax.jit(permutation, static_argnums=1)
    for seed in range(4):
        key = jax.random.PRNGKey(seed)
        np.testing.assert_array_equal(np.asarray(fast(key, n)), np.asarray(jax.random.permutation(key, n)))


def test_fast_permutation_vmapped_over_keys_and_typed_keys():
    keys = jax.random.split(jax.random.PRNGKey(7), 5)
    got = jax.jit(jax.vmap(lambda k: permutation(k, 4096)))(keys)
    want = jnp.stack([jax.random.permutation(k, 4096) for k in keys])
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    typed = jax.random.key(3)
    np.testing.assert_array_equal(np.asarray(permutation(typed, 300)), np.asarray(jax.random.permutation(typed, 300)))


def test_large_n_defers_to_jax():
    key = jax.random.PRNGKey(0)
    n = MAX_FAST_SIZE + 5
    np.testing.assert_array_equal(np.asarray(permutation(key, n)), np.asarray(jax.random.permutation(key, n)))


@pytest.mark.parametrize("high", [1, 3, 1 << 16, 1 << 20, 1 << 32])
def test_stable_argsort_matches_numpy_with_ties(high):
    rng = np.random.default_rng(high % 1000)
    keys = rng.integers(0, high, size=5000, dtype=np.uint64).astype(np.uint32)
    got = np.asarray(jax.jit(stable_argsort_u32)(jnp.asarray(keys)))
    np.testing.assert_array_equal(got, np.argsort(keys, kind="stable"))


def test_bad_input():
    with pytest.raises(ValueError, match="n must be"):
        permutation(jax.random.PRNGKey(0), -1)
    with pytest.raises(ValueError, match="at most"):
        stable_argsort_u32(jnp.zeros(MAX_FAST_SIZE + 1, jnp.uint32))
