"""``run_if`` gives each batch member ``fn(x)`` where its predicate holds and the fill elsewhere (checked
against NumPy), whatever else is in the batch, and keeps a real ``cond`` under vmap."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcpo_jax.algo.ops.vmap_cond import run_if


def _member(x, a):
    # Closes over the batched ``a``: run_if must carry it across the custom-vmap boundary.
    return run_if(jnp.sum(x) > 0, lambda y: (jnp.sin(y) * a, (y > 0).astype(jnp.int32)), x)


def _reference(x, a):
    x, a = np.asarray(x, np.float64), np.asarray(a, np.float64)
    if x.sum() > 0:
        return np.sin(x) * a, (x > 0).astype(np.int32)
    return np.full_like(x, np.nan), np.zeros(x.shape, np.int32)


@pytest.mark.parametrize("signs", [[1, 1, 1, 1], [-1, -1, -1, -1], [1, -1, -1, 1], [-1, -1, 1, -1]])
def test_vmapped_run_if_matches_numpy_per_member(signs):
    rng = np.random.default_rng(sum((i + 1) * s for i, s in enumerate(signs)) + 10)
    xs = np.abs(rng.normal(size=(4, 3))) * np.asarray(signs, float)[:, None]
    a = rng.normal(size=4)
    got_f, got_i = jax.jit(jax.vmap(_member))(jnp.asarray(xs, jnp.float32), jnp.asarray(a, jnp.float32))
    for k in range(4):
        ref_f, ref_i = _reference(xs[k], a[k])
        np.testing.assert_allclose(np.asarray(got_f[k]), ref_f, rtol=1e-6)
        np.testing.assert_array_equal(np.asarray(got_i[k]), ref_i)
        one_f, one_i = jax.jit(_member)(jnp.asarray(xs[k], jnp.float32), jnp.asarray(a[k], jnp.float32))
        np.testing.assert_array_equal(np.asarray(one_f), np.asarray(got_f[k]))  # batch-independent bits
        np.testing.assert_array_equal(np.asarray(one_i), np.asarray(got_i[k]))


def test_nested_vmap_and_unbatched_predicate():
    rng = np.random.default_rng(0)
    xs = jnp.asarray(rng.normal(size=(5, 3)), jnp.float32)
    a = jnp.asarray(rng.normal(size=4), jnp.float32)
    got_f, _ = jax.jit(jax.vmap(jax.vmap(_member, in_axes=(0, None)), in_axes=(None, 0)))(xs, a)
    assert got_f.shape == (4, 5, 3)
    for i in range(4):
        for k in range(5):
            np.testing.assert_allclose(np.asarray(got_f[i, k]), _reference(xs[k], a[i])[0], rtol=1e-6)
    # A predicate shared by the batch (not batched) and batched operands.
    shared = jax.vmap(lambda x, p: run_if(p, jnp.cos, x), in_axes=(0, None))
    np.testing.assert_allclose(np.asarray(shared(xs, True)), np.cos(np.asarray(xs)), rtol=1e-6)
    assert np.all(np.isnan(np.asarray(shared(xs, False))))


def test_batched_predicate_keeps_a_cond_not_a_select_of_both_branches():
    xs = jnp.ones((4, 3))
    plain = str(jax.make_jaxpr(jax.vmap(lambda x: jax.lax.cond(x[0] > 0, jnp.sin, jnp.cos, x)))(xs))
    assert "cond[" not in plain  # what jax.vmap makes of lax.cond: both branches, then select
    ours = str(jax.make_jaxpr(jax.vmap(lambda x: run_if(x[0] > 0, jnp.sin, x)))(xs))
    assert "cond[" in ours
