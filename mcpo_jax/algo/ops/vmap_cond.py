"""``run_if(pred, fn, *operands)``: pay for ``fn`` only when some member of a vmapped batch needs it.

Under ``jax.vmap`` a ``lax.cond`` whose predicate differs between batch members becomes a ``select``
that computes both branches for everyone, so a cond inside ``jit(vmap(train))`` saves nothing. Here
the batching rule (``jax.custom_batching.custom_vmap``) reduces the predicate with ``any`` over the
batch and keeps a real ``lax.cond``: the batched ``fn`` runs for all members when at least one needs
it, and not at all otherwise. Each member still gets ``fn(*operands)`` where its own ``pred`` holds and
``fill`` where it does not, so results do not depend on what else is in the batch (a seed trained
alone or among others gets the same values). Nested vmaps apply the rule level by level, and a
sharded batch reduces the predicate over all its shards.

``fn`` may read traced values from its closure: they are passed across the custom-vmap boundary as
explicit operands (``jax.make_jaxpr`` lists them as constants), which the batching rule requires.
This is a branch with a fixed cost bound (the batched ``fn``), not a data-dependent loop.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

Array = jax.Array


def _fill_like(shape: jax.ShapeDtypeStruct, fill: float) -> Array:
    value = fill if jnp.issubdtype(shape.dtype, jnp.inexact) else 0
    return jnp.full(shape.shape, value, shape.dtype)


def _run_if_flat(pred: Array, flat_fn: Callable[..., list[Array]], out_shapes: list[jax.ShapeDtypeStruct],
                 args: list[Array], fill: float) -> list[Array]:
    @custom_vmap
    def run(p, xs):
        return jax.lax.cond(p, lambda a: list(flat_fn(*a)), lambda a: [_fill_like(s, fill) for s in out_shapes],
                            xs)

    @run.def_vmap
    def rule(axis_size, in_batched, p, xs):
        p_batched, xs_batched = in_batched
        in_axes = [0 if b else None for b in xs_batched]
        batched_fn = jax.vmap(lambda *a: list(flat_fn(*a)), in_axes=in_axes, axis_size=axis_size)
        batched_shapes = [jax.ShapeDtypeStruct((axis_size,) + s.shape, s.dtype) for s in out_shapes]
        any_p = jnp.any(p) if p_batched else p
        outs = _run_if_flat(any_p, batched_fn, batched_shapes, list(xs), fill)
        if p_batched:
            outs = [jnp.where(p.reshape((axis_size,) + (1,) * (o.ndim - 1)), o, _fill_like(s, fill))
                    for o, s in zip(outs, batched_shapes, strict=True)]
        return outs, [True] * len(outs)

    return run(pred, list(args))


def run_if(pred: Array, fn: Callable[..., Any], *operands: Any, fill: float = float("nan")) -> Any:
    """``fn(*operands)`` if ``pred`` else ``fill`` (NaN for floats, 0 for integers and booleans), per batch member.

    Without vmap this is ``lax.cond``. Under ``jax.vmap`` ``fn`` is evaluated batched, and only when
    ``pred`` holds for at least one member (see the module docstring).
    """
    closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*operands)
    out_leaves, out_tree = jax.tree_util.tree_flatten(out_shape)
    consts = list(closed.consts)
    n_consts = len(consts)

    def flat_fn(*args):
        return jax.core.eval_jaxpr(closed.jaxpr, list(args[:n_consts]), *args[n_consts:])

    flat_ops = jax.tree_util.tree_leaves(operands)
    outs = _run_if_flat(jnp.asarray(pred, bool), flat_fn, list(out_leaves), consts + flat_ops, fill)
    return jax.tree_util.tree_unflatten(out_tree, outs)
