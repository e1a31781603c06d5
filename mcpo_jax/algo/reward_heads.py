"""MCPO's reward-head value model: n-step reward-head targets and masks, value from heads (paper Eqs. 15-17).

MCPO writes the value as a discounted sum of per-step reward estimates (Eq. 15), truncated after n steps with
a bootstrap head (Eq. 17). The network has n + 1 outputs per state s_t:

* heads k < n: R_k(s_t) estimates the expected reward ``rewards[t+k]`` (r_{t+k+1} in the paper), with reward 0
  after the episode has ended;
* head n (bootstrap): R_n(s_t) estimates V(s_{t+n}), the value of the state n steps later (0 after the end).

so that ``V(s_t) = sum_{k<n} gamma^k R_k(s_t) + gamma^n R_n(s_t)`` (:func:`head_discounts` are the weights).
The prediction errors are masked (Eq. 16) so that no reward observed on or after a transition into the unsafe state is
learned.

Targets and weights (design.md, "Algorithm"), for sample t, with e_t the first step >= t at which an episode
ends (terminated or truncated), and j = t + k:

head k < n
    * running at j (no end at steps t..j-1, i.e. e_t >= j) and j < T: target ``rewards[j]``, weight 1, except
      weight 0 when step j itself is the unsafe transition (Eq. 16 masks the unsafe step's own reward too). A
      truncation *at* j still has a valid reward (weight 1);
    * ended before j at a goal (terminated and not unsafe): target 0, weight 1 (the episode pays nothing
      more);
    * ended before j unsafe, or truncated before j: weight 0;
    * running at the segment cut and j >= T: weight 0 (unknown).
head n (j = t + n)
    * running at j (e_t >= j) and j < T: target ``old_values[j]`` = V_old(obs[j]), weight 1. This includes a
      state obs[j] from which the unsafe transition is taken (e_t = j, unsafe): its value under the MCPO model
      contains no unsafe reward;
    * ended before j at a goal: target 0, weight 1; ended before j unsafe or truncated: weight 0;
    * running at the segment cut and j >= T: weight 0.

Decision (design.md is silent on the combination): once the episode has ended at a goal inside the segment,
the "target 0, weight 1" rule also holds for j >= T. The reward there is known to be 0, so nothing is unknown
and the sample is kept; "past the segment, weight 0" applies to episodes still running at the cut. Masked
entries have target exactly 0.

Why MCPO is exactly invariant to the unsafe reward
--------------------------------------------------
The unsafe reward is ``rewards[t_u]`` at an unsafe step t_u. It enters no target with non-zero weight: the
heads k < n read ``rewards[j]`` only for j <= e_t, and j = e_t = t_u is masked; every later j of that episode
is masked too; no other episode's sample reads it (the gather stops at the sample's own episode end). The
targets are selected with ``jnp.where``, so the masked entries are exactly 0 whatever the unsafe reward is
(even -5000, inf or NaN: no ``0 * NaN``). The weights depend only on the masks. The bootstrap head reads
``old_values``, the outputs of a model fitted only to such targets. In :func:`mcpo_jax.algo.advantages.masked_gae`
the unsafe step's residual is replaced (not multiplied) by 0 and the steps before it never read
``rewards[t_u]``. Hence the value targets, the value fit, the value model, the advantages and thus the whole
MCPO update are bit-for-bit independent of ``unsafe_reward`` (only the cost side sees the unsafe transition,
through its cost of 1).

Inputs are time-major ``[T, N]`` (any trailing batch shape works; time is axis 0), masks bool or float.
Outputs have the heads as the last axis, ``[T, N, n + 1]``. ``n`` is a static Python int >= 1; n > T is
allowed. The construction is fully vectorised: a reverse cumulative minimum gives e_t for every t, then
``[T, n + 1]`` index arrays are gathered with clipping and masked.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from mcpo_jax.algo.ops.masks import as_mask, float_dtype


@functools.partial(jax.jit, static_argnames="n")
def head_targets(
    rewards: ArrayLike,
    terminated: ArrayLike,
    truncated: ArrayLike,
    unsafe: ArrayLike,
    old_values: ArrayLike,
    n: int,
) -> tuple[jax.Array, jax.Array]:
    """Reward-head targets and weights (paper Eqs. 16-17; rules in the module docstring).

    Args:
        rewards: ``[T, N]``, ``rewards[t]`` is the reward of the transition taken at step t.
        terminated: ``[T, N]`` mask, goal or unsafe end at step t.
        truncated: ``[T, N]`` mask, time-limit end at step t.
        unsafe: ``[T, N]`` mask, step t is the transition into the unsafe state (it ends the episode).
        old_values: ``[T, N]``, V_old(obs[t]) from the value model before this iteration's fit.
        n: number of reward heads (static int >= 1); head n is the bootstrap head.

    Returns:
        ``(targets, weights)``, each ``[T, N, n + 1]``; masked entries have target 0 and weight 0.
    """
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n must be a static Python int >= 1, got {n!r}")
    rewards = jnp.asarray(rewards)
    old_values = jnp.asarray(old_values)
    dtype = float_dtype(rewards, old_values)
    rewards = rewards.astype(dtype)
    old_values = old_values.astype(dtype)
    unsafe = as_mask(unsafe)
    goal = as_mask(terminated) & ~unsafe
    end = goal | unsafe | as_mask(truncated)

    T = rewards.shape[0]
    rest = rewards.shape[1:]
    bcast = (slice(None),) + (None,) * len(rest)  # [T] -> [T, 1, ...]

    # e_t: first end at or after t (T when the episode runs past the segment cut).
    steps = jnp.arange(T)
    end_idx = jnp.where(end, steps[bcast], T)
    e = jax.lax.cummin(end_idx, axis=0, reverse=True)  # [T, *rest]
    e_c = jnp.minimum(e, T - 1)
    ended_in_seg = e < T
    goal_end = ended_in_seg & jnp.take_along_axis(goal, e_c, axis=0)
    unsafe_end = ended_in_seg & jnp.take_along_axis(unsafe, e_c, axis=0)

    # j = t + k for every head, as [T, *rest, n + 1].
    k = jnp.arange(n + 1)
    j_tk = steps[:, None] + k[None, :]  # [T, n + 1]
    j = j_tk.reshape((T,) + (1,) * len(rest) + (n + 1,))
    e_ = e[..., None]
    running = (j <= e_) & (j < T)
    after_goal = goal_end[..., None] & (j > e_)
    is_boot = k == n

    # Heads k < n read rewards[j]; the bootstrap head reads old_values[j].
    j_c = jnp.minimum(j_tk, T - 1)
    r_g = jnp.moveaxis(jnp.take(rewards, j_c, axis=0), 1, -1)  # [T, *rest, n + 1]
    v_g = jnp.moveaxis(jnp.take(old_values, j_c[:, n:], axis=0), 1, -1)  # [T, *rest, 1]
    gathered = jnp.where(is_boot, v_g, r_g)

    # The unsafe transition's own reward is masked (Eq. 16); the bootstrap state before it is not.
    unsafe_here = unsafe_end[..., None] & (j == e_) & ~is_boot
    valid_read = running & ~unsafe_here
    zero = jnp.zeros((), dtype)
    targets = jnp.where(valid_read, gathered, zero)
    weights = (valid_read | after_goal).astype(dtype)
    return targets, weights


def head_discounts(gamma: float | ArrayLike, n: int, dtype: Any = jnp.float32) -> jax.Array:
    """The weights of the heads in V(s): ``[1, gamma, ..., gamma^(n-1), gamma^n]`` (Eqs. 15 and 17).

    Eq. (17) of the paper writes the bootstrap term as E[V(s_{t+n+1})] without a gamma^n factor, which indexes
    the bootstrap state one step late (heads 0..n-1 already cover rewards r_{t+1}..r_{t+n}, so the remaining
    return starts at s_{t+n}) and drops its discount. Here the consistent form is used: R_n(s_t) estimates
    V(s_{t+n}) (see :func:`head_targets`) and is discounted by gamma^n."""
    return jnp.power(jnp.asarray(gamma, dtype), jnp.arange(n + 1, dtype=dtype))


def head_loss(pred: ArrayLike, targets: ArrayLike, weights: ArrayLike) -> jax.Array:
    """The masked squared error of the value model's outputs (Eq. 16 for MCPO's heads; one output for CPO):
    ``sum(w * (pred - target)^2) / max(sum(w), 1)``. Masked entries must hold finite values (the value fit sets
    their targets to 0), since they are multiplied by their weight 0 rather than selected out."""
    return jnp.sum(weights * (pred - targets) ** 2) / jnp.maximum(jnp.sum(weights), 1.0)
