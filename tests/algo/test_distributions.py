"""Diagonal Gaussian: log_prob / entropy against scipy, KL against Monte Carlo, sampling statistics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from mcpo_jax.algo import distributions as D

A = 3


@pytest.fixture
def params():
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(5, A))
    log_std = rng.normal(scale=0.5, size=(A,))
    x = rng.normal(size=(5, A)) * 2.0
    return mean, log_std, x


def test_log_prob_matches_scipy(params):
    mean, log_std, x = params
    got = np.asarray(D.log_prob(mean, log_std, x))
    assert got.shape == (5,)
    ref_norm = stats.norm.logpdf(x, loc=mean, scale=np.exp(log_std)).sum(-1)
    ref_mvn = np.array(
        [stats.multivariate_normal.logpdf(x[i], mean[i], np.diag(np.exp(2 * log_std))) for i in range(5)]
    )
    np.testing.assert_allclose(got, ref_norm, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got, ref_mvn, rtol=1e-5, atol=1e-5)


def test_log_prob_per_sample_log_std(params):
    mean, _, x = params
    log_std = np.random.default_rng(1).normal(scale=0.5, size=(5, A))
    got = np.asarray(D.log_prob(mean, log_std, x))
    ref = stats.norm.logpdf(x, loc=mean, scale=np.exp(log_std)).sum(-1)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)


def test_entropy_matches_scipy_and_broadcasts(params):
    mean, log_std, _ = params
    ref = stats.multivariate_normal(np.zeros(A), np.diag(np.exp(2 * log_std))).entropy()
    got = D.entropy(log_std)
    assert got.shape == ()
    np.testing.assert_allclose(float(got), ref, rtol=1e-5)
    batched = np.asarray(D.entropy(log_std, mean))
    assert batched.shape == (5,)
    np.testing.assert_allclose(batched, np.full(5, ref), rtol=1e-5)


def test_kl_closed_form_matches_monte_carlo():
    rng = np.random.default_rng(2)
    m_p, m_q = rng.normal(size=A), rng.normal(size=A)
    s_p, s_q = rng.normal(scale=0.4, size=A), rng.normal(scale=0.4, size=A)
    got = float(D.kl(m_p, s_p, m_q, s_q))
    xs = m_p + np.exp(s_p) * rng.normal(size=(200_000, A))
    log_ratio = stats.norm.logpdf(xs, m_p, np.exp(s_p)).sum(-1) - stats.norm.logpdf(xs, m_q, np.exp(s_q)).sum(
        -1
    )
    mc, se = log_ratio.mean(), log_ratio.std() / np.sqrt(len(log_ratio))
    assert abs(got - mc) < 4 * se + 1e-4, (got, mc, se)
    # KL is asymmetric, non-negative and zero only for identical distributions.
    assert got > 0
    assert abs(got - float(D.kl(m_q, s_q, m_p, s_p))) > 1e-3
    np.testing.assert_allclose(float(D.kl(m_p, s_p, m_p, s_p)), 0.0, atol=1e-6)


def test_kl_batched_log_std_broadcast(params):
    mean, log_std, _ = params
    mean_q = mean + 0.3
    got = np.asarray(D.kl(mean, log_std, mean_q, log_std - 0.1))
    assert got.shape == (5,)
    sp, sq = np.exp(log_std), np.exp(log_std - 0.1)
    ref = (np.log(sq / sp) + (sp**2 + 0.09) / (2 * sq**2) - 0.5).sum() * np.ones(5)
    np.testing.assert_allclose(got, ref, rtol=1e-5)


def test_sample_statistics():
    mean = jnp.array([1.0, -2.0, 0.5])
    log_std = jnp.array([0.0, -1.0, 0.7])
    xs = D.sample(jax.random.key(0), jnp.broadcast_to(mean, (100_000, A)), log_std)
    assert xs.shape == (100_000, A)
    # 4.5 standard errors: sigma / sqrt(n) for the sample mean, about sigma / sqrt(2 n) for the sample std.
    n, sigma = xs.shape[0], np.exp(np.asarray(log_std, np.float64))
    x = np.asarray(xs, np.float64)
    assert np.all(np.abs(x.mean(0) - np.asarray(mean)) <= 4.5 * sigma / np.sqrt(n)), (x.mean(0), mean)
    assert np.all(np.abs(x.std(0) - sigma) <= 4.5 * sigma / np.sqrt(2 * n)), (x.std(0), sigma)
    # Different keys give different draws; the same key the same draw.
    a = D.sample(jax.random.key(1), mean, log_std)
    b = D.sample(jax.random.key(1), mean, log_std)
    c = D.sample(jax.random.key(2), mean, log_std)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.allclose(np.asarray(a), np.asarray(c))


def test_jit_vmap(params):
    mean, log_std, x = params
    f = jax.jit(jax.vmap(D.log_prob, in_axes=(0, None, 0)))
    np.testing.assert_allclose(
        np.asarray(f(mean, log_std, x)), np.asarray(D.log_prob(mean, log_std, x)), rtol=1e-6
    )
    g = jax.jit(jax.vmap(D.kl, in_axes=(0, None, 0, None)))
    np.testing.assert_allclose(
        np.asarray(g(mean, log_std, x, log_std + 0.2)),
        np.asarray(D.kl(mean, log_std, x, log_std + 0.2)),
        rtol=1e-6,
    )
