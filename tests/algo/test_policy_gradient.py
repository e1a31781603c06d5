"""policy_gradient: the one-backward-pass weighted gradients against autodiff of the flax policy (jax.vjp)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcpo_jax.algo import distributions, policy_gradient
from mcpo_jax.algo.networks import GaussianPolicy


def _setup(hidden, obs_dim, act_dim, n, seed):
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(seed), 4)
    policy = GaussianPolicy(hidden, act_dim, init_log_std=-0.3)
    params = policy.init(k1, jnp.zeros((1, obs_dim)))
    # A policy away from its initialisation (non-zero biases, a log-std that differs per dimension).
    params = jax.tree_util.tree_map(lambda x, k: x + 0.3 * jax.random.normal(k, x.shape),
                                    params, _keys_like(params, k2))
    obs = jax.random.uniform(k3, (n, obs_dim), minval=-1.0, maxval=1.0)
    action = jax.random.normal(k4, (n, act_dim))
    return policy, params, obs, action


def _keys_like(tree, key):
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return jax.tree_util.tree_unflatten(treedef, list(jax.random.split(key, len(leaves))))


def _reference(policy, params, obs, action, weights):
    """sum_i w_ki grad log pi_i by autodiff through the flax module, one vjp per k."""
    def weighted(p):
        mean, log_std = policy.apply(p, obs)
        return distributions.log_prob(mean, log_std, action) @ weights

    _, pullback = jax.vjp(weighted, params)
    return jax.vmap(lambda ct: pullback(ct)[0])(jnp.eye(weights.shape[1]))


@pytest.mark.parametrize("hidden,obs_dim,act_dim,k", [((64, 32), 2, 2, 2), ((7, 3, 4), 5, 3, 3)])
def test_weighted_gradients_match_autodiff(hidden, obs_dim, act_dim, k):
    policy, params, obs, action = _setup(hidden, obs_dim, act_dim, 300, seed=len(hidden) + obs_dim)
    weights = jax.random.normal(jax.random.PRNGKey(9), (obs.shape[0], k)) / obs.shape[0]
    grads, (mean, log_std), w = jax.jit(
        lambda p, o, a, wt: policy_gradient.surrogate_grads(p, o, a, lambda d: wt))(params, obs, action, weights)
    ref = jax.jit(lambda p, o, a, wt: _reference(policy, p, o, a, wt))(params, obs, action, weights)
    for got, want in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(ref), strict=True):
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-6)
    ref_mean, ref_log_std = policy.apply(params, obs)
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(log_std, ref_log_std)
    np.testing.assert_array_equal(w, weights)


def test_ratio_weights_give_the_gradients_of_the_surrogates():
    """With weights ratio * A / N (the ratio computed from the outputs), the result is the gradient of
    mean_i(ratio_i * A_i) at parameters other than the ones the old log-probs came from."""
    policy, params, obs, action = _setup((64, 32), 2, 2, 500, seed=3)
    mean_k, log_std_k = policy.apply(params, obs)
    logp_k = distributions.log_prob(mean_k, log_std_k, action) + 0.1 * jax.random.normal(
        jax.random.PRNGKey(1), (obs.shape[0],))
    adv = jax.random.normal(jax.random.PRNGKey(2), (obs.shape[0], 2))

    def surrogates(p):
        mean, log_std = policy.apply(p, obs)
        ratio = jnp.exp(distributions.log_prob(mean, log_std, action) - logp_k)
        return jnp.mean(ratio[:, None] * adv, axis=0)

    def weights_of(d):
        return jnp.exp(distributions.log_prob(d[0], d[1], action) - logp_k)[:, None] * adv / obs.shape[0]

    grads, _, w = jax.jit(lambda p: policy_gradient.surrogate_grads(p, obs, action, weights_of))(params)
    ref = jax.jit(jax.jacrev(surrogates))(params)
    for got, want in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(ref), strict=True):
        np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-6)
    np.testing.assert_allclose(jnp.sum(w, axis=0), surrogates(params), rtol=1e-5)


def test_vmapped_over_seeds_matches_each_seed_alone():
    policy, params, obs, action = _setup((64, 32), 2, 2, 200, seed=5)
    stacked = jax.tree_util.tree_map(lambda x: jnp.stack([x, 1.5 * x]), params)
    weights = jnp.ones((2, obs.shape[0], 2)) / obs.shape[0]
    f = lambda p, w: policy_gradient.surrogate_grads(p, obs, action, lambda d: w)[0]
    together = jax.jit(jax.vmap(f))(stacked, weights)
    for i in range(2):
        alone = jax.jit(f)(jax.tree_util.tree_map(lambda x, i=i: x[i], stacked), weights[i])
        for a, b in zip(jax.tree_util.tree_leaves(together), jax.tree_util.tree_leaves(alone), strict=True):
            np.testing.assert_allclose(a[i], b, rtol=1e-5, atol=1e-7)


def test_rejects_parameters_of_another_network():
    with pytest.raises(ValueError, match="networks.MLP"):
        policy_gradient.mlp_layers({"Dense_0": {}, "head": {}})
