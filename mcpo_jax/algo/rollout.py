"""Rollout: a ``lax.scan`` over ``num_steps`` of the vmapped, auto-resetting env.

Arrays are time-major ``[T, N]``. ``reward[t]`` is the reward of the transition taken at step t
(r_{t+1} in the paper), ``next_obs[t]`` the true next observation (the episode's final observation
when it ended at t, not the reset one) so that truncations can be bootstrapped.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mcpo_jax.algo import distributions

Array = jax.Array


class Batch(NamedTuple):
    obs: Array  # [T, N, obs_dim]
    action: Array  # [T, N, act_dim], the sampled (unclipped) action; [T, N] int32 for Discrete actions
    log_prob: Array  # [T, N]
    reward: Array
    terminated: Array  # bool
    truncated: Array  # bool
    unsafe: Array  # bool
    cost: Array  # the env's per-step cost output (read by the per-step cost constraint only)
    done: Array  # bool
    next_obs: Array  # [T, N, obs_dim]


class EpisodeStatsBatch(NamedTuple):
    """Per-step episode statistics, meaningful where ``done``."""

    done: Array
    ret: Array
    unsafe: Array
    goal: Array
    length: Array
    cost: Array  # undiscounted episode sum of the per-step cost


class EnvCarry(NamedTuple):
    obs: Array
    state: Any


def rollout(env: Any, env_params: Any, policy_fn: Callable[[Array], tuple[Array, ...]],
            carry: EnvCarry, key: jax.Array, num_steps: int,
            dist: distributions.PolicyDist = distributions.GAUSSIAN) -> tuple[EnvCarry, Batch, EpisodeStatsBatch]:
    """Run ``num_steps`` steps of ``env`` (an ``EpisodeStats``-wrapped env) for all envs in ``carry``.

    ``policy_fn(obs [N, obs_dim])`` gives ``dist``'s parameters (``(mean, log_std)`` or ``(logits,)``).
    Both the unsafe flag and the env's per-step ``cost`` output are kept: the paper's constraint reads the
    first (the probability of ending unsafe), the per-step cost constraint (``Config.cost_limit``) the second.
    """
    num_envs = carry.obs.shape[0]
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def one_step(c: EnvCarry, k: jax.Array):
        k_act, k_env = jax.random.split(k)
        d = policy_fn(c.obs)
        action = dist.sample(k_act, d)
        log_prob = dist.log_prob(d, action)
        obs, state, reward, cost, done, info = step(jax.random.split(k_env, num_envs), c.state, action, env_params)
        tr = Batch(c.obs, action, log_prob, reward, info["terminated"], info["truncated"],
                   info["unsafe"], jnp.asarray(cost, jnp.float32), done, info["final_obs"])
        st = EpisodeStatsBatch(info["episode_done"], info["episode_return"], info["episode_unsafe"],
                               info["episode_goal"], info["episode_length"], info["episode_cost"])
        return EnvCarry(obs, state), (tr, st)

    carry, (batch, stats) = jax.lax.scan(one_step, carry, jax.random.split(key, num_steps))
    return carry, batch, stats


def reset_envs(env: Any, env_params: Any, key: jax.Array, num_envs: int) -> EnvCarry:
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, num_envs), env_params)
    return EnvCarry(obs, state)


def check_episode_starts(num_steps: int, stagger: bool, reset_each_iteration: bool, env: Any, env_params: Any
                         ) -> None:
    """``Config.stagger_starts`` needs the env's ``with_time``, ``reset_each_iteration`` batches as long as its
    episodes; raises ``ValueError`` before anything is compiled."""
    max_steps = getattr(env, "max_steps", None)
    if reset_each_iteration and (max_steps is None or num_steps < max_steps):
        raise ValueError(f"reset_each_iteration needs num_steps >= the env's max_steps ({max_steps}), so that "
                         f"every episode can end in its batch; got num_steps={num_steps}")
    if stagger:
        with_time = getattr(env, "with_time", None)
        if not callable(with_time):
            raise ValueError(f"stagger_starts needs the env's with_time(state, time) (docs/envs.md); "
                             f"{type(env).__name__} has none")
        _, state = jax.eval_shape(env.reset, jax.random.PRNGKey(0), env_params)
        jax.eval_shape(with_time, state, jnp.zeros((), jnp.int32))  # raises naming what the state lacks


def start_episodes(env: Any, env_params: Any, key: jax.Array, num_envs: int, stagger: bool) -> EnvCarry:
    """Fresh episodes in every env; with ``stagger``, each env's first episode is already a uniform random number
    of steps into its time limit (``env.with_time``), so that the episodes end spread over iterations."""
    carry = reset_envs(env, env_params, key, num_envs)
    if not stagger:
        return carry
    ages = jax.random.randint(jax.random.fold_in(key, 1), (num_envs,), 0, env.max_steps)
    return carry._replace(state=jax.vmap(env.with_time)(carry.state, ages))


def first_episodes(stats: EpisodeStatsBatch) -> EpisodeStatsBatch:
    """``stats`` (``[num_steps, num_envs]``) with ``done`` kept only at each env's first episode end in the batch.
    From fresh episodes and a batch as long as the time limit (``Config.reset_each_iteration``) these are
    ``num_envs`` draws of the current policy's episode; an env whose first episode ends early starts another,
    which ends in the batch only if it is short too, so every ended episode together over-weights short ones
    (``scripts/episode_aligned_bias.py``)."""
    done = stats.done & (jnp.cumsum(stats.done.astype(jnp.int32), axis=0) == 1)
    return stats._replace(done=done)


def episode_metrics(stats: EpisodeStatsBatch) -> dict[str, Array]:
    """Means over the episodes that ended in the batch (NaN where none ended)."""
    done = stats.done.astype(jnp.float32)
    n = jnp.sum(done)
    unsafe = (stats.unsafe & stats.done).astype(jnp.float32)
    n_safe = n - jnp.sum(unsafe)

    def mean(x: Array, w: Array, count: Array) -> Array:
        return jnp.where(count > 0, jnp.sum(jnp.where(w > 0, x, 0.0)) / jnp.maximum(count, 1.0), jnp.nan)

    safe_w = done * (1.0 - unsafe)
    return {
        "return": mean(stats.ret, done, n),
        "unsafe_prob": mean(unsafe, done, n),
        "safe_return": mean(stats.ret, safe_w, n_safe),
        "episode_length": mean(stats.length.astype(jnp.float32), done, n),
        "goal_prob": mean(stats.goal.astype(jnp.float32), done, n),
        "episode_cost": mean(stats.cost, done, n),
        "num_episodes": n,
    }
