"""The final evaluation's episode cost and unsafe-end probability (``evaluate.eval_row``), for sampled actions and
for the mean action, against a plain Python loop over the same env and keys.

The env is a small one of the contract with both kinds of constraint signal: a 1-D walk whose step costs 1 while
the walker is beyond |x| > 0.5 (a per-step cost, as the velocity tasks') and which ends unsafe with probability 0.2
on every step beyond |x| > 1.5 (an unsafe end, as the paper's tasks'), truncated at 12 steps. The loop steps it one
episode and one step at a time in Python, draws the actions as ``mean + exp(log_std) * normal(k_act)`` from the
policy's own outputs, and sums the costs and unsafe ends itself; only the key schedule is shared (documented in
``evaluate.evaluate``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from walk_env import MAX_STEPS, Walk

from mcpo_jax import Config
from mcpo_jax.algo import update
from mcpo_jax.algo.evaluate import EVAL_FIELDS, EVAL_SALT, MEAN_SALT, eval_row


def loop_episodes(env, params, policy, key, n, deterministic):
    """Per-episode (return, cost, unsafe, length) by a plain Python loop."""
    out = []
    for k in jax.random.split(key, n):
        k_reset, k_run = jax.random.split(k)
        obs, state = env.reset(k_reset, params)
        ret = cost = 0.0
        unsafe, length = False, 0
        for ks in jax.random.split(k_run, env.max_steps):
            k_act, k_env = jax.random.split(ks)
            mean, log_std = policy(obs)
            if deterministic:
                action = mean
            else:
                action = mean + jnp.exp(log_std) * jax.random.normal(k_act, jnp.shape(mean))
            obs, state, reward, c, done, info = env.step(k_env, state, action, params)
            ret += float(reward)
            cost += float(c)
            length += 1
            unsafe = unsafe or bool(info["unsafe"])
            if bool(done):
                break
        out.append((ret, cost, unsafe, length))
    return np.asarray(out, np.float64)


@pytest.fixture(scope="module")
def trained_row():
    env = Walk()
    params = env.default_params
    config = Config(algo="cpo", num_envs=4, num_steps=12, num_iterations=1, value_minibatches=2, cost_limit=3.0,
                    init_log_std=-0.5, hidden=(8,))
    static = update.make_static(config, env, params)
    state = update.init(static, jax.random.PRNGKey(3), config.hyperparams(), params)
    return env, params, static, state.params["policy"]


@pytest.mark.parametrize("part", ["eval", "mean"])
def test_eval_row_cost_and_unsafe_match_a_python_loop(trained_row, part):
    env, params, static, pp = trained_row
    key, n = jax.random.PRNGKey(11), 24
    res = eval_row(static, pp, key, params, n, parts=("eval", "mean"))
    assert set(res) == {"eval", "mean"}  # this env has no risk-free variant: no task part
    assert set(res[part]) == set(EVAL_FIELDS)
    keys = {"eval": jax.random.split(jax.random.fold_in(key, EVAL_SALT))[1], "mean": jax.random.fold_in(key, MEAN_SALT)}
    ref = loop_episodes(env, params, lambda o: update.policy(static, pp, o), keys[part], n, part == "mean")
    got = jax.device_get(res[part])
    np.testing.assert_allclose(got["episode_cost"], ref[:, 1].mean(), rtol=1e-6)
    np.testing.assert_allclose(got["episode_cost_se"], ref[:, 1].std() / math.sqrt(n), rtol=1e-5)
    np.testing.assert_allclose(got["unsafe_prob"], ref[:, 2].mean(), rtol=1e-6)
    np.testing.assert_allclose(got["length"], ref[:, 3].mean(), rtol=1e-6)
    np.testing.assert_allclose(got["return"], ref[:, 0].mean(), rtol=1e-5)
    # the env and keys give both kinds of outcome, so the comparison is not of constants
    assert 0 < ref[:, 2].mean() < 1 and 0 < ref[:, 1].mean() < MAX_STEPS


def test_sampled_and_mean_action_differ(trained_row):
    """The two parts are different policies on different keys (a mix-up would make them equal)."""
    _, params, static, pp = trained_row
    res = jax.device_get(eval_row(static, pp, jax.random.PRNGKey(11), params, 24, parts=("eval", "mean")))
    assert res["eval"]["episode_cost"] != res["mean"]["episode_cost"] or \
        res["eval"]["return"] != res["mean"]["return"]


def test_eval_row_rejects_an_unknown_part(trained_row):
    _, params, static, pp = trained_row
    with pytest.raises(ValueError, match="parts must be among task, eval, mean"):
        eval_row(static, pp, jax.random.PRNGKey(0), params, 4, parts=("eval", "greedy"))
