"""Bootstrap values V(next_obs[t]) of a rollout segment without a second pass of the network.

In an auto-reset rollout ``next_obs[t]`` (the true next observation, ``final_obs`` at episode ends) equals
``obs[t + 1]`` unless the episode ended at ``t``. So ``V(next_obs[t]) = V(obs[t + 1])``, already computed
for the advantages, except at episode ends and at the segment's last step. Terminated transitions do
not bootstrap (Eq. 13 multiplies their next value by 0), so the network is needed only at the last step
(``N`` rows) and at truncations (time limits: at most ``ceil(T / max_steps)`` per env), which are
gathered into a buffer of static size ``capacity``. Should a batch hold more truncations than that,
the whole ``V(next_obs)`` is computed instead (``vmap_cond.run_if``), so the result is exact in every
case. At a terminated step the returned value is ``V(obs[t + 1])``, a finite number that every
estimator multiplies by 0 or ignores.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from mcpo_jax.algo.ops.vmap_cond import run_if

Array = jax.Array


def next_values(value_fn: Callable[[Array], Array], values: Array, next_obs: Array, truncated: Array,
                capacity: int) -> Array:
    """``[T, N]`` values of ``next_obs`` for the bootstrap, given ``values = value_fn(obs)`` ``[T, N]``.

    ``value_fn`` maps observations ``[M, obs_dim]`` to values ``[M]``; ``next_obs`` is ``[T, N, obs_dim]``,
    ``truncated`` ``[T, N]`` (time-limit ends). Equal to ``value_fn(next_obs)`` wherever the transition
    did not terminate (see the module docstring).
    """
    t_len, n = values.shape
    obs_dim = next_obs.shape[-1]
    last = value_fn(next_obs[-1])
    out = jnp.concatenate([values[1:], last[None].astype(values.dtype)], axis=0).reshape(-1)
    inner = jnp.asarray(truncated, bool).at[-1].set(False).reshape(-1)  # the last step is done above
    capacity = max(1, min(int(capacity), (t_len - 1) * n))
    rows = next_obs.reshape(t_len * n, obs_dim)
    (idx,) = jnp.nonzero(inner, size=capacity, fill_value=0)
    count = jnp.sum(inner)
    vals = value_fn(rows[idx]).astype(values.dtype)
    slot = jnp.where(jnp.arange(capacity) < count, idx, t_len * n)  # unused slots scatter out of range
    out = out.at[slot].set(vals, mode="drop")
    overflow = count > capacity
    full = run_if(overflow, lambda r: value_fn(r).astype(values.dtype), rows)  # NaN unless overflow
    out = jnp.where(overflow & inner, full, out)
    return out.reshape(t_len, n)


def truncation_capacity(num_envs: int, num_steps: int, max_steps: int | None) -> int:
    """Buffer rows for :func:`next_values`: ``num_envs * ceil(num_steps / max_steps)`` truncations at most
    when the env's time limit ``max_steps`` is static, else ``num_envs`` (more fall back to a full pass)."""
    if max_steps is None or max_steps < 1:
        return num_envs
    return num_envs * -(-num_steps // max_steps)
