"""Several weighted policy gradients from one backward pass through the policy MLP.

The CPO step needs g and b (Eq. 9): the gradients at theta_k of the reward and cost surrogates, each a
per-sample mean ``mean_i(w_i * ratio_i)``. Both are ``sum_i w_ki * grad log pi(a_i | s_i)`` for a row weight
``w_ki`` (k = reward, cost). Autodiff of the pair pulls back two cotangents, so it runs the MLP's backward
pass twice. But each row's backward pass is linear in its cotangent, and both cotangents are the same vector
``d log pi_i / d mean_i`` scaled per row: the per-layer error signals ``delta_i`` are shared, and the two
gradients differ only in the final sums ``a^T diag(w_k) delta`` of each layer. So this module runs the
forward and the error propagation once and forms the K weighted sums per layer.

Written for the tanh MLP of ``networks.MLP`` under ``networks.GaussianPolicy`` (the mean; the log-std is a
free vector) or ``networks.CategoricalPolicy`` (the logits): Dense layers ``Dense_0 .. Dense_{L-1}`` and
``out``; ``tests/algo/test_policy_gradient.py`` checks it against ``jax.vjp`` of the surrogates.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from mcpo_jax.algo import distributions

Array = jax.Array


def mlp_layers(mlp_params: dict[str, Any]) -> list[tuple[Array, Array]]:
    """``(kernel, bias)`` of ``networks.MLP``'s Dense layers, input first."""
    hidden = sorted((k for k in mlp_params if k.startswith("Dense_")), key=lambda k: int(k.split("_")[1]))
    if "out" not in mlp_params or len(hidden) + 1 != len(mlp_params):
        raise ValueError(f"expected the parameters of networks.MLP (Dense_0.., out), got {sorted(mlp_params)}")
    return [(mlp_params[k]["kernel"], mlp_params[k]["bias"]) for k in [*hidden, "out"]]


def _weighted_sum(a: Array, delta: Array, w: Array) -> Array:
    """``[K, in, out]`` with entry k = ``a^T diag(w[:, k]) delta``: one matrix product, the weights applied to
    the narrower of ``a`` ``[N, in]`` and ``delta`` ``[N, out]`` (less memory traffic, the same flops)."""
    n, k = w.shape
    if a.shape[1] <= delta.shape[1]:
        wa = (w[:, :, None] * a[:, None, :]).reshape(n, k * a.shape[1])
        return (wa.T @ delta).reshape(k, a.shape[1], delta.shape[1])
    wd = (w[:, :, None] * delta[:, None, :]).reshape(n, k * delta.shape[1])
    return jnp.transpose((a.T @ wd).reshape(a.shape[1], k, delta.shape[1]), (1, 0, 2))


def surrogate_grads(policy_params: Any, obs: Array, action: Array, weights_of: Callable[[tuple], Array],
                    dist: distributions.PolicyDist = distributions.GAUSSIAN) -> tuple[Any, tuple, Array]:
    """``(grads, d, w)`` with ``d`` the policy's distribution parameters at ``obs`` (``(mean, log_std)`` of
    ``GaussianPolicy``, ``(logits,)`` of ``CategoricalPolicy``, ``[N, ...]``), ``w = weights_of(d)``
    ``[N, K]`` (not differentiated) and ``grads`` the policy-parameter pytree with a leading axis of size K
    whose entry k is ``sum_i w[i, k] * grad_theta log pi_theta(action_i | obs_i)``. ``obs`` ``[N, obs_dim]``
    is already normalised.

    At theta_k the gradient of the surrogate ``mean_i(ratio_i * A_i)`` (Eq. 8) is ``mean_i(ratio_i * A_i *
    grad log pi_i)``, so ``weights_of`` returning ``ratio * A / N`` (one column per surrogate) gives g and b of
    Eq. 9, and ``w.sum(0)`` the surrogates themselves."""
    p = policy_params["params"]
    head = "logits" if "logits" in p else "mean"  # the MLP of CategoricalPolicy or of GaussianPolicy
    layers = mlp_layers(p[head])
    acts = [obs]
    h = obs
    for kernel, bias in layers[:-1]:
        h = jnp.tanh(h @ kernel + bias)
        acts.append(h)
    out = h @ layers[-1][0] + layers[-1][1]
    d = (out, jnp.broadcast_to(p["log_std"], out.shape)) if "log_std" in p else (out,)
    w = jax.lax.stop_gradient(weights_of(d))
    # d log pi_i / d (distribution parameters of row i), row by row (the sum couples no rows).
    d_grads = jax.grad(lambda *dd: jnp.sum(dist.log_prob(dd, action)), argnums=tuple(range(len(d))))(*d)
    delta = d_grads[0]
    layer_grads = []
    for i in reversed(range(len(layers))):
        layer_grads.append({"kernel": _weighted_sum(acts[i], delta, w), "bias": w.T @ delta})
        if i:
            delta = (delta @ layers[i][0].T) * (1.0 - jnp.square(acts[i]))
    layer_grads.reverse()
    names = [f"Dense_{i}" for i in range(len(layers) - 1)] + ["out"]
    grads = {"params": {head: dict(zip(names, layer_grads, strict=True))}}
    if "log_std" in p:
        grads["params"]["log_std"] = w.T @ d_grads[1]
    return grads, d, w
