"""Policy distributions: a diagonal Gaussian (Box actions) and a categorical (Discrete actions).

For continuous actions the policy of CPO and MCPO (paper Section 4, design.md "Algorithm") is a diagonal
Gaussian whose mean comes from an MLP and whose log standard deviation is a free parameter vector,
independent of the state. The functions here are pure, jittable and vmappable; the last axis is the action
axis and every leading axis is a batch axis. ``log_std`` of shape ``[A]`` broadcasts against a ``mean`` of
shape ``[..., A]``. For discrete actions the MLP gives the logits of a categorical distribution over ``n``
actions; an action is an int32 index.

The mean KL between the old and new policy is the trust-region constraint of Eq. (8) and its Hessian is the
Fisher matrix H of Eqs. (9)-(12). The update reads a distribution through :class:`PolicyDist`: its
parameters are the tuple the policy network returns (``(mean, log_std)`` or ``(logits,)``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

Array = jax.Array
_LOG_2PI = math.log(2.0 * math.pi)


def log_prob(mean: ArrayLike, log_std: ArrayLike, x: ArrayLike) -> jax.Array:
    """Log density of ``x`` under N(mean, diag(exp(log_std)^2)), summed over the last (action) axis.

    Shapes broadcast; the result has the broadcast shape without the last axis.
    """
    mean = jnp.asarray(mean)
    log_std = jnp.asarray(log_std)
    x = jnp.asarray(x)
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * _LOG_2PI, axis=-1)


def kl(mean_p: ArrayLike, log_std_p: ArrayLike, mean_q: ArrayLike, log_std_q: ArrayLike) -> jax.Array:
    """KL(p || q) of two diagonal Gaussians, summed over the last (action) axis.

    KL = sum_i [ log s_q - log s_p + (s_p^2 + (m_p - m_q)^2) / (2 s_q^2) - 1/2 ].
    """
    mean_p = jnp.asarray(mean_p)
    mean_q = jnp.asarray(mean_q)
    log_std_p = jnp.asarray(log_std_p)
    log_std_q = jnp.asarray(log_std_q)
    var_ratio = jnp.exp(2.0 * (log_std_p - log_std_q))
    mahal = jnp.square((mean_p - mean_q) * jnp.exp(-log_std_q))
    return jnp.sum(log_std_q - log_std_p + 0.5 * (var_ratio + mahal) - 0.5, axis=-1)


def entropy(log_std: ArrayLike, mean: ArrayLike | None = None) -> jax.Array:
    """Differential entropy, summed over the last (action) axis: sum_i (log s_i + (1 + log 2 pi) / 2).

    The entropy does not depend on the mean. With ``mean`` given, ``log_std`` is first broadcast to ``mean``'s
    shape, so the result has one entry per batch element (``mean.shape[:-1]``); without it, the result has
    ``log_std.shape[:-1]`` (a scalar for the usual ``[A]`` log-std).
    """
    log_std = jnp.asarray(log_std)
    if mean is not None:
        mean = jnp.asarray(mean)
        log_std = jnp.broadcast_to(log_std, jnp.broadcast_shapes(log_std.shape, mean.shape))
    return jnp.sum(log_std + 0.5 * (1.0 + _LOG_2PI), axis=-1)


def sample(key: jax.Array, mean: ArrayLike, log_std: ArrayLike) -> jax.Array:
    """Draw x = mean + exp(log_std) * eps, eps ~ N(0, I), in the broadcast shape of mean and log_std."""
    mean = jnp.asarray(mean)
    log_std = jnp.asarray(log_std)
    shape = jnp.broadcast_shapes(mean.shape, log_std.shape)
    dtype = jnp.result_type(mean.dtype, log_std.dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    eps = jax.random.normal(key, shape, dtype=dtype)
    return mean + jnp.exp(log_std) * eps


# ------------------------------------------------------------------------------------------------
# Categorical


def categorical_log_prob(logits: ArrayLike, action: ArrayLike) -> jax.Array:
    """log pi(action) of the categorical with ``logits`` ``[..., n]`` at int ``action`` ``[...]``."""
    logp = jax.nn.log_softmax(jnp.asarray(logits), axis=-1)
    return jnp.take_along_axis(logp, jnp.asarray(action, jnp.int32)[..., None], axis=-1)[..., 0]


def categorical_kl(logits_p: ArrayLike, logits_q: ArrayLike) -> jax.Array:
    """KL(p || q) = sum_a p(a) (log p(a) - log q(a)) of two categoricals, over the last axis."""
    logp = jax.nn.log_softmax(jnp.asarray(logits_p), axis=-1)
    logq = jax.nn.log_softmax(jnp.asarray(logits_q), axis=-1)
    return jnp.sum(jnp.exp(logp) * (logp - logq), axis=-1)


def categorical_entropy(logits: ArrayLike) -> jax.Array:
    """Entropy -sum_a p(a) log p(a), over the last axis."""
    logp = jax.nn.log_softmax(jnp.asarray(logits), axis=-1)
    return -jnp.sum(jnp.exp(logp) * logp, axis=-1)


def categorical_sample(key: jax.Array, logits: ArrayLike) -> jax.Array:
    """An int32 action per batch element."""
    return jax.random.categorical(key, jnp.asarray(logits), axis=-1).astype(jnp.int32)


# ------------------------------------------------------------------------------------------------
# The distribution the update uses


class PolicyDist(NamedTuple):
    """A policy distribution as functions of its parameter tuple ``d`` (what the policy network returns):
    ``GAUSSIAN`` (``d = (mean, log_std)``, Box actions) or ``CATEGORICAL`` (``d = (logits,)``, Discrete).

    ``state_independent_entropy``: the entropy is the same at every state (the Gaussian's log-std is a free
    vector), so one sample gives the policy's entropy exactly."""

    log_prob: Callable[[tuple, Array], Array]
    kl: Callable[[tuple, tuple], Array]
    entropy: Callable[[tuple], Array]
    sample: Callable[[jax.Array, tuple], Array]
    mode: Callable[[tuple], Array]
    state_independent_entropy: bool


GAUSSIAN = PolicyDist(
    log_prob=lambda d, x: log_prob(d[0], d[1], x),
    kl=lambda p, q: kl(p[0], p[1], q[0], q[1]),
    entropy=lambda d: entropy(d[1], d[0]),
    sample=lambda key, d: sample(key, d[0], d[1]),
    mode=lambda d: d[0],
    state_independent_entropy=True,
)
CATEGORICAL = PolicyDist(
    log_prob=lambda d, a: categorical_log_prob(d[0], a),
    kl=lambda p, q: categorical_kl(p[0], q[0]),
    entropy=lambda d: categorical_entropy(d[0]),
    sample=lambda key, d: categorical_sample(key, d[0]),
    mode=lambda d: jnp.argmax(d[0], axis=-1).astype(jnp.int32),
    state_independent_entropy=False,
)


def for_space(action_space: Any) -> PolicyDist:
    """The policy distribution of an action space: categorical for a ``Discrete``, else Gaussian."""
    return CATEGORICAL if hasattr(action_space, "n") else GAUSSIAN
