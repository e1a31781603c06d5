"""``next_values`` equals the value function applied to every next observation wherever the transition did
not terminate: on synthetic auto-reset segments (truncations below, at and above the buffer size), under
vmap, and on a real LakeWorld rollout (whose next_obs[t] == obs[t + 1] unless the episode ended)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax.wrappers import EpisodeStats
from mcpo_jax.algo.ops.next_values import next_values, truncation_capacity
from mcpo_jax.algo.rollout import reset_envs, rollout


def value_fn(o):
    return jnp.sin(o[..., 0]) + 0.5 * jnp.cos(3.0 * o[..., 1]) * o[..., 0]


def _segment(rng, t_len, n, p_term, p_trunc):
    """An auto-reset segment: obs[t + 1] = next_obs[t] unless the episode ended at t (then a fresh start)."""
    terminated = rng.random((t_len, n)) < p_term
    truncated = (rng.random((t_len, n)) < p_trunc) & ~terminated
    next_obs = rng.normal(size=(t_len, n, 2)).astype(np.float32)
    obs = np.empty_like(next_obs)
    obs[0] = rng.normal(size=(n, 2))
    for t in range(1, t_len):
        ended = terminated[t - 1] | truncated[t - 1]
        obs[t] = np.where(ended[:, None], rng.normal(size=(n, 2)), next_obs[t - 1])
    return obs, next_obs, terminated, truncated


@pytest.mark.parametrize("p_trunc, capacity", [(0.0, 4), (0.05, 64), (0.05, 3), (0.3, 1), (0.3, 10_000)])
def test_next_values_equal_a_full_pass_where_not_terminated(p_trunc, capacity):
    rng = np.random.default_rng(int(p_trunc * 100) + capacity)
    obs, next_obs, terminated, truncated = _segment(rng, 12, 7, 0.1, p_trunc)
    fn = jax.jit(lambda o, no, tr: next_values(value_fn, value_fn(o), no, tr, capacity))
    got = np.asarray(fn(obs, next_obs, truncated))
    want = np.asarray(value_fn(next_obs))
    keep = ~terminated
    np.testing.assert_allclose(got[keep], want[keep], rtol=1e-6, atol=1e-6)
    assert np.all(np.isfinite(got))


def test_next_values_vmapped_with_overflow_in_one_member_only():
    rng = np.random.default_rng(5)
    segs = [_segment(rng, 10, 6, 0.1, p) for p in (0.0, 0.02, 0.5)]  # the last overflows capacity 3
    obs, next_obs, terminated, truncated = (np.stack(x) for x in zip(*segs, strict=True))
    fn = jax.jit(jax.vmap(lambda o, no, tr: next_values(value_fn, value_fn(o), no, tr, 3)))
    got = np.asarray(fn(obs, next_obs, truncated))
    want = np.asarray(value_fn(next_obs))
    np.testing.assert_allclose(got[~terminated], want[~terminated], rtol=1e-6, atol=1e-6)


def test_capacity_bound():
    assert truncation_capacity(500, 100, 100) == 500
    assert truncation_capacity(500, 100, 30) == 2000
    assert truncation_capacity(8, 10, None) == 8


def test_real_rollout_next_obs_is_the_next_rows_obs_unless_done():
    env, params = envs_jax.make("LakeWorld", max_steps=7)
    env = EpisodeStats(env)
    carry = reset_envs(env, params, jax.random.PRNGKey(0), 16)
    policy = lambda o: (jnp.zeros((o.shape[0], 2)), jnp.zeros((2,)))
    _, batch, _ = jax.jit(lambda c, k: rollout(env, params, policy, c, k, 25))(carry, jax.random.PRNGKey(1))
    done = np.asarray(batch.done)
    same = np.all(np.asarray(batch.next_obs[:-1]) == np.asarray(batch.obs[1:]), axis=-1)
    assert np.all(same[~done[:-1]]) and np.asarray(batch.truncated).sum() > 16
    got = next_values(value_fn, value_fn(batch.obs), batch.next_obs, batch.truncated,
                      truncation_capacity(16, 25, 7))
    keep = ~np.asarray(batch.terminated)
    np.testing.assert_allclose(np.asarray(got)[keep], np.asarray(value_fn(batch.next_obs))[keep], rtol=1e-6,
                               atol=1e-6)
