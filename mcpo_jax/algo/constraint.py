"""The constraint value of Eq. 9: ``c``, with J_C (the episode cost) and L (the episode length) estimated from the
episodes that ended in the last batches (the paper's) or from a life table of the batch's steps
(``Config.cost_estimator="life_table"``); docs/design.md, "The cost side's options".

Units of ``c``: the cost surrogate is a per-sample mean, and a change of J_C is about L times a change of the
per-sample mean, so by default c = (J_C - d) / L (``per_sample``); with ``constraint_units="per_episode"``
c = J_C - d. Under the paper's constraint d = 1 - delta; with ``Config.cost_limit`` d is that limit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mcpo_jax.algo.rollout import EpisodeStatsBatch, episode_metrics, first_episodes

Array = jax.Array


def constraint_value(stats: EpisodeStatsBatch, cost_estimate: Array, length_estimate: Array, delta: Array,
                     cost_limit: Array | None = None, window: Array | None = None, per_sample: bool = True,
                     confidence: float = 0.0, first_only: bool = False
                     ) -> tuple[Array, Array, Array, Array | None]:
    """``(c, J_C, L, window)``: c = (J_C - d) / L of Eq. 9 in per-sample surrogate units (module docstring;
    ``per_sample=False``: c = J_C - d), with J_C and L of this batch's ended episodes, or the previous ones
    when no episode ended. The paper's constraint (``cost_limit`` None): J_C the share that ended unsafe,
    d = 1 - delta. A per-step cost: J_C the mean episode cost, d = ``cost_limit``.

    ``window`` ``[K, 3]`` (``Config.cost_window`` K > 1): the episode-cost, episode and length sums of the
    last K batches; this batch's replace the oldest, and J_C and L pool the K batches' ended episodes. The
    new window is returned (``None`` without one).

    ``confidence`` z > 0 (``Config.cost_confidence``; without a window): J_C is the upper confidence value
    ``mean + z * sqrt(var / n)`` of the n ended episodes' costs (var their population variance: J(1 - J) under
    the paper's constraint), so that the step aims the estimate's upper bound, not its mean, at d.

    ``first_only`` (``Config.reset_each_iteration``): J_C and L of each env's first episode in the batch
    (:func:`mcpo_jax.algo.rollout.first_episodes`), the batch's draws of the current policy's episode (the
    life-table estimator, :func:`life_table_value`, takes every step of the batch instead)."""
    if first_only:  # a static choice: without it the program is the paper's
        stats = first_episodes(stats)
    m = episode_metrics(stats)
    bound = 1.0 - delta if cost_limit is None else cost_limit
    # each ended episode's cost (unused ops are dropped by XLA when neither branch below reads them)
    cost = (stats.unsafe & stats.done).astype(jnp.float32) if cost_limit is None else stats.cost
    done = stats.done.astype(jnp.float32)
    if window is None:
        ended = m["num_episodes"] > 0
        j_c, length = (m["unsafe_prob"] if cost_limit is None else m["episode_cost"]), m["episode_length"]
        if confidence:  # a static choice: without it the program is the paper's
            n = jnp.maximum(m["num_episodes"], 1.0)
            var = jnp.maximum(jnp.sum(done * cost * cost) / n - (jnp.sum(done * cost) / n) ** 2, 0.0)
            j_c = j_c + confidence * jnp.sqrt(var / n)
    else:
        sums = jnp.stack([jnp.sum(done * cost), jnp.sum(done), jnp.sum(done * stats.length.astype(jnp.float32))])
        window = jnp.concatenate([window[1:], sums[None]])
        total = jnp.sum(window, axis=0)
        ended = total[1] > 0
        j_c, length = total[0] / jnp.maximum(total[1], 1.0), total[2] / jnp.maximum(total[1], 1.0)
    cost_est = jnp.where(ended, j_c, cost_estimate)
    length_est = jnp.where(ended, length, length_estimate)
    c = (cost_est - bound) / jnp.maximum(length_est, 1.0) if per_sample else cost_est - bound
    return c, cost_est, length_est, window


def life_table(age: Array, cost: Array, terminated: Array, horizon: int, bins: int) -> tuple[Array, Array]:
    """``(J_C, L)``: the expected episode cost and length over ``horizon`` steps of the policy that collected
    the batch, from every step's age ``age`` (1 at an episode's first step), per-step cost and termination.

    Ages ``1..horizon`` fall into ``bins`` bins of (near) equal width; in bin ``b`` the per-step termination rate
    is ``h_b`` (terminations / steps at those ages) and the mean per-step cost ``m_b``. An episode alive at an
    age of bin ``b`` is alive at the next with probability ``1 - h_b``, so with ``S_b`` the probability of
    reaching the bin and ``G_b = sum_{j < w_b} (1 - h_b)^j`` its expected steps there: ``J_C = sum_b S_b m_b G_b``
    and ``L = sum_b S_b G_b``. Under the paper's constraint (the cost is the unsafe flag of the terminal step)
    J_C is the probability of ending unsafe within the horizon. A bin with no step takes the rates of the
    nearest observed younger bin (the oldest ages are reached last), or of the youngest observed one.
    Truncations are not terminations: the horizon ends the episode."""
    edges = np.round(np.linspace(0, horizon, bins + 1)).astype(np.int64)
    width = jnp.asarray(np.diff(edges), jnp.float32)
    b = jnp.clip(jnp.searchsorted(jnp.asarray(edges[1:-1]), age.reshape(-1), side="left"), 0, bins - 1)
    onehot = (b[:, None] == jnp.arange(bins)).astype(jnp.float32)
    n = jnp.sum(onehot, axis=0)
    rates = onehot.T @ jnp.stack([terminated.reshape(-1).astype(jnp.float32), cost.reshape(-1)], axis=-1)
    rates = rates / jnp.maximum(n, 1.0)[:, None]
    seen = jnp.where(n > 0, jnp.arange(bins), -1)
    src = jax.lax.cummax(seen)
    src = jnp.where(src >= 0, src, jnp.argmax(n > 0))
    h, m = rates[src, 0], rates[src, 1]
    log_q = jnp.log1p(-jnp.minimum(h, 1.0))  # -inf where every step terminates
    stay = -jnp.expm1(width * log_q)  # 1 - (1 - h)^w: the chance of terminating in the bin
    steps = jnp.where(h > 0, stay / jnp.where(h > 0, h, 1.0), width)  # G_b
    reach = jnp.concatenate([jnp.ones((1,)), jnp.cumprod(1.0 - stay)[:-1]])  # S_b
    return jnp.sum(reach * m * steps), jnp.sum(reach * steps)


def life_table_value(age: Array, cost: Array, terminated: Array, horizon: int, bins: int, delta: Array,
                     cost_limit: Array | None = None, per_sample: bool = True) -> tuple[Array, Array, Array, None]:
    """``(c, J_C, L, None)`` of Eq. 9 as :func:`constraint_value`, with J_C and L from :func:`life_table`
    (``Config.cost_estimator="life_table"``)."""
    j_c, length = life_table(age, cost, terminated, horizon, bins)
    bound = 1.0 - delta if cost_limit is None else cost_limit
    c = (j_c - bound) / jnp.maximum(length, 1.0) if per_sample else j_c - bound
    return c, j_c, length, None
