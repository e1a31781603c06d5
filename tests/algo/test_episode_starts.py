"""Whose episodes J_C measures: ``Config.stagger_starts`` and ``Config.reset_each_iteration``, counted against the
hand count of a walk that only ends at its 12-step time limit."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from walk_env import MAX_STEPS, Walk

from mcpo_jax import Config, make_train
from mcpo_jax.algo import update

ENV = Walk()
SAFE = ENV.default_params.replace(risk=jnp.zeros((), jnp.float32))  # no unsafe end: every episode lasts 12 steps


def _episodes(**fields) -> np.ndarray:
    # a small program (the counts do not depend on the learning): compiling is this test's cost
    config = Config(algo="cpo", num_envs=64, num_iterations=3, value_minibatches=1, value_epochs=1, cg_iters=1,
                    line_search_steps=1, hidden=(4,), **fields)
    _, metrics = jax.jit(make_train(config, ENV, SAFE))(jax.random.PRNGKey(0))
    return np.asarray(metrics["num_episodes"])


def test_synchronised_starts_end_together():
    """The defaults: every env starts at step 0, so all 64 episodes end in the third batch of 4 steps."""
    np.testing.assert_array_equal(_episodes(num_steps=4), [0, 0, 64])


def test_staggered_starts_spread_the_ends_over_iterations():
    """Each env's first episode starts at a random step in [0, 12), so it ends once within the first 12 steps:
    64 ends over the three batches of 4 steps, in every one of them (a third each in expectation)."""
    counts = _episodes(num_steps=4, stagger_starts=True)
    assert counts.sum() == 64 and np.all(counts >= 8), counts
    static = update.make_static(Config(algo="cpo", num_envs=64, num_steps=4, stagger_starts=True,
                                       value_minibatches=2), ENV, SAFE)
    times = np.asarray(update.init(static, jax.random.PRNGKey(0), static.config.hyperparams(), SAFE)
                       .env.state.env_state.time)
    assert times.min() >= 0 and times.max() < MAX_STEPS and len(np.unique(times)) > 6


def test_reset_each_iteration_starts_fresh_episodes():
    """Batches of 18 steps: with a reset at each iteration every env ends one episode at step 12 of each batch
    and the next is cut at the batch end; without it the second episode (steps 12-17) ends 6 steps into the
    second batch and a third ends at its last step (2 per env), and the fourth, started with the third batch,
    ends at its step 12."""
    np.testing.assert_array_equal(_episodes(num_steps=18, reset_each_iteration=True), [64, 64, 64])
    np.testing.assert_array_equal(_episodes(num_steps=18), [64, 128, 64])


def test_episode_start_options_are_checked_before_compiling():
    with pytest.raises(ValueError, match=r"reset_each_iteration needs num_steps >= the env's max_steps \(12\)"):
        update.make_static(Config(num_steps=4, reset_each_iteration=True, value_minibatches=2), ENV, SAFE)
    with pytest.raises(ValueError, match="set one of them"):
        Config(stagger_starts=True, reset_each_iteration=True)
    with pytest.raises(ValueError, match="stagger_starts must be True or False"):
        Config(stagger_starts=1)


def _first_episode_shares(done: np.ndarray, unsafe: np.ndarray) -> tuple[float, float]:
    """A plain loop over ``[steps, envs]``: the unsafe share of each env's first ended episode, and of all."""
    first, every = [], []
    for i in range(done.shape[1]):
        ends = [bool(unsafe[t, i]) for t in range(done.shape[0]) if done[t, i]]
        first.append(ends[0])
        every += ends
    return float(np.mean(first)), float(np.mean(every))


def test_reset_each_iteration_takes_j_c_and_the_log_from_each_envs_first_episode():
    """With falls, an env whose first episode ends early starts a second, which ends in the 12-step batch only
    by a fall: J_C of every ended episode reads high. The estimate of the first update and its logged unsafe
    probability are set against the first episodes of an independent batch of the same (initial) policy, and
    the all-episodes share is far from them."""
    num_envs = 16384
    config = Config(algo="cpo", num_envs=num_envs, num_steps=MAX_STEPS, num_iterations=1, value_minibatches=1,
                    value_epochs=1, cg_iters=1, line_search_steps=1, hidden=(4,), reset_each_iteration=True)
    params = ENV.default_params
    static = update.make_static(config, ENV, params)
    hp = config.hyperparams()
    state = update.init(static, jax.random.PRNGKey(0), hp, params)
    _, metrics = jax.jit(lambda s: update.update(static, hp, params, s))(state)
    k_reset, k_roll = jax.random.split(jax.random.PRNGKey(7))
    carry = update.reset_envs(static.env, params, k_reset, num_envs)
    collect = jax.jit(lambda p, c, k: update.collect(static, p, c, params, k))
    _, _, stats = collect(state.params["policy"], carry, k_roll)
    done, unsafe = np.asarray(stats.done), np.asarray(stats.unsafe)
    assert done.any(axis=0).all()  # every env's first episode ends in the batch (a fall or the time limit)
    first, every = _first_episode_shares(done, unsafe)
    se = np.sqrt(first * (1 - first) / num_envs)
    assert abs(float(metrics["cost_estimate"]) - first) < 4 * np.sqrt(2) * se, (metrics["cost_estimate"], first)
    assert abs(float(metrics["unsafe_prob"]) - first) < 4 * np.sqrt(2) * se, (metrics["unsafe_prob"], first)
    assert int(metrics["num_episodes"]) == num_envs  # one per env
    assert every - first > 6 * se, (every, first)
