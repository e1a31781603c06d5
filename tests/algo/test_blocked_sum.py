"""mcpo_jax.algo.ops.blocked_sum.blocked_sum against a plain NumPy sum, for every block size relation to n."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcpo_jax.algo.ops.blocked_sum import blocked_sum


def _per_sample(x, y):
    # Two outputs per row; finite on the zero rows the padding adds.
    return jnp.stack([jnp.tanh(x @ jnp.ones(3)) * y, jnp.exp(-x[:, 0] ** 2) + y ** 2], axis=-1)


@pytest.mark.parametrize("n,block", [(12, 0), (12, 5), (12, 4), (12, 1), (12, 12), (12, 50), (1, 3)])
def test_blocked_sum_matches_numpy(n, block):
    rng = np.random.default_rng(n * 100 + block)
    x = rng.normal(size=(n, 3)).astype(np.float32)
    y = rng.normal(size=(n,)).astype(np.float32)
    xd, yd = x.astype(np.float64), y.astype(np.float64)
    expected = np.stack([np.tanh(xd.sum(1)) * yd, np.exp(-xd[:, 0] ** 2) + yd ** 2], axis=-1).sum(0)
    got = jax.jit(lambda a, b: blocked_sum(_per_sample, (a, b), block))(x, y)
    assert got.shape == (2,)
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5, atol=1e-5)


def test_padded_rows_do_not_count_even_if_they_would_add():
    # per_sample is 1 on every row, zeros included: only the n real rows may be counted.
    ones = lambda x: jnp.ones((x.shape[0],))
    for n, block in ((10, 3), (7, 7), (7, 2)):
        got = jax.jit(lambda a, block=block: blocked_sum(ones, (a,), block))(jnp.zeros((n, 2)))
        assert float(got) == n
