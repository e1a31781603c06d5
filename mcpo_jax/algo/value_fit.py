"""Value fits: Adam on shuffled minibatches for a fixed number of epochs, several models in one loop.

The reward and cost value models of one update are fitted on the same minibatches (one permutation per
epoch, :mod:`mcpo_jax.algo.ops.fast_permutation`), so a minibatch of both is one gather of one table of rows
(:func:`shared_gather`). All permutations are drawn up front: they depend on the key only, so XLA can
sort while the rollout and the policy step run instead of between the epochs.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcpo_jax.algo.ops.fast_permutation import permutation

Array = jax.Array


class Model(NamedTuple):
    """One model of a value fit: parameters, Adam state, ``loss(params, *rows)``, its data and step size."""

    params: Any
    opt_state: Any
    loss_fn: Callable[..., Array]
    data: tuple[Array, ...]
    lr: Array


def all_finite(tree: Any) -> Array:
    """Whether every leaf of ``tree`` is finite everywhere (a scalar bool)."""
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def shared_gather(data: list[tuple[Array, ...]]) -> Callable[[Array], list[tuple[Array, ...]]]:
    """``idx -> [tuple(d[idx] for d in model_data) ...]`` as one gather of one table of rows.

    The models' arrays (each distinct array once) are laid side by side as the columns of one
    ``[rows, columns]`` table, so a minibatch is one gather instead of one per array and model (five for
    MCPO's pair, observations twice). Values are exactly those of the separate gathers. Arrays of
    different dtypes are gathered one by one."""
    distinct: list[Array] = []
    for arrays in data:
        distinct += [a for a in arrays if not any(a is d for d in distinct)]
    if len({a.dtype for a in distinct}) > 1:
        return lambda idx: [tuple(a[idx] for a in arrays) for arrays in data]
    n = distinct[0].shape[0]
    table = jnp.concatenate([a.reshape(n, -1) for a in distinct], axis=1)
    ends = np.cumsum([int(np.prod(a.shape[1:], dtype=int)) for a in distinct])
    starts = np.r_[0, ends[:-1]]
    where = [[next(i for i, d in enumerate(distinct) if d is a) for a in arrays] for arrays in data]

    def gather(idx: Array) -> list[tuple[Array, ...]]:
        rows = table[idx]
        parts = [rows[..., s:e].reshape(idx.shape + a.shape[1:])
                 for a, s, e in zip(distinct, starts, ends, strict=True)]
        return [tuple(parts[i] for i in ix) for ix in where]

    return gather


def adam_step(params: Any, opt_state: Any, grads: Any, lr: Array, opt: Any) -> tuple[Any, Any]:
    """One step of ``opt`` (``optax.scale_by_adam``) with a traced learning rate ``lr``."""
    updates, opt_state = opt.update(grads, opt_state, params)
    return jax.tree_util.tree_map(lambda p, u: p - lr * u, params, updates), opt_state


def fit(models: tuple[Model, ...], key: Array, opt: Any, epochs: int, minibatches: int
        ) -> tuple[tuple[Any, Any, Array], ...]:
    """``epochs`` passes of ``minibatches`` shuffled minibatches (the same for every model; the remainder of
    ``size // minibatches`` is left out of each epoch). A minibatch whose loss or gradient is not finite
    is skipped for that model. Returns ``(params, opt_state, first-epoch mean loss)`` per model: the fit
    error before most updates."""
    size = models[0].data[0].shape[0]
    mb = size // minibatches

    def model_step(p, o, m, rows):
        loss, grads = jax.value_and_grad(m.loss_fn)(p, *rows)
        ok = jnp.isfinite(loss) & all_finite(grads)
        new_p, new_o = adam_step(p, o, grads, m.lr, opt)
        keep = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(ok, x, y), a, b)
        return keep(new_p, p), keep(new_o, o), jnp.where(ok, loss, jnp.nan)

    gather = shared_gather([m.data for m in models])

    def minibatch(carry, idx):
        out = [model_step(p, o, m, r) for (p, o), m, r in zip(carry, models, gather(idx), strict=True)]
        return tuple((p, o) for p, o, _ in out), tuple(loss for _, _, loss in out)

    def epoch(carry, perm):
        carry, losses = jax.lax.scan(minibatch, carry, perm)
        return carry, tuple(jnp.nanmean(x) for x in losses)

    perms = jnp.stack([permutation(k, size)[: mb * minibatches].reshape(minibatches, mb)
                       for k in jax.random.split(key, epochs)])  # [epochs, minibatches, mb]
    carry0 = tuple((m.params, m.opt_state) for m in models)
    carry, losses = jax.lax.scan(epoch, carry0, perms)
    return tuple((p, o, loss[0]) for (p, o), loss in zip(carry, losses, strict=True))
