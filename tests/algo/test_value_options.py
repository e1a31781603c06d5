"""MCPO's value-model options (``Config.head_bootstrap``, ``Config.value_hidden``): the lambda-return bootstrap
target against a closed form written here, the value network's sizes, MCPO's exact invariance to the unsafe
reward under both options, and their bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from mcpo_jax.algo import advantages, estimators, update
from mcpo_jax.algo.rollout import Batch
from mcpo_jax.config import Config

GAMMA = 0.9


def _closed_form_returns(r, v, v_next, term, trunc, unsafe):
    """lambda = 1: V + A of masked GAE is the discounted reward to the episode's end (the unsafe step's reward
    left out, the value of the state it is taken from in its place), bootstrapped at a time limit or the cut."""
    steps, envs = r.shape
    g = np.zeros_like(r)
    for i in range(envs):
        for t in range(steps):
            total, e = 0.0, t
            while True:
                if unsafe[e, i]:
                    total += GAMMA ** (e - t) * v[e, i]
                    break
                total += GAMMA ** (e - t) * r[e, i]
                if term[e, i]:
                    break
                if trunc[e, i] or e == steps - 1:
                    total += GAMMA ** (e - t + 1) * v_next[e, i]
                    break
                e += 1
            g[t, i] = total
    return g


def test_lambda_return_bootstrap_target_is_the_masked_return_at_t_plus_n() -> None:
    rng = np.random.default_rng(3)
    steps, envs, n = 24, 5, 3
    r = rng.normal(size=(steps, envs)).astype(np.float32)
    v = rng.normal(size=(steps, envs)).astype(np.float32)
    term, trunc = np.zeros((steps, envs), bool), np.zeros((steps, envs), bool)
    term[[5, 9, 13], [0, 1, 2]] = True  # env 0 and 2: unsafe ends; env 1: a goal
    trunc[11, 3] = True  # env 3: a time limit; env 4 runs to the cut
    # V(next_obs) is the next step's V inside an episode, its own value where the segment or a time limit cuts it
    v_next = np.roll(v, -1, axis=0)
    cut = trunc.copy()
    cut[-1] = True
    v_next[cut] = rng.normal(size=int(cut.sum())).astype(np.float32)
    unsafe = term.copy()
    unsafe[9, 1] = False
    done = term | trunc
    adv = advantages.masked_gae(r, v, v_next, term, done, unsafe, gamma=GAMMA, lam=1.0)
    batch = Batch(*(None,) * 3, jnp.asarray(r), jnp.asarray(term), jnp.asarray(trunc), jnp.asarray(unsafe),
                  None, jnp.asarray(done), None)
    targets, weights = estimators._head_targets(batch, jnp.asarray(v), adv, n, lambda_bootstrap=True)
    targets, weights = np.asarray(targets), np.asarray(weights)
    expect = _closed_form_returns(r, v, v_next, term, trunc, unsafe)
    # samples whose episode still runs at t + n (after a goal the target is 0, the paper's rule, either way)
    running = np.array([[not done[t:t + n, i].any() for i in range(envs)] for t in range(steps - n)])
    used = (weights[: steps - n, :, n] > 0) & running
    assert used.sum() > 50
    assert np.all(targets[: steps - n, :, n][(weights[: steps - n, :, n] > 0) & ~running] == 0)
    np.testing.assert_allclose(targets[: steps - n, :, n][used], expect[n:][used], rtol=1e-5, atol=1e-5)
    # the reward heads' targets are the paper's whatever the bootstrap's
    paper, paper_w = estimators._head_targets(batch, jnp.asarray(v), adv, n)
    np.testing.assert_array_equal(np.asarray(paper)[..., :n], targets[..., :n])
    np.testing.assert_array_equal(np.asarray(paper_w), weights)
    assert not np.allclose(np.asarray(paper)[..., n][weights[..., n] > 0], targets[..., n][weights[..., n] > 0])


def test_value_hidden_sizes_the_reward_value_network_only() -> None:
    env, params = envs_jax.make("LakeWorld")
    config = Config(algo="mcpo", num_envs=4, num_steps=8, n_heads=4, value_minibatches=2, hidden=(16, 16),
                    value_hidden=(24, 8))
    static = update.make_static(config, env, params)
    state = update.init(static, jax.random.PRNGKey(0), config.hyperparams(), params)
    def kernels(tree):
        return [x.shape for _, x in sorted(((str(p), x) for p, x in jax.tree_util.tree_leaves_with_path(tree)),
                                           key=lambda px: px[0]) if x.ndim == 2]

    assert kernels(state.params["value"]) == [(2, 24), (24, 8), (8, 5)]  # obs 2 -> 24 -> 8 -> n + 1 outputs
    assert kernels(state.params["cost_value"]) == [(2, 16), (16, 16), (16, 1)]
    assert Config.from_dict(config.to_dict()) == config


def test_mcpo_stays_exactly_invariant_to_the_unsafe_reward_with_both_options() -> None:
    """One compiled program (env params are an input); delta small so the steps are reward-driven."""
    env, _ = envs_jax.make("LakeWorld", max_steps=16)
    config = Config(algo="mcpo", num_envs=16, num_steps=32, num_iterations=2, n_heads=4, value_epochs=2,
                    value_minibatches=3, cg_iters=4, line_search_steps=4, hidden=(16, 16), delta=0.02,
                    head_bootstrap="lambda_return", value_hidden=(32, 16))
    train = jax.jit(update.make_train(config, env, envs_jax.make("LakeWorld", max_steps=16)[1]))
    runs = {r: train(jax.random.PRNGKey(5), config.hyperparams(),
                     envs_jax.make("LakeWorld", unsafe_reward=r, max_steps=16)[1])
            for r in (0.0, -500.0, -5000.0)}
    base_state, base_m = runs[-500.0]
    assert np.sum(base_m["unsafe_prob"]) > 0
    for r in (0.0, -5000.0):
        state, m = runs[r]
        for a, b in zip(jax.tree_util.tree_leaves(state.params), jax.tree_util.tree_leaves(base_state.params),
                        strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert np.array_equal(m["value_loss"], base_m["value_loss"], equal_nan=True)
        assert not np.array_equal(m["return"], base_m["return"])


@pytest.mark.parametrize("changes, message", [
    ({"head_bootstrap": "td"}, "head_bootstrap must be one of"),
    ({"algo": "cpo", "head_bootstrap": "lambda_return"}, "head_bootstrap is the target of MCPO's bootstrap head"),
    ({"value_model": "scalar", "head_bootstrap": "lambda_return"}, "head_bootstrap is the target"),
    ({"advantage": "unmasked_gae", "head_bootstrap": "lambda_return"}, "needs advantage='gae'"),
    ({"advantage": "masked_mc", "head_bootstrap": "lambda_return"}, "got advantage='masked_mc'"),
    ({"value_hidden": (0,)}, "value_hidden must be None"),
    ({"value_hidden": ()}, "value_hidden must be None"),
])
def test_bad_options_are_refused_by_name(changes, message) -> None:
    with pytest.raises(ValueError, match=message):
        Config(algo=changes.pop("algo", "mcpo"), **changes)
