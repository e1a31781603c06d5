"""The life-table estimate of J_C and L (``Config.cost_estimator="life_table"``), against a Python loop over the
ages and against the exact fall probability of simulated episodes; its validation and its place in ``estimate``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from mcpo_jax.algo import constraint, update
from mcpo_jax.config import Config

life_table = jax.jit(constraint.life_table, static_argnums=(3, 4))


def loop_life_table(age, cost, terminated, horizon, bins):
    """The estimate as a plain loop: bins of ages ``(round(b H / K), round((b + 1) H / K)]``, per-bin rates, empty
    bins filled from the nearest observed younger (else the youngest observed) bin, then one age at a time."""
    edges = [round(b * horizon / bins) for b in range(bins + 1)]
    n, e, k = [0] * bins, [0.0] * bins, [0.0] * bins
    for a, c, t in zip(np.ravel(age), np.ravel(cost), np.ravel(terminated), strict=True):
        b = next((i for i in range(bins) if a <= edges[i + 1]), bins - 1)
        n[b] += 1
        e[b] += float(t)
        k[b] += float(c)
    observed = [i for i in range(bins) if n[i] > 0]
    j_c, length, alive = 0.0, 0.0, 1.0
    for a in range(1, horizon + 1):
        b = next(i for i in range(bins) if a <= edges[i + 1])
        src = max([i for i in observed if i <= b], default=observed[0])
        length += alive
        j_c += alive * k[src] / n[src]
        alive *= 1.0 - e[src] / n[src]
    return j_c, length


@pytest.mark.parametrize(("horizon", "bins"), [(50, 1), (50, 7), (1000, 20)])
def test_life_table_against_a_loop_over_the_ages(horizon, bins) -> None:
    rng = np.random.default_rng(horizon + bins)
    age = rng.integers(1, horizon // 2 + 1, size=(40, 16))  # the older half of the ages is never observed
    age[0, :3] = horizon  # but its last bin is
    terminated = rng.random(age.shape) < 0.05
    cost = np.where(terminated, rng.random(age.shape) < 0.6, 0.0).astype(np.float32)  # the unsafe flag
    got = life_table(jnp.asarray(age), jnp.asarray(cost), jnp.asarray(terminated), horizon, bins)
    np.testing.assert_allclose([float(x) for x in got], loop_life_table(age, cost, terminated, horizon, bins),
                               rtol=2e-5)
    # a per-step cost on every step (the CMDP constraint): J_C is the expected episode cost
    cost = rng.random(age.shape).astype(np.float32)
    got = life_table(jnp.asarray(age), jnp.asarray(cost), jnp.asarray(terminated), horizon, bins)
    np.testing.assert_allclose([float(x) for x in got], loop_life_table(age, cost, terminated, horizon, bins),
                               rtol=2e-5)


def test_life_table_estimates_the_fall_probability_of_simulated_episodes() -> None:
    """Episodes with an age-dependent unsafe hazard and a safe ending: the estimate from one batch of 2,000
    envs x 100 steps is within 3 s.e. of the exact P(unsafe within the horizon)."""
    horizon, n_envs, steps = 200, 2000, 100
    ages = np.arange(1, horizon + 1)
    h_unsafe, h_safe = 0.001 + 0.01 * ages / horizon, np.full(horizon, 0.002)
    alive = np.concatenate([[1.0], np.cumprod(1.0 - h_unsafe - h_safe)[:-1]])
    exact = float(np.sum(alive * h_unsafe))
    rng = np.random.default_rng(0)
    age = rng.integers(1, horizon + 1, size=n_envs)  # envs mid-episode, as after many iterations
    rec_age, rec_term, rec_unsafe = (np.zeros((steps, n_envs)) for _ in range(3))
    for t in range(steps):
        u = rng.random(n_envs)
        unsafe, term = u < h_unsafe[age - 1], u < h_unsafe[age - 1] + h_safe[age - 1]
        rec_age[t], rec_term[t], rec_unsafe[t] = age, term, unsafe
        age = np.where(term | (age == horizon), 1, age + 1)  # a termination or the horizon resets the env
    j_c, _ = life_table(jnp.asarray(rec_age, jnp.int32), jnp.asarray(rec_unsafe, jnp.float32),
                        jnp.asarray(rec_term, bool), horizon, 20)
    se = float(np.sqrt(exact * (1 - exact) / rec_term.sum()))  # about the s.e. of a share of that many episodes
    assert abs(float(j_c) - exact) < 3 * se, (float(j_c), exact, se)


def test_life_table_value_in_either_units() -> None:
    age = jnp.asarray([[1, 2, 3, 4]], jnp.int32)
    cost = jnp.asarray([[0.0, 0.0, 1.0, 0.0]])
    term = jnp.asarray([[False, False, True, False]])
    j_c, length = life_table(age, cost, term, 4, 4)
    c, j, l_, window = constraint.life_table_value(age, cost, term, 4, 4, jnp.float32(0.3))
    assert window is None and float(j) == float(j_c) == 1.0 and float(l_) == float(length) == 3.0
    np.testing.assert_allclose(float(c), (1.0 - 0.7) / 3.0, rtol=1e-6)
    c, *_ = constraint.life_table_value(age, cost, term, 4, 4, jnp.float32(0.3), jnp.float32(0.5), per_sample=False)
    np.testing.assert_allclose(float(c), 1.0 - 0.5, rtol=1e-6)


def test_life_table_options_are_validated_before_anything_compiles() -> None:
    with pytest.raises(ValueError, match="cost_estimator must be one of episodes, life_table; got 'lifetable'"):
        Config(cost_estimator="lifetable")
    with pytest.raises(ValueError, match="life_table_bins must be an integer >= 1, got 0"):
        Config(life_table_bins=0)
    with pytest.raises(ValueError, match="cost_window > 1 pools ended episodes"):
        Config(cost_estimator="life_table", cost_window=3)
    env, ep = envs_jax.make("LakeWorld", max_steps=12)
    with pytest.raises(ValueError, match=r"life_table_bins must be <= the env's max_steps \(12\), got 20"):
        update.make_static(Config(cost_estimator="life_table"), env, ep)


def test_estimate_uses_the_life_table_of_the_batch() -> None:
    """In ``estimate``: J_C and L from the life table of the batch's ages, unsafe flags and terminations."""
    config = Config(algo="cpo", cost_estimator="life_table", life_table_bins=4, num_envs=8, num_steps=24, hidden=(8,),
                    value_minibatches=2)
    env, ep = envs_jax.make("LakeWorld", max_steps=12, random_start=True, rho=0.9)
    static = update.make_static(config, env, ep)
    hp = config.hyperparams()

    @jax.jit
    def go(key):
        state = update.init(static, key, hp, ep)
        _, batch, stats = update.collect(static, state.params["policy"], state.env, ep, key)
        return batch, stats, update.estimate(static, hp, state, batch, stats)

    batch, stats, est = go(jax.random.PRNGKey(3))
    assert np.asarray(batch.unsafe).any() and np.asarray(batch.truncated).any()  # truncations are no terminations
    j_c, length = loop_life_table(np.asarray(stats.length), np.asarray(batch.unsafe, np.float32),
                                  np.asarray(batch.terminated), 12, 4)
    np.testing.assert_allclose([float(est.cost_estimate), float(est.length_estimate)], [j_c, length], rtol=2e-5)
    np.testing.assert_allclose(float(est.c), (j_c - (1.0 - config.delta)) / length, rtol=2e-5)
