"""Advantage estimators: GAE (Eq. 13), masked GAE (Eq. 14) and masked Monte Carlo (Section 4.4.4).

Conventions (design.md, "Algorithm"): all arrays are time-major, ``[T, N]`` (any trailing batch shape works;
the scan runs over axis 0). ``rewards[t]`` is the reward of the transition taken at step t (r_{t+1} in the
paper). ``values[t]`` = V(obs[t]); ``next_values[t]`` = V of the true next observation of that transition
(``final_obs`` when the episode ended at step t, so truncations bootstrap from the right state even though the
environment has already auto-reset). ``terminated`` (goal or unsafe), ``truncated`` (time limit), ``done``
(terminated or truncated) and ``unsafe`` (the transition into the unsafe terminal state, cost == 1) are masks,
bool or float (non-zero is True).

NaN / huge-value safety: every masked quantity is removed with ``jnp.where`` selection, never by multiplying
with a 0 weight, so a NaN or +-inf reward at an unsafe step (or a NaN next value at a terminal step) cannot
leak into the outputs of :func:`masked_gae` or :func:`masked_mc`. This is what makes MCPO bit-for-bit
independent of the unsafe reward (see :mod:`mcpo_jax.algo.reward_heads`).

All functions are pure and jittable; ``gamma`` and ``lam`` may be traced scalars (swept or vmapped).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from mcpo_jax.algo.ops.masks import as_mask, float_dtype


def _td_residuals(rewards, values, next_values, terminated, gamma):
    """delta_t = rewards[t] + gamma * (1 - terminated[t]) * next_values[t] - values[t] (Eq. 13's residual).

    The bootstrap of a terminated step is removed by selection, so next_values there may hold anything.
    """
    rewards = jnp.asarray(rewards)
    values = jnp.asarray(values)
    next_values = jnp.asarray(next_values)
    dtype = float_dtype(rewards, values, next_values)
    rewards, values, next_values = (a.astype(dtype) for a in (rewards, values, next_values))
    bootstrap = jnp.where(as_mask(terminated), jnp.zeros((), dtype), gamma * next_values)
    return rewards + bootstrap - values


def _discounted_reverse_sum(deltas: jax.Array, done: jax.Array, decay) -> jax.Array:
    """A_t = deltas[t] + decay * (1 - done[t]) * A_{t+1}, A_T = 0, by a reverse lax.scan over axis 0."""
    decay = jnp.asarray(decay, deltas.dtype)

    def step(carry, inp):
        delta, d = inp
        adv = delta + jnp.where(d, jnp.zeros((), deltas.dtype), decay * carry)
        return adv, adv

    init = jnp.zeros(deltas.shape[1:], deltas.dtype)
    _, adv = jax.lax.scan(step, init, (deltas, done), reverse=True)
    return adv


@jax.jit
def gae(
    rewards: ArrayLike,
    values: ArrayLike,
    next_values: ArrayLike,
    terminated: ArrayLike,
    done: ArrayLike,
    *,
    gamma: float | ArrayLike,
    lam: float | ArrayLike,
) -> jax.Array:
    """Generalized advantage estimate (paper Eq. 13), time-major ``[T, N]``.

    delta_t = rewards[t] + gamma * (1 - terminated[t]) * next_values[t] - values[t]
    A_t = delta_t + gamma * lam * (1 - done[t]) * A_{t+1},  A_T = 0 past the segment end

    The bootstrap past the segment cut and past truncations lives in ``next_values``.
    """
    deltas = _td_residuals(rewards, values, next_values, terminated, gamma)
    return _discounted_reverse_sum(deltas, as_mask(done), gamma * lam)


@jax.jit
def masked_gae(
    rewards: ArrayLike,
    values: ArrayLike,
    next_values: ArrayLike,
    terminated: ArrayLike,
    done: ArrayLike,
    unsafe: ArrayLike,
    *,
    gamma: float | ArrayLike,
    lam: float | ArrayLike,
) -> jax.Array:
    """Masked GAE (paper Eq. 14): as :func:`gae`, with the TD residual of every transition into the unsafe
    state (``unsafe[t]``) set to zero, A_t = sum_k (gamma lam)^k 1(s_{t+k+1} != s_unsafe) delta_{t+k}.

    Since an unsafe transition is terminal, A_t = 0 at that step and the earlier steps of the episode only see
    the residuals before it; the unsafe reward is read nowhere. The residual is removed by ``jnp.where``, so
    even a NaN or infinite unsafe reward leaves the output bit-for-bit unchanged.
    """
    deltas = _td_residuals(rewards, values, next_values, terminated, gamma)
    deltas = jnp.where(as_mask(unsafe), jnp.zeros((), deltas.dtype), deltas)
    return _discounted_reverse_sum(deltas, as_mask(done), gamma * lam)


@jax.jit
def masked_mc(
    rewards: ArrayLike,
    values: ArrayLike,
    next_values: ArrayLike,
    terminated: ArrayLike,
    truncated: ArrayLike,
    done: ArrayLike,
    unsafe: ArrayLike,
    *,
    gamma: float | ArrayLike,
) -> tuple[jax.Array, jax.Array]:
    """Masked Monte Carlo advantages (paper Section 4.4.4, third estimator): ``(advantages, weights)``.

    Both outputs are ``[T, N]``.

    A_t = G_t - values[t] with G_t the discounted return from step t to the end of its episode inside the
    segment:
        G_t = rewards[t] + gamma * X_t,
        X_t = 0                    if the episode terminated at t (goal or unsafe),
              next_values[t]       if it was truncated at t (V(final_obs): the return past a time limit is
                                   unknown, so it is bootstrapped),
              next_values[T-1]     at the segment cut t = T - 1 with the episode still running (same reason),
              G_{t+1}              otherwise.
    A sample whose episode ends unsafe inside the segment is dismissed, as the paper prescribes for G_t:
    advantage 0 and weight 0 (the unsafe step itself included). All other samples have weight 1.

    Decision on episodes cut by the segment end: whether they will end unsafe cannot be known, so they are
    kept (weight 1) and bootstrapped from V at the cut; likewise truncated episodes (they did not end unsafe).
    Note that this conditions the kept samples on "no unsafe end seen", which is the estimator's known
    bias/variance trade-off (many samples are dismissed when risk is high); the weights let the caller
    normalise over kept samples.

    An episode ends at t when ``done[t] | terminated[t] | truncated[t]`` (``done`` should already be the OR of
    the other two; the OR only makes the function robust to a caller that passes them separately). Every
    dismissed or unread quantity is removed by ``jnp.where``, so the unsafe reward (even NaN / inf) never
    reaches the output.
    """
    rewards = jnp.asarray(rewards)
    values = jnp.asarray(values)
    next_values = jnp.asarray(next_values)
    dtype = float_dtype(rewards, values, next_values)
    rewards, values, next_values = (a.astype(dtype) for a in (rewards, values, next_values))
    term = as_mask(terminated)
    end = as_mask(done) | term | as_mask(truncated)
    unsafe = as_mask(unsafe)
    gamma = jnp.asarray(gamma, dtype)
    zero = jnp.zeros((), dtype)

    # The segment cut acts as a bootstrapped episode end for the return (not for the unsafe flag: unknown).
    last = jnp.zeros(end.shape, bool).at[-1].set(True)
    ret_end = end | last

    def step(carry, inp):
        g_next, unsafe_next = carry
        r, nv, te, re, e, u = inp
        tail = jnp.where(te, zero, jnp.where(re, nv, g_next))
        g = r + gamma * tail
        ends_unsafe = u | (~e & unsafe_next)
        return (g, ends_unsafe), (g, ends_unsafe)

    init = (jnp.zeros(rewards.shape[1:], dtype), jnp.zeros(rewards.shape[1:], bool))
    _, (returns, dismissed) = jax.lax.scan(
        step, init, (rewards, next_values, term, ret_end, end, unsafe), reverse=True
    )
    advantages = jnp.where(dismissed, zero, returns - values)
    weights = jnp.where(dismissed, zero, jnp.ones((), dtype))
    return advantages, weights
