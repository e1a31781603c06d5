"""Diagonal Gaussian policy distribution with a state-independent log-std.

The policy of CPO and MCPO (paper Section 4, design.md "Algorithm") is a diagonal Gaussian whose mean comes
from an MLP and whose log standard deviation is a free parameter vector, independent of the state. The
functions here are pure, jittable and vmappable; the last axis is the action axis and every leading axis is a
batch axis. ``log_std`` of shape ``[A]`` broadcasts against a ``mean`` of shape ``[..., A]``.

The mean KL between the old and new policy is the trust-region constraint of Eq. (8) and its Hessian is the
Fisher matrix H of Eqs. (9)-(12).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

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
