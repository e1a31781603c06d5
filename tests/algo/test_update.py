"""End-to-end training: compile once over seeds, determinism, vmap == single runs, chunking == one scan,
MCPO's exact invariance to the unsafe reward, config validation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import envs_jax
from mcpo_jax.config import LEGACY_NUMERICS, Config
from mcpo_jax.runs import seed_keys
from mcpo_jax.train import METRICS, make_train, make_trainer

TINY = dict(num_envs=16, num_steps=32, num_iterations=3, n_heads=4, value_epochs=2, value_minibatches=2,
            cg_iters=5, line_search_steps=5)


def _leaves_equal(a, b) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True))


@pytest.fixture(scope="module", params=["cpo", "mcpo"])
def trained(request):
    env, params = envs_jax.make("LakeWorld")
    config = Config(algo=request.param, **TINY)
    train = jax.jit(jax.vmap(make_train(config, env, params)))
    keys = seed_keys(10)
    state, metrics = train(keys)
    return config, env, params, train, keys, state, metrics


def test_vmapped_seeds_compile_once_and_have_all_metrics(trained):
    config, env, params, train, keys, state, metrics = trained
    assert set(metrics) == set(METRICS)
    for name in METRICS:
        assert metrics[name].shape == (10, config.num_iterations), name
    assert train._cache_size() == 1
    train(keys)  # same shapes: no new compilation
    assert train._cache_size() == 1
    for leaf in jax.tree_util.tree_leaves(state.params):
        assert np.all(np.isfinite(leaf))
    # Seeds differ.
    assert not np.allclose(metrics["return"][0], metrics["return"][1])


def test_same_seed_same_bits(trained):
    config, env, params, train, keys, state, metrics = trained
    state2, metrics2 = train(keys)
    assert _leaves_equal(metrics, metrics2)
    assert _leaves_equal(state.params, state2.params)


def test_vmapped_seed_matches_single_run(trained):
    config, env, params, train, keys, state, metrics = trained
    single = jax.jit(make_train(config, env, params))
    for k in (0, 7):
        s_k, m_k = single(keys[k])
        for name in METRICS:
            np.testing.assert_allclose(m_k[name], metrics[name][k], rtol=1e-4, atol=1e-4, err_msg=name)
        for a, b in zip(jax.tree_util.tree_leaves(s_k.params),
                        jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x, k=k: x[k], state.params)),
                        strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_chunked_run_equals_one_scan():
    env, params = envs_jax.make("CoastWorld")
    config = Config(algo="mcpo", **dict(TINY, num_iterations=4))
    tr = make_trainer(config, env, params)
    key = jax.random.PRNGKey(3)
    s_full, m_full = jax.jit(tr.train)(key)
    run2 = jax.jit(lambda s: tr.run(s, None, None, 2))
    s, m_a = run2(jax.jit(tr.init)(key))
    s, m_b = run2(s)
    m_chunked = {k: jnp.concatenate([m_a[k], m_b[k]]) for k in m_a}
    assert _leaves_equal(m_full, m_chunked)
    assert _leaves_equal(s_full, s)


def _train_with_unsafe_rewards(algo: str, unsafe_rewards: tuple[float, ...]) -> dict:
    # Short episodes, so that safe ones also end inside the 32-step segments and J_C is not ~1.
    env, params = envs_jax.make("LakeWorld", max_steps=16)
    # delta small: the bound 1 - delta sits above the initial policy's risk, so the steps are in the
    # feasible cases where the reward advantages matter (in case 0 only the cost gradient does).
    config = Config(algo=algo, delta=0.02, **dict(TINY, num_iterations=3, num_envs=32))
    # The unsafe reward is an input of the one compiled program (env params are traced), not a constant.
    train = jax.jit(make_train(config, env, params))
    runs = {}
    for r in unsafe_rewards:
        env_r, params_r = envs_jax.make("LakeWorld", unsafe_reward=r, max_steps=16)
        assert type(env_r) is type(env) and float(params_r.unsafe_reward) == r
        runs[(algo, r)] = train(jax.random.PRNGKey(11), None, params_r)
    assert train._cache_size() == 1
    return runs


def test_mcpo_is_exactly_invariant_to_the_unsafe_reward_and_cpo_is_not():
    runs = {**_train_with_unsafe_rewards("mcpo", (0.0, -500.0, -5000.0)),
            **_train_with_unsafe_rewards("cpo", (0.0, -500.0, -5000.0))}
    base_state, base_m = runs[("mcpo", -500.0)]
    assert np.sum(base_m["unsafe_prob"]) > 0  # the unsafe reward was actually paid
    assert np.all(base_m["optim_case"] >= 2) and np.all(base_m["accepted"] == 1)  # reward-driven steps
    for r in (0.0, -5000.0):
        state, m = runs[("mcpo", r)]
        assert _leaves_equal(state.params, base_state.params), r
        for name in METRICS:
            if name != "return":
                assert np.array_equal(m[name], base_m[name], equal_nan=True), (r, name)
        assert not np.array_equal(m["return"], base_m["return"])
    cpo_base, _ = runs[("cpo", -500.0)]
    for r in (0.0, -5000.0):
        state, _ = runs[("cpo", r)]
        assert not _leaves_equal(state.params["policy"], cpo_base.params["policy"]), r


@pytest.mark.parametrize(
    "field,value",
    [("delta", 0.0), ("delta", 1.0), ("delta", -0.1), ("gamma", 1.0), ("gamma", -0.5), ("kl_step", 0.0),
     ("kl_step", -1.0), ("num_envs", 0), ("num_steps", -3), ("num_iterations", 0), ("cg_iters", 0),
     ("algo", "ppo"), ("advantage", "td"), ("n_heads", 0), ("hidden", ()), ("gamma", float("nan")),
     ("value_lr", float("inf")), ("num_envs", 2.5), ("fvp", "gauss"), ("eval_block", -1), ("eval_block", 1.5),
     ("line_search_first", -1), ("line_search_first", True), ("line_search_first", 2.0),
     ("value_shuffle", "random"), ("kernels", "slow")],
)
def test_bad_config_raises_value_error_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        Config(**{field: value})


def test_unknown_config_field_raises_value_error_with_a_suggestion():
    with pytest.raises(ValueError, match="unknown Config field 'gama'.*did you mean 'gamma'"):
        Config(gama=0.9)


def test_masked_mc_needs_mcpo():
    with pytest.raises(ValueError, match="advantage"):
        Config(algo="cpo", advantage="masked_mc")
    Config(algo="mcpo", advantage="masked_mc")


@pytest.mark.parametrize("algo", ["cpo", "mcpo"])
def test_fast_numerics_take_the_same_step_as_the_legacy_ones(algo):
    """The linearised Fisher-vector product, the blocked and staged line search and the fast value
    kernels (one matrix-vector product, bootstrap values from the next row) compute the same update as the
    jvp-of-grad product, the whole-batch evaluation of every candidate and the legacy forms (float rounding
    apart): from one state, the case, the accepted step and the new parameters agree. (The minibatches are
    drawn independently in both, as the legacy runs did; ``value_shuffle="shared"`` is tested apart.)"""
    env, params = envs_jax.make("LakeWorld")
    base = Config(algo=algo, **dict(TINY, num_envs=24))  # 768 samples: eval_block 100 pads the last block
    steps = {}
    fast = base.replace(eval_block=100, value_shuffle="independent")
    for name, cfg in (("legacy", base.replace(**LEGACY_NUMERICS)), ("fast", fast)):
        assert cfg.fvp == ("hessian" if name == "legacy" else "linearized")
        tr = make_trainer(cfg, env, params)
        state = jax.jit(tr.init)(jax.random.PRNGKey(3))
        steps[name] = jax.jit(tr.update)(state)
    (s_old, m_old), (s_new, m_new) = steps["legacy"], steps["fast"]
    for k in ("optim_case", "accepted", "step_frac"):
        assert float(m_old[k]) == float(m_new[k]), k
    np.testing.assert_allclose(float(m_new["kl"]), float(m_old["kl"]), rtol=1e-3)
    for a, b in zip(jax.tree_util.tree_leaves(s_old.params), jax.tree_util.tree_leaves(s_new.params), strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-3, atol=2e-5)
    assert not _leaves_equal(s_old.params["policy"], s_new.params["policy"])  # different code paths did run


def test_shared_value_shuffle_gives_each_model_what_it_gets_alone_with_that_key():
    """``_fit`` with one key steps every model on the same minibatches: fitting the pair together equals fitting
    each model by itself with that key; with one key per model it equals each alone with its own key."""
    from mcpo_jax.train import _fit, _Model

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(60, 3)), jnp.float32)
    y1, y2 = (jnp.asarray(rng.normal(size=(60,)), jnp.float32) for _ in range(2))
    loss = lambda w, xb, yb: jnp.mean((jnp.tanh(xb @ w[:3]) * w[3] - yb) ** 2)
    opt = optax.scale_by_adam()
    w0 = jnp.asarray([0.3, -0.2, 0.1, 1.0], jnp.float32)
    m1 = _Model(w0, opt.init(w0), loss, (x, y1), jnp.float32(0.05))
    m2 = _Model(-w0, opt.init(-w0), loss, (x, y2), jnp.float32(0.02))
    k1, k2 = jax.random.split(jax.random.PRNGKey(4))
    fit = lambda ms, ks: _fit(ms, ks, opt, 3, 4)
    together = fit((m1, m2), k1[None])
    alone = [fit((m,), k1[None])[0] for m in (m1, m2)]
    independent = fit((m1, m2), jnp.stack([k1, k2]))
    alone_own = [fit((m1,), k1[None])[0], fit((m2,), k2[None])[0]]
    for got, want in ((together, alone), (independent, alone_own)):
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(np.asarray(g[0]), np.asarray(w[0]), rtol=1e-6)
            np.testing.assert_allclose(float(g[2]), float(w[2]), rtol=1e-6)
    assert not np.allclose(np.asarray(together[1][0]), np.asarray(independent[1][0]))  # the key matters


@pytest.mark.parametrize("mixed_dtypes", [False, True])
def test_one_table_gather_gives_the_rows_of_each_array(mixed_dtypes):
    """``_shared_gather``: one gather of the side-by-side table returns, for every model, exactly what indexing
    each of its arrays gives (shared arrays listed once, trailing shapes kept), alone and under vmap."""
    from mcpo_jax.train import _shared_gather

    rng = np.random.default_rng(1)
    obs = jnp.asarray(rng.normal(size=(2, 40, 2)), jnp.float32)
    heads = jnp.asarray(rng.normal(size=(2, 40, 3, 4)), jnp.float32)
    flat = jnp.asarray(rng.normal(size=(2, 40)), jnp.int32 if mixed_dtypes else jnp.float32)
    idx = jnp.asarray(rng.permutation(40)[:12].reshape(3, 4))

    def run(o, h, f):
        return _shared_gather([(o, h), (o, f)])(idx)

    batched = jax.tree_util.tree_map(lambda x: x[0], jax.vmap(run)(obs, heads, flat))
    for got in (run(obs[0], heads[0], flat[0]), batched):
        want = [(obs[0][idx], heads[0][idx]), (obs[0][idx], flat[0][idx])]
        for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), strict=True):
            assert g.shape == w.shape and g.dtype == w.dtype
            np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
