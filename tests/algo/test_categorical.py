"""The categorical policy of Discrete action spaces, against references that share no code with it.

* log-probabilities, KL and entropy against NumPy sums over the softmax; sampling frequencies against the
  probabilities within 4.5 binomial standard errors;
* the one-backward-pass surrogate gradients (``policy_gradient.surrogate_grads``) against ``jax.vjp``
  through the flax module;
* the Fisher-vector product of ``update.fisher_product`` (the Gauss-Newton form J^T M J) against the dense
  Hessian of the mean KL (``jax.hessian`` of the flattened parameters), with and without damping.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_jax.core import Box, Discrete, Env
from mcpo_jax.algo import distributions as D
from mcpo_jax.algo import policy_gradient, trust_region, update
from mcpo_jax.algo.networks import CategoricalPolicy
from mcpo_jax.config import Config


def _np_log_softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=-1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=-1, keepdims=True))


def test_log_prob_kl_entropy_match_numpy() -> None:
    rng = np.random.default_rng(0)
    lp, lq = rng.normal(size=(50, 4)) * 2, rng.normal(size=(50, 4)) * 2
    a = rng.integers(0, 4, size=50)
    logp, logq = _np_log_softmax(lp), _np_log_softmax(lq)
    p = np.exp(logp)
    np.testing.assert_allclose(D.categorical_log_prob(lp, a), logp[np.arange(50), a], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(D.categorical_kl(lp, lq), (p * (logp - logq)).sum(-1), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(D.categorical_entropy(lp), -(p * logp).sum(-1), rtol=1e-5, atol=1e-6)
    assert np.all(np.asarray(D.categorical_kl(lp, lq)) >= 0)
    np.testing.assert_allclose(D.categorical_kl(lp, lp), 0.0, atol=1e-6)
    # Shifting all logits by a constant leaves the distribution alone.
    np.testing.assert_allclose(D.categorical_log_prob(lp + 3.0, a), D.categorical_log_prob(lp, a), atol=1e-5)


def test_sampling_frequencies() -> None:
    logits = jnp.array([0.5, -1.0, 2.0])
    n = 100_000
    x = np.asarray(D.categorical_sample(jax.random.PRNGKey(0), jnp.broadcast_to(logits, (n, 3))))
    assert x.dtype == np.int32 and x.shape == (n,)
    p = np.exp(_np_log_softmax(np.asarray(logits, np.float64)))
    freq = np.bincount(x, minlength=3) / n
    assert np.all(np.abs(freq - p) <= 4.5 * np.sqrt(p * (1 - p) / n)), (freq, p)
    assert int(D.CATEGORICAL.mode((logits,))) == 2


def _policy(hidden: tuple[int, ...], n_actions: int, obs_dim: int, seed: int):
    policy = CategoricalPolicy(hidden, n_actions)
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(seed), 4)
    params = policy.init(k1, jnp.zeros((1, obs_dim)))
    leaves, treedef = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(k2, len(leaves))
    params = jax.tree_util.tree_unflatten(treedef, [x + 0.5 * jax.random.normal(k, x.shape)
                                                    for x, k in zip(leaves, keys, strict=True)])
    obs = jax.random.uniform(k3, (200, obs_dim), minval=-1.0, maxval=1.0)
    action = jax.random.randint(k4, (200,), 0, n_actions)
    return policy, params, obs, action


@pytest.mark.parametrize(("hidden", "n_actions", "obs_dim"), [((16, 8), 3, 4), ((5,), 2, 1)])
def test_surrogate_grads_match_vjp(hidden: tuple[int, ...], n_actions: int, obs_dim: int) -> None:
    policy, params, obs, action = _policy(hidden, n_actions, obs_dim, seed=n_actions)
    weights = jax.random.normal(jax.random.PRNGKey(7), (obs.shape[0], 2)) / obs.shape[0]
    grads, (logits,), w = jax.jit(lambda p: policy_gradient.surrogate_grads(p, obs, action, lambda d: weights,
                                                                             D.CATEGORICAL))(params)

    def reference(p):
        def weighted(p):
            return D.categorical_log_prob(policy.apply(p, obs)[0], action) @ weights

        _, pullback = jax.vjp(weighted, p)
        return jax.vmap(lambda ct: pullback(ct)[0])(jnp.eye(2))

    ref = jax.jit(reference)(params)
    assert jax.tree_util.tree_structure(grads) == jax.tree_util.tree_structure(ref)
    for got, want in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(ref), strict=True):
        np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-6)
    np.testing.assert_allclose(logits, policy.apply(params, obs)[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(w, weights)


class _Chain(Env):
    """A minimal Discrete env for building a Static: 3 actions, a 2-D observation."""

    max_steps = 5

    @property
    def default_params(self) -> dict:
        return {"unsafe_reward": jnp.zeros(())}

    def observation_space(self, params):
        return Box(-jnp.ones(2), jnp.ones(2), (2,))

    def action_space(self, params):
        return Discrete(3)

    def reset_env(self, key, params):
        return jnp.zeros(2), jnp.zeros((), jnp.int32)

    def step_env(self, key, state, action, params):
        t = state + 1
        done = t >= self.max_steps
        info = {"terminated": jnp.array(False), "truncated": done, "unsafe": jnp.array(False),
                "goal": jnp.array(False)}
        obs = jnp.stack([t / 5.0, action / 2.0]).astype(jnp.float32)
        return obs, t, jnp.float32(0.0), jnp.float32(0.0), done, info


def test_fisher_vector_product_matches_the_dense_hessian_of_the_kl() -> None:
    env = _Chain()
    config = Config(algo="cpo", num_envs=4, num_steps=8, hidden=(6, 5), n_heads=2, value_minibatches=2,
                    fvp_fraction=0.5)
    static = update.make_static(config, env, env.default_params)
    assert static.dist is D.CATEGORICAL and static.act_dim == 3
    policy, params, obs, action = _policy((6, 5), 3, 2, seed=11)
    d_k = jax.lax.stop_gradient(policy.apply(params, obs))
    pb = update.PolicyBatch(obs, action, d_k, D.categorical_log_prob(d_k[0], action), jnp.zeros(200), jnp.zeros(200))
    fvp = jax.jit(lambda v, damping: update.fisher_product(static, params, pb, damping)(v))
    theta_k, unravel = trust_region.flatten(params)
    sub = obs[:: static.fvp_stride]
    logits_k = d_k[0][:: static.fvp_stride]

    def mean_kl(theta):
        return jnp.mean(D.categorical_kl(logits_k, policy.apply(unravel(theta), sub)[0]))

    hess = np.asarray(jax.jit(jax.hessian(mean_kl))(theta_k), np.float64)  # jit: one compile, not one per op
    rng = np.random.default_rng(1)
    for damping in (0.0, 0.1):
        for _ in range(3):
            v = rng.normal(size=theta_k.size).astype(np.float32)
            want = (hess + damping * np.eye(theta_k.size)) @ v
            np.testing.assert_allclose(np.asarray(fvp(jnp.asarray(v), damping)), want, rtol=2e-3, atol=2e-5)
