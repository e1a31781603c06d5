"""mcpo_jax.algo.value_fit against plain references: ``shared_gather`` against indexing each array
(``tuple(d[idx] for d in arrays)``), ``fit`` against a plain-Python loop (the epochs' permutations from
``jax.random.permutation``, one ``optax.scale_by_adam`` update applied step by step), the skipping of
non-finite minibatches, and one permutation per epoch shared by all the models of a fit."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mcpo_jax.algo.value_fit import Model, adam_step, all_finite, fit, shared_gather

# ------------------------------------------------------------------------------------------------
# shared_gather


def _plain_gather(data, idx):
    """The reference: every array of every model indexed by itself."""
    return [tuple(d[idx] for d in arrays) for arrays in data]


def _assert_same_rows(got, want):
    assert len(got) == len(want)
    for g_model, w_model in zip(got, want, strict=True):
        assert len(g_model) == len(w_model)
        for g, w in zip(g_model, w_model, strict=True):
            assert g.shape == w.shape and g.dtype == w.dtype, (g.shape, w.shape, g.dtype, w.dtype)
            np.testing.assert_array_equal(np.asarray(g), np.asarray(w))


def _arrays(rng, dtype, n=40):
    """Arrays of ``n`` rows with trailing shapes (), (2,), (3, 4) in ``dtype``."""
    def one(shape):
        x = rng.normal(size=(n, *shape)) * 10
        if dtype == jnp.bool_:
            return jnp.asarray(x > 0)
        return jnp.asarray(x).astype(dtype)

    return one(()), one((2,)), one((3, 4))


# Every dtype with a 2-D index, every index shape with float32, and two more pairs (the table's layout does not
# depend on the index shape, nor its gather on the dtype).
@pytest.mark.parametrize(("dtype", "idx_shape"), [
    (jnp.float32, (12,)), (jnp.float32, (3, 4)), (jnp.float32, (40,)), (jnp.int32, (3, 4)), (jnp.bfloat16, (3, 4)),
    (jnp.bool_, (3, 4)), (jnp.bfloat16, (12,)), (jnp.bool_, (40,))])
def test_shared_gather_equals_plain_indexing(dtype, idx_shape):
    """One dtype: one gather of the side-by-side table gives, for every model, exactly the rows that indexing
    each of its arrays gives (shared arrays listed once, an array used twice in one model, trailing shapes
    kept, dtypes kept)."""
    rng = np.random.default_rng(len(idx_shape) * 100 + idx_shape[-1])
    flat, pair, block = _arrays(rng, dtype)
    data = [(pair, block), (pair, flat, flat), (block,)]
    idx = jnp.asarray(rng.permutation(40)[: int(np.prod(idx_shape))].reshape(idx_shape))
    got = jax.jit(lambda i: shared_gather(data)(i))(idx)
    _assert_same_rows(got, _plain_gather(data, idx))
    _assert_same_rows(shared_gather(data)(idx), _plain_gather(data, idx))  # eager too


def test_shared_gather_one_model_one_array_and_repeated_indices():
    x = jnp.arange(30.0).reshape(10, 3)
    idx = jnp.asarray([0, 0, 9, 3, 3])
    _assert_same_rows(shared_gather([(x,)])(idx), _plain_gather([(x,)], idx))


@pytest.mark.parametrize("mixed", [(jnp.float32, jnp.int32), (jnp.float32, jnp.bool_), (jnp.float32, jnp.float16)])
def test_shared_gather_mixed_dtypes_fall_back_to_separate_gathers(mixed):
    """Arrays of different dtypes are not laid into one table (it would cast them): the values and dtypes
    are those of plain indexing."""
    rng = np.random.default_rng(3)
    obs, heads, _ = _arrays(rng, mixed[0])
    other = _arrays(rng, mixed[1])[1]
    data = [(obs, heads), (obs, other)]
    idx = jnp.asarray(rng.permutation(40)[:12].reshape(3, 4))
    got = jax.jit(lambda i: shared_gather(data)(i))(idx)
    _assert_same_rows(got, _plain_gather(data, idx))
    assert got[1][1].dtype == mixed[1]


@pytest.mark.parametrize("mixed_dtypes", [False, True])
def test_shared_gather_under_vmap(mixed_dtypes):
    """Vmapped over a leading batch of data (the seeds of a vmapped training run), member 0 gets what the
    plain gather of member 0's arrays gives."""
    rng = np.random.default_rng(1)
    obs = jnp.asarray(rng.normal(size=(2, 40, 2)), jnp.float32)
    heads = jnp.asarray(rng.normal(size=(2, 40, 3, 4)), jnp.float32)
    flat = jnp.asarray(rng.normal(size=(2, 40)) * 10, jnp.int32 if mixed_dtypes else jnp.float32)
    idx = jnp.asarray(rng.permutation(40)[:12].reshape(3, 4))

    def run(o, h, f):
        return shared_gather([(o, h), (o, f)])(idx)

    batched = jax.vmap(run)(obs, heads, flat)
    for i in range(2):
        member = jax.tree_util.tree_map(lambda x, i=i: x[i], batched)
        _assert_same_rows(member, _plain_gather([(obs[i], heads[i]), (obs[i], flat[i])], idx))


# ------------------------------------------------------------------------------------------------
# fit against a plain loop

OPT = optax.scale_by_adam()


def _loss_a(p, xb, yb, wb):
    pred = xb @ p["k"] + p["b"]
    return jnp.sum(wb * (pred - yb) ** 2) / jnp.maximum(jnp.sum(wb), 1.0)


def _loss_b(p, xb, tb):
    return jnp.mean((jnp.tanh(xb @ p["k"]) * p["s"] - tb) ** 2)


# The reference's per-step pieces, jitted once for the module (each call is still one step of the loop).
_VALUE_AND_GRAD = {f: jax.jit(jax.value_and_grad(f)) for f in (_loss_a, _loss_b)}
_ADAM_UPDATE = jax.jit(OPT.update)


def _linear_models(rng, n=48, poison=None):
    """Two tiny linear models that share their inputs ``x``: a weighted multi-output regression (like the
    reward heads) and a scalar one (like the cost value). ``poison`` = (row, value) sets one target of the
    first model."""
    x = jnp.asarray(rng.normal(size=(n, 3)), jnp.float32)
    y = jnp.asarray(rng.normal(size=(n, 2)), jnp.float32)
    w = jnp.asarray(rng.uniform(size=(n, 2)) > 0.3, jnp.float32)
    t = jnp.asarray(rng.normal(size=(n,)), jnp.float32)
    if poison is not None:
        y = y.at[poison[0], 0].set(poison[1])
    pa = {"k": jnp.asarray(rng.normal(size=(3, 2)) * 0.3, jnp.float32), "b": jnp.zeros((2,), jnp.float32)}
    pb = {"k": jnp.asarray(rng.normal(size=(3,)) * 0.3, jnp.float32), "s": jnp.ones((), jnp.float32)}
    return (Model(pa, OPT.init(pa), _loss_a, (x, y, w), jnp.float32(0.05)),
            Model(pb, OPT.init(pb), _loss_b, (x, t), jnp.float32(0.02)))


def _reference_fit(models, key, epochs, minibatches, skip=()):
    """Plain Python: permutation ``e`` is ``jax.random.permutation(k_e, size)`` with ``k_e`` the ``e``-th of
    ``jax.random.split(key, epochs)``; minibatch ``m`` its ``m``-th block of ``size // minibatches`` indices;
    every model takes one ``scale_by_adam`` step ``p - lr * u`` on it unless its loss or gradient is not
    finite. ``skip`` lists ``(epoch, minibatch, model)`` steps that are left out altogether (no Adam count
    either). Returns ``(params, opt_state, first-epoch mean loss over the finite minibatches)`` per model."""
    size = models[0].data[0].shape[0]
    mb = size // minibatches
    state = [[m.params, m.opt_state] for m in models]
    first_losses = [[] for _ in models]
    for e, k in enumerate(jax.random.split(key, epochs)):
        perm = np.asarray(jax.random.permutation(k, size))
        for j in range(minibatches):
            idx = perm[j * mb:(j + 1) * mb]
            for i, m in enumerate(models):
                rows = tuple(np.asarray(d)[idx] for d in m.data)
                loss, grads = _VALUE_AND_GRAD[m.loss_fn](state[i][0], *rows)
                finite = np.isfinite(float(loss)) and all(np.all(np.isfinite(g))
                                                          for g in jax.tree_util.tree_leaves(grads))
                if (e, j, i) in skip or not finite:
                    continue
                updates, state[i][1] = _ADAM_UPDATE(grads, state[i][1], state[i][0])
                state[i][0] = jax.tree_util.tree_map(lambda p, u, lr=m.lr: p - lr * u, state[i][0], updates)
                if e == 0:
                    first_losses[i].append(float(loss))
    return [(p, o, np.mean(ls) if ls else np.nan) for (p, o), ls in zip(state, first_losses, strict=True)]


def _fit_jit(models, key, epochs, minibatches):
    """``fit`` jitted, with the models' arrays as arguments (not constants)."""
    loss_fns = [m.loss_fn for m in models]

    def run(params, opt_states, data, lrs, key):
        ms = tuple(Model(p, o, f, d, lr) for p, o, f, d, lr in zip(params, opt_states, loss_fns, data, lrs,
                                                                     strict=True))
        return fit(ms, key, OPT, epochs, minibatches)

    return jax.jit(run)(*zip(*[(m.params, m.opt_state, m.data, m.lr) for m in models], strict=True), key)


def _assert_fit_close(got, want, rtol=1e-5, atol=1e-6):
    for (p, o, loss), (rp, ro, rloss) in zip(got, want, strict=True):
        for a, b in zip(jax.tree_util.tree_leaves((p, o)), jax.tree_util.tree_leaves((rp, ro)), strict=True):
            assert np.asarray(a).dtype == np.asarray(b).dtype
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=rtol, atol=atol)
        np.testing.assert_allclose(float(loss), float(rloss), rtol=rtol, atol=atol, equal_nan=True)


@pytest.mark.parametrize("epochs,minibatches", [(1, 1), (2, 3), (3, 5)])
def test_fit_matches_a_plain_loop(epochs, minibatches):
    """``fit`` (one table gather, a scan of scans, permutations drawn up front by the fast permutation) takes
    the steps of the plain loop: the same minibatches for both models, in the same order, Adam step by step;
    48 rows in 5 minibatches leaves the last 3 indices of each permutation out."""
    models = _linear_models(np.random.default_rng(epochs * 10 + minibatches))
    key = jax.random.PRNGKey(epochs + minibatches)
    got = _fit_jit(models, key, epochs, minibatches)
    want = _reference_fit(models, key, epochs, minibatches)
    _assert_fit_close(got, want)
    # The fit did something: every model moved and its Adam count is epochs * minibatches.
    for (p, o, _), m in zip(got, models, strict=True):
        assert not np.allclose(np.asarray(p["k"]), np.asarray(m.params["k"]))
        assert int(o.count) == epochs * minibatches


def test_fit_uses_the_key():
    models = _linear_models(np.random.default_rng(0))
    a = _fit_jit(models, jax.random.PRNGKey(0), 2, 4)
    b = _fit_jit(models, jax.random.PRNGKey(1), 2, 4)
    _assert_fit_close(a, _reference_fit(models, jax.random.PRNGKey(0), 2, 4))
    assert not np.allclose(np.asarray(a[1][0]["k"]), np.asarray(b[1][0]["k"]))


def test_fitting_models_together_equals_fitting_each_alone_with_that_key():
    """One permutation per epoch, shared: the pair fitted together gives each model what it gets fitted
    alone with the same key (the models do not interact)."""
    models = _linear_models(np.random.default_rng(4))
    key = jax.random.PRNGKey(4)
    together = _fit_jit(models, key, 3, 4)
    for i, m in enumerate(models):
        alone = _fit_jit((m,), key, 3, 4)[0]
        _assert_fit_close([together[i]], [alone], rtol=1e-6, atol=1e-7)


def _minibatch_of_row(key, size, epochs, minibatches, row):
    """``(epoch, minibatch)`` pairs in which ``row`` is drawn (from the reference permutations)."""
    mb = size // minibatches
    out = []
    for e, k in enumerate(jax.random.split(key, epochs)):
        pos = int(np.flatnonzero(np.asarray(jax.random.permutation(k, size)) == row)[0])
        if pos < mb * minibatches:
            out.append((e, pos // mb))
    return out


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_minibatch_is_skipped_for_that_model_only(bad):
    """One non-finite target of the first model: the minibatches holding it leave that model's parameters and
    Adam state as they were (the same as a loop without those steps), the other model steps on every
    minibatch, and the reported losses are the means over the finite minibatches."""
    epochs, minibatches, row = 2, 4, 7
    models = _linear_models(np.random.default_rng(5), poison=(row, bad))
    key = jax.random.PRNGKey(5)
    hit = _minibatch_of_row(key, 48, epochs, minibatches, row)
    assert hit  # the poisoned row is drawn
    got = _fit_jit(models, key, epochs, minibatches)
    want = _reference_fit(models, key, epochs, minibatches, skip=[(e, j, 0) for e, j in hit])
    _assert_fit_close(got, want)
    assert int(got[0][1].count) == epochs * minibatches - len(hit)
    assert int(got[1][1].count) == epochs * minibatches
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(got[0][:2]))
    assert np.isfinite(float(got[0][2]))


def test_all_minibatches_non_finite_leave_the_model_unchanged_and_report_nan():
    models = _linear_models(np.random.default_rng(6))
    bad = models[0]._replace(data=(models[0].data[0], jnp.full_like(models[0].data[1], jnp.nan),
                                   models[0].data[2]))
    for epochs, minibatches in ((1, 1), (2, 3)):
        (p, o, loss), (p1, o1, loss1) = _fit_jit((bad, models[1]), jax.random.PRNGKey(0), epochs, minibatches)
        assert np.isnan(float(loss))
        for a, b in zip(jax.tree_util.tree_leaves((p, o)), jax.tree_util.tree_leaves((bad.params, bad.opt_state)),
                        strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert np.isfinite(float(loss1)) and int(o1.count) == epochs * minibatches


def test_adam_step_and_all_finite():
    p = {"a": jnp.asarray([1.0, -2.0]), "b": jnp.asarray(0.5)}
    g = {"a": jnp.asarray([0.3, 0.1]), "b": jnp.asarray(-1.0)}
    o = OPT.init(p)
    new_p, new_o = adam_step(p, o, g, jnp.float32(0.1), OPT)
    updates, want_o = OPT.update(g, o, p)
    for a, b in zip(jax.tree_util.tree_leaves(new_p), jax.tree_util.tree_leaves(
            jax.tree_util.tree_map(lambda x, u: x - 0.1 * u, p, updates)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(new_o.count) == int(want_o.count) == 1
    assert bool(all_finite(p)) and bool(all_finite((p, g)))
    assert not bool(all_finite({"a": jnp.asarray([1.0, np.inf]), "b": jnp.asarray(0.0)}))
    assert not bool(all_finite([jnp.zeros(3), jnp.asarray(np.nan)]))
