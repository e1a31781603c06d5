"""Training (mcpo_jax.algo.update): one update against a reference update written here in the plain forms, every
step of Algorithm 1 against its plain form, determinism, vmap over seeds == single runs, chunked
``run_updates`` == one scan, MCPO's exact invariance to the unsafe reward, input validation.

The reference forms (the library computed these before it kept one code path; now they live only here):

* V(s): ``sum(networks.value_outputs(...) * reward_heads.head_discounts(gamma, n))`` (MCPO) and
  ``value_outputs(...)[..., 0]`` (CPO) instead of ``update.reward_value``'s matrix-vector product;
* V(next_obs) and V_C(next_obs) by a full pass over ``next_obs`` instead of ``bootstrap.next_values``;
* g and b by ``jax.vjp`` of the two surrogates instead of ``update.surrogate_gradients``' one backward pass;
* the Fisher-vector product as the jvp of the KL's gradient instead of ``trust_region.fisher_vector_product``
  (J^T M J), and both CG solves as one vmapped loop;
* the line search's surrogates and KL on the whole batch at once instead of ``eval_block`` rows at a time,
  and every candidate evaluated (the first passing one taken) instead of the staged search;
* the value fits with plain indexing (``tuple(d[idx] for d in data)``) instead of ``value_fit.shared_gather``,
  ``jax.random.permutation`` instead of ``mcpo_jax.algo.ops.fast_permutation``, and the Adam steps written out.

Every program is compiled once per module and algorithm, ahead of time with XLA's backend optimisations off
(compiles about twice as fast; the comparisons are between programs compiled the same way).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import aot

import envs_jax
from mcpo_jax.algo import advantages, constraint, distributions, trust_region, update
from mcpo_jax.algo.networks import OutputNorm, cost_value, refresh_output_norm, value_outputs
from mcpo_jax.algo.reward_heads import head_discounts, head_targets
from mcpo_jax.algo.rollout import episode_metrics
from mcpo_jax.config import Config
from mcpo_jax.runner.spec import seed_keys

# 16 x 32 = 512 samples: eval_block 100 pads the last block; 3 minibatches of 170 leave 2 samples out.
TINY = dict(num_envs=16, num_steps=32, num_iterations=3, n_heads=4, value_epochs=2, value_minibatches=3,
            cg_iters=4, line_search_steps=4, hidden=(16, 16), eval_block=100)
SEEDS = 4
# Episodes of at most 16 steps, so that episodes end inside every 32-step segment and J_C is estimated.
ENV_KWARGS = {"max_steps": 16}



def _leaves_equal(a: Any, b: Any) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True))


def _assert_tree_close(a: Any, b: Any, rtol: float, atol: float, what: str = "") -> None:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb), what
    for i, (x, y) in enumerate(zip(la, lb, strict=True)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape, (what, i, x.shape, y.shape)
        np.testing.assert_allclose(x, y, rtol=rtol, atol=atol, equal_nan=True, err_msg=f"{what} leaf {i}")


def _member(tree: Any, i: int) -> Any:
    return jax.tree_util.tree_map(lambda x: x[i], tree)


# ------------------------------------------------------------------------------------------------
# Programs (one set per algorithm, compiled once per module)


# CPO's programs differ from MCPO's only in the reward estimator (GAE on a scalar value, tested against loops in
# test_advantages.py and test_value_fit.py): the fast suite compares MCPO's update, ``-m slow`` CPO's as well.
@pytest.fixture(scope="module", params=[pytest.param("cpo", marks=pytest.mark.slow), "mcpo"])
def setup(request) -> dict[str, Any]:
    """The config, env, static bundle, hyperparameters, keys; ``train`` (vmapped over seeds, compiled) and
    ``step`` (one seed, ``run_updates`` of one iteration, compiled; env params and hyperparameters are
    arguments) and the seeds' trained states and metrics."""
    env, params = envs_jax.make("LakeWorld", **ENV_KWARGS)
    config = Config(algo=request.param, **TINY)
    static = update.make_static(config, env, params)
    hp = config.hyperparams()
    keys = seed_keys(SEEDS)
    train = aot(jax.vmap(update.make_train(config, env, params)), keys)
    state, metrics = train(keys)
    state0 = update.init(static, keys[0], hp, params)
    step = aot(lambda h, ep, s: update.run_updates(static, h, ep, s, 1), hp, params, state0)
    return {"config": config, "env": env, "params": params, "static": static, "hp": hp, "keys": keys,
            "train": train, "state": state, "metrics": metrics, "step": step}


# ------------------------------------------------------------------------------------------------
# Training runs


def test_vmapped_seeds_have_all_metrics_and_finite_parameters(setup):
    config, metrics, state = setup["config"], setup["metrics"], setup["state"]
    assert set(metrics) == set(update.METRICS)
    for name in update.METRICS:
        assert metrics[name].shape == (SEEDS, config.num_iterations), name
    for leaf in jax.tree_util.tree_leaves(state.params):
        assert np.all(np.isfinite(leaf))
    assert np.all(np.asarray(state.iteration) == config.num_iterations)
    assert not np.allclose(metrics["return"][0], metrics["return"][1])  # seeds differ
    assert np.all(metrics["num_episodes"] > 0) and np.all(metrics["rejected_updates"] == 0)
    assert np.all(metrics["accepted"] == 1)  # the policy did move: the comparisons below are not vacuous


def test_same_seed_same_bits(setup):
    state2, metrics2 = setup["train"](setup["keys"])
    assert _leaves_equal(setup["metrics"], metrics2)
    assert _leaves_equal(setup["state"], state2)


def _single_run(setup, key, hp=None, env_params=None, iterations=None):
    """One seed trained by ``iterations`` chunks of one iteration: ``(state, metrics [iterations])``."""
    hp = setup["hp"] if hp is None else hp
    ep = setup["params"] if env_params is None else env_params
    state = update.init(setup["static"], key, hp, ep)
    chunks = []
    for _ in range(setup["config"].num_iterations if iterations is None else iterations):
        state, m = setup["step"](hp, ep, state)
        chunks.append(m)
    return state, {k: jnp.concatenate([m[k] for m in chunks]) for k in chunks[0]}


def test_vmapped_seed_matches_single_run(setup):
    """Seeds 0 and 3 trained alone (one iteration at a time) get what they get among the vmapped seeds."""
    for k in (0, SEEDS - 1):
        s_k, m_k = _single_run(setup, setup["keys"][k])
        for name in update.METRICS:
            np.testing.assert_allclose(m_k[name], setup["metrics"][name][k], rtol=1e-4, atol=1e-4, err_msg=name)
        _assert_tree_close(s_k.params, _member(setup["state"].params, k), rtol=1e-4, atol=1e-5, what="params")


@pytest.mark.slow  # kept out of the fast suite's 5 minutes; run with -m slow
def test_chunked_run_updates_equals_one_scan(setup):
    """``run_updates`` in chunks of one iteration (vmapped over the seeds) gives the bits of one scan of all
    iterations (``make_train``). ``init`` is compiled as ``train`` is: eager ops may round differently."""
    if setup["config"].algo == "cpo":
        pytest.skip("one algorithm suffices: the scan is the same")
    static, hp, ep, keys = setup["static"], setup["hp"], setup["params"], setup["keys"]
    s = aot(jax.vmap(lambda k: update.init(static, k, hp, ep)), keys)(keys)
    chunk = aot(jax.vmap(lambda s: update.run_updates(static, hp, ep, s, 1)), s)
    parts = []
    for _ in range(setup["config"].num_iterations):
        s, m = chunk(s)
        parts.append(m)
    m_chunked = {k: jnp.concatenate([m[k] for m in parts], axis=1) for k in parts[0]}
    assert _leaves_equal(setup["metrics"], m_chunked)
    assert _leaves_equal(setup["state"], s)


def test_mcpo_is_exactly_invariant_to_the_unsafe_reward_and_cpo_is_not(setup):
    """The unsafe reward is an input of the one compiled program (env params are traced, not constants):
    MCPO's parameters and every metric but the return are bit-identical across unsafe rewards; CPO's
    policy is not. delta small: the bound 1 - delta sits above the initial policy's risk, so the steps are
    in the feasible cases where the reward advantages matter (in case 0 only the cost gradient does)."""
    algo = setup["config"].algo
    hp = setup["config"].replace(delta=0.02).hyperparams()
    runs = {}
    for r in (0.0, -500.0, -5000.0):
        env_r, params_r = envs_jax.make("LakeWorld", unsafe_reward=r, **ENV_KWARGS)
        assert type(env_r) is type(setup["env"]) and float(params_r.unsafe_reward) == r
        runs[r] = _single_run(setup, jax.random.PRNGKey(11), hp, params_r)
    base_state, base_m = runs[-500.0]
    assert np.sum(base_m["unsafe_prob"]) > 0  # the unsafe reward was actually paid
    assert np.all(base_m["optim_case"] >= 2) and np.all(base_m["accepted"] == 1)  # reward-driven steps
    for r in (0.0, -5000.0):
        state, m = runs[r]
        if algo == "mcpo":
            assert _leaves_equal(state.params, base_state.params), r
            for name in update.METRICS:
                if name != "return":
                    assert np.array_equal(m[name], base_m[name], equal_nan=True), (r, name)
            assert not np.array_equal(m["return"], base_m["return"])
        else:
            assert not _leaves_equal(state.params["policy"], base_state.params["policy"]), r


# ------------------------------------------------------------------------------------------------
# The reference update: plain forms, written here


def _ref_value(static, value_params, norm, x, gamma):
    out = value_outputs(static.nets, value_params, norm, x)
    if static.config.algo == "mcpo":
        return jnp.sum(out * head_discounts(gamma, static.config.n_heads), axis=-1)
    return out[..., 0]


def _ref_cost_value(static, cost_params, x):
    return cost_value(static.nets, cost_params, x)


def _ref_estimate(static, hp, state, batch, stats):
    """Advantages, targets and c with V and V_C of the plain forms and a full pass over ``next_obs``."""
    config, p = static.config, state.params
    x, next_x = static.obs_norm(batch.obs), static.obs_norm(batch.next_obs)
    v = _ref_value(static, p["value"], state.value_norm, x, hp.gamma)
    v_next = _ref_value(static, p["value"], state.value_norm, next_x, hp.gamma)
    vc, vc_next = _ref_cost_value(static, p["cost_value"], x), _ref_cost_value(static, p["cost_value"], next_x)
    ones = jnp.ones_like(batch.reward)
    if config.algo == "cpo":
        adv = advantages.gae(batch.reward, v, v_next, batch.terminated, batch.done, gamma=hp.gamma,
                             lam=hp.gae_lambda)
        adv_w, targets, weights = ones, (adv + v)[..., None], ones[..., None]
    else:
        if config.advantage == "masked_mc":
            adv, adv_w = advantages.masked_mc(batch.reward, v, v_next, batch.terminated, batch.truncated,
                                              batch.done, batch.unsafe, gamma=hp.gamma)
        else:
            adv = advantages.masked_gae(batch.reward, v, v_next, batch.terminated, batch.done, batch.unsafe,
                                        gamma=hp.gamma, lam=hp.gae_lambda)
            adv_w = ones
        targets, weights = head_targets(batch.reward, batch.terminated, batch.truncated, batch.unsafe, v,
                                        config.n_heads)
    cost_adv = advantages.gae(batch.unsafe.astype(jnp.float32), vc, vc_next, batch.terminated, batch.done,
                              gamma=hp.gamma,
                              lam=hp.gae_lambda)
    m = episode_metrics(stats)
    ended = m["num_episodes"] > 0
    cost_est = jnp.where(ended, m["unsafe_prob"], state.cost_estimate)
    length_est = jnp.where(ended, m["episode_length"], state.length_estimate)
    c = (cost_est - (1.0 - hp.delta)) / jnp.maximum(length_est, 1.0)
    flat = lambda a: a.reshape((-1,) + a.shape[2:])
    return update.Estimates(flat(x), flat(batch.action), flat(adv), flat(adv_w).astype(jnp.float32),
                            flat(cost_adv), flat(targets), flat(weights).astype(jnp.float32),
                            flat(cost_adv + vc), c, cost_est, length_est)


def _ref_policy_batch(static, policy_params, est):
    mean_k, log_std_k = jax.lax.stop_gradient(static.nets.policy.apply(policy_params, est.obs))
    w = est.adv_weight
    wsum = jnp.maximum(jnp.sum(w), 1.0)
    a_mean = jnp.sum(w * est.adv) / wsum
    a_std = jnp.sqrt(jnp.sum(w * (est.adv - a_mean) ** 2) / wsum)
    adv = jnp.where(w > 0, (est.adv - a_mean) / (a_std + 1e-8), 0.0)
    return update.PolicyBatch(est.obs, est.action, (mean_k, log_std_k),
                              distributions.log_prob(mean_k, log_std_k, est.action), adv, est.cost_adv)


def _ref_surrogates_and_kl(static, pb, theta, unravel):
    """``([surr, cost_surr], kl)`` on the whole batch at once."""
    mean, log_std = static.nets.policy.apply(unravel(theta), pb.obs)
    ratio = jnp.exp(distributions.log_prob(mean, log_std, pb.action) - pb.logp_k)
    kl = jnp.mean(distributions.kl(pb.dist_k[0], pb.dist_k[1], mean, log_std))
    return jnp.stack([jnp.mean(ratio * pb.adv), jnp.mean(ratio * pb.cost_adv)]), kl


def _ref_gradients(static, policy_params, pb):
    """g, b by one vjp of the surrogate pair, pulled back along both unit vectors."""
    theta_k, unravel = trust_region.flatten(policy_params)
    surr, pullback = jax.vjp(lambda t: _ref_surrogates_and_kl(static, pb, t, unravel)[0], theta_k)
    g, b = jax.vmap(lambda ct: pullback(ct)[0])(jnp.eye(2, dtype=theta_k.dtype))
    return g, b, surr


def _ref_fvp(static, policy_params, pb, damping):
    """The Hessian-vector-product form: the jvp of the gradient of the mean KL on every stride-th sample."""
    theta_k, unravel = trust_region.flatten(policy_params)
    stride = max(1, round(1.0 / static.config.fvp_fraction))
    obs, mean_k, log_std_k = pb.obs[::stride], pb.dist_k[0][::stride], pb.dist_k[1][::stride]

    def kl_sub(theta):
        mean, log_std = static.nets.policy.apply(unravel(theta), obs)
        return jnp.mean(distributions.kl(mean_k, log_std_k, mean, log_std))

    return lambda v: jax.jvp(jax.grad(kl_sub), (theta_k,), (v,))[1] + damping * v


def _all_finite(tree):
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)]))


def _ref_line_search(static, hp, policy_params, pb, x, case, finite, surr_k, c):
    """Every candidate theta_k + 0.8^j x evaluated on the whole batch; the first passing one taken."""
    theta_k, unravel = trust_region.flatten(policy_params)
    n = static.config.line_search_steps
    fracs = 0.8 ** jnp.arange(n, dtype=theta_k.dtype)
    cands = theta_k[None] + fracs[:, None] * x[None]
    pair, kl = jax.vmap(lambda t: _ref_surrogates_and_kl(static, pb, t, unravel))(cands)
    improve = jnp.where((case == 2) | (case == 3) | (case == 4), pair[:, 0] - surr_k[0] >= 0, True)
    ok = (jnp.all(jnp.isfinite(pair), axis=1) & jnp.isfinite(kl) & jnp.all(jnp.isfinite(cands), axis=1)
          & (kl <= hp.kl_step) & improve & (pair[:, 1] - surr_k[1] <= jnp.maximum(-c, 0.0)))
    j = jnp.argmax(ok)
    theta_new = jnp.where(jnp.any(ok), cands[j], theta_k)
    keep = finite & _all_finite(theta_new)
    accepted = jnp.any(ok) & keep
    return jnp.where(keep, theta_new, theta_k), accepted, keep, jnp.where(accepted, kl[j], 0.0), \
        jnp.where(accepted, fracs[j], 0.0)


def _ref_policy_step(static, hp, policy_params, est):
    pb = _ref_policy_batch(static, policy_params, est)
    g, b, surr_k = _ref_gradients(static, policy_params, pb)
    fvp = _ref_fvp(static, policy_params, pb, hp.cg_damping)
    hinv = jax.vmap(lambda rhs: trust_region.conjugate_gradient(fvp, rhs, static.config.cg_iters))(jnp.stack([g, b]))
    x, info = trust_region.cpo_direction(hinv[0], hinv[1], g @ hinv[0], g @ hinv[1], b @ hinv[1], est.c,
                                         hp.kl_step)
    finite = _all_finite((g, b, hinv, x, est.c, info["lam"], info["nu"]))
    theta, accepted, keep, kl, frac = _ref_line_search(static, hp, policy_params, pb, jnp.where(finite, x, 0.0),
                                                       info["case"], finite, surr_k, est.c)
    new_params = trust_region.flatten(policy_params)[1](theta)
    _, log_std_new = static.nets.policy.apply(new_params, est.obs[:1])
    return new_params, {
        "kl": kl, "optim_case": info["case"].astype(jnp.float32), "step_frac": frac,
        "accepted": accepted.astype(jnp.float32), "rejected_updates": (~keep).astype(jnp.float32),
        "entropy": jnp.mean(distributions.entropy(log_std_new[0])),
        "lam": jnp.where(finite, info["lam"], jnp.nan), "nu": jnp.where(finite, info["nu"], jnp.nan),
    }


def _ref_fit_values(static, hp, state, est, key):
    """Output statistics refreshed, then Adam on the minibatches of ``jax.random.permutation`` (one per
    epoch, the same for both models), rows by plain indexing, steps written out, non-finite ones skipped."""
    config, nets = static.config, static.nets
    vparams, norm = refresh_output_norm(state.params["value"], state.value_norm, est.value_targets,
                                        est.value_weights)
    normed = jnp.where(est.value_weights > 0, (est.value_targets - norm.mu) / norm.sigma, 0.0)

    def value_loss(p, obs, tn, wt):
        return jnp.sum(wt * (nets.value.apply(p, obs) - tn) ** 2) / jnp.maximum(jnp.sum(wt), 1.0)

    def cost_loss(p, obs, t):
        return jnp.mean((cost_value(nets, p, obs) - t) ** 2)

    opt = optax.scale_by_adam()
    models = [[vparams, state.value_opt, value_loss, (est.obs, normed, est.value_weights), hp.value_lr],
              [state.params["cost_value"], state.cost_opt, cost_loss, (est.obs, est.cost_targets),
               hp.cost_value_lr]]
    size = est.obs.shape[0]
    mb = size // config.value_minibatches
    first_epoch = [[], []]
    for e, k in enumerate(jax.random.split(key, config.value_epochs)):
        perm = jax.random.permutation(k, size)
        for j in range(config.value_minibatches):
            idx = perm[j * mb:(j + 1) * mb]
            for i, (p, o, loss_fn, data, lr) in enumerate(models):
                loss, grads = jax.value_and_grad(loss_fn)(p, *tuple(d[idx] for d in data))
                ok = jnp.isfinite(loss) & _all_finite(grads)
                updates, new_o = opt.update(grads, o, p)
                new_p = jax.tree_util.tree_map(lambda a, u, lr=lr: a - lr * u, p, updates)
                models[i][0] = jax.tree_util.tree_map(lambda a, b, ok=ok: jnp.where(ok, a, b), new_p, p)
                models[i][1] = jax.tree_util.tree_map(lambda a, b, ok=ok: jnp.where(ok, a, b), new_o, o)
                if e == 0:
                    first_epoch[i].append(jnp.where(ok, loss, jnp.nan))
    (vp, vo, *_), (cp, co, *_) = models
    losses = [jnp.nanmean(jnp.stack(x)) for x in first_epoch]
    return vp, norm, vo, cp, co, {"value_loss": losses[0], "cost_value_loss": losses[1]}


def _ref_update(static, hp, env_params, state):
    """``(new_state, metrics)``, and the reference estimates and value fit that the component comparisons
    reuse (the same inputs: one batch, one fit key)."""
    key, k_roll, k_fit = jax.random.split(state.key, 3)
    carry, batch, stats = update.collect(static, state.params["policy"], state.env, env_params, k_roll)
    est = _ref_estimate(static, hp, state, batch, stats)
    policy_params, pinfo = _ref_policy_step(static, hp, state.params["policy"], est)
    fit = _ref_fit_values(static, hp, state, est, k_fit)
    vparams, norm, vopt, cparams, copt, vinfo = fit
    metrics = dict(episode_metrics(stats), cost_estimate=est.cost_estimate, **pinfo, **vinfo)
    new_state = update.TrainState({"policy": policy_params, "value": vparams, "cost_value": cparams}, norm, vopt,
                                  copt, carry, key, est.cost_estimate, est.length_estimate, state.iteration + 1)
    return (new_state, {k: metrics[k] for k in update.METRICS}), (batch, stats, est, fit)


def _components(static, hp, state, batch, stats, ref_est, ref_fit):
    """Each step of the library's update next to its reference form, on the same inputs: the reference
    update's batch (``collect``'s, the library's own rollout), estimates and value fit."""
    p = state.params
    k_fit = jax.random.split(state.key, 3)[2]
    x = static.obs_norm(batch.obs)
    # A value normaliser away from (0, 1), so that the de-normalisation is exercised too.
    k = static.reward.outputs
    odd_norm = OutputNorm(jnp.linspace(-3.0, 2.0, k), jnp.linspace(0.5, 4.0, k))
    out = {
        "reward_value": (update.reward_value(static, p["value"], state.value_norm, x, hp.gamma),
                         _ref_value(static, p["value"], state.value_norm, x, hp.gamma)),
        "reward_value_odd_norm": (update.reward_value(static, p["value"], odd_norm, x, hp.gamma),
                                  _ref_value(static, p["value"], odd_norm, x, hp.gamma)),
        "cost_value": (update.cost_value_of(static, p["cost_value"], x), _ref_cost_value(static, p["cost_value"], x)),
    }
    out["estimate"] = (update.estimate(static, hp, state, batch, stats), ref_est)
    out["constraint_value"] = (constraint.constraint_value(stats, state.cost_estimate, state.length_estimate,
                                                       hp.delta)[:3],
                               (ref_est.c, ref_est.cost_estimate, ref_est.length_estimate))
    # From here on both forms get the reference estimates, so each comparison isolates one step.
    pb, ref_pb = update.policy_batch(static, p["policy"], ref_est), _ref_policy_batch(static, p["policy"], ref_est)
    out["policy_batch"] = (pb, ref_pb)
    g, b, surr = update.surrogate_gradients(static, p["policy"], ref_pb)
    out["gradients"] = ((g, b, surr), _ref_gradients(static, p["policy"], ref_pb))
    theta_k, unravel = trust_region.flatten(p["policy"])
    vs = jax.random.normal(jax.random.PRNGKey(0), (3, theta_k.shape[0]))
    fvp, ref_fvp = update.fisher_product(static, p["policy"], ref_pb, hp.cg_damping), \
        _ref_fvp(static, p["policy"], ref_pb, hp.cg_damping)
    out["fvp"] = (jax.vmap(fvp)(vs), jax.vmap(ref_fvp)(vs))
    hinv = [update.conjugate_gradient(static, fvp, rhs) for rhs in (g, b)]
    ref_hinv = jax.vmap(lambda rhs: trust_region.conjugate_gradient(ref_fvp, rhs, static.config.cg_iters))(
        jnp.stack([g, b]))
    out["cg"] = (jnp.stack(hinv), ref_hinv)
    theta_p = theta_k + 0.05 * vs[0]
    for name, theta in (("theta_k", theta_k), ("theta_p", theta_p)):
        s_surr, s_cost, s_kl = update.surrogates_and_kl(static, ref_pb, theta, unravel)
        ref_pair, ref_kl = _ref_surrogates_and_kl(static, ref_pb, theta, unravel)
        out["surrogates_" + name] = ((s_surr, s_cost, s_kl), (ref_pair[0], ref_pair[1], ref_kl))
    # The line search on the same proposed step, by both forms.
    x_step, info = trust_region.cpo_direction(hinv[0], hinv[1], g @ hinv[0], g @ hinv[1], b @ hinv[1], ref_est.c,
                                              hp.kl_step)
    finite = _all_finite((g, b, hinv, x_step, ref_est.c))
    new_pp, ls = update.line_search(static, hp, p["policy"], ref_pb, x_step, dict(info, finite=finite), surr,
                                    ref_est.c)
    ref_theta, accepted, keep, kl, frac = _ref_line_search(static, hp, p["policy"], ref_pb, x_step, info["case"],
                                                           finite, surr, ref_est.c)
    out["line_search"] = ((trust_region.flatten(new_pp)[0], ls["accepted"], ls["kl"], ls["step_frac"]),
                          (ref_theta, accepted.astype(jnp.float32), kl, frac))
    out["fit_values"] = (update.fit_values(static, hp, state, ref_est, k_fit), ref_fit)
    return out


@pytest.fixture(scope="module")
def compared(setup) -> dict[str, Any]:
    """From the state after one update (value normaliser and fits already away from their start): the
    library's second update (the compiled ``step``), the reference update and the step-by-step pairs."""
    static, hp, ep = setup["static"], setup["hp"], setup["params"]
    state1, _ = setup["step"](hp, ep, update.init(static, setup["keys"][0], hp, ep))
    fast = setup["step"](hp, ep, state1)
    fast = (fast[0], {k: v[0] for k, v in fast[1].items()})
    def both(s):
        ref, inputs = _ref_update(static, hp, ep, s)
        return ref, _components(static, hp, s, *inputs)

    ref, parts = aot(both, state1)(state1)
    return {"state1": state1, "fast": jax.device_get(fast), "ref": jax.device_get(ref), "parts": jax.device_get(parts)}


def test_update_takes_the_step_of_the_reference_update(compared):
    """From one state, the update and the reference update agree: the same case, acceptance, step fraction
    and value-fit bookkeeping exactly, the KL, the new parameters and every metric to float rounding."""
    (s_new, m_new), (s_ref, m_ref) = compared["fast"], compared["ref"]
    for k in ("optim_case", "accepted", "step_frac", "rejected_updates", "num_episodes"):
        assert float(m_new[k]) == float(m_ref[k]), k
    assert float(m_new["accepted"]) == 1.0  # a step was taken: the comparison of the policies is not vacuous
    np.testing.assert_allclose(float(m_new["kl"]), float(m_ref["kl"]), rtol=1e-3)
    for k in update.METRICS:
        np.testing.assert_allclose(m_new[k], m_ref[k], rtol=1e-3, atol=1e-5, err_msg=k)
    _assert_tree_close(s_new.params, s_ref.params, rtol=1e-3, atol=2e-5, what="params")
    _assert_tree_close(s_new.value_norm, s_ref.value_norm, rtol=1e-4, atol=1e-5, what="value_norm")
    _assert_tree_close((s_new.value_opt, s_new.cost_opt), (s_ref.value_opt, s_ref.cost_opt), rtol=1e-2, atol=1e-6,
                       what="adam")
    assert _leaves_equal((s_new.env, s_new.key, s_new.iteration), (s_ref.env, s_ref.key, s_ref.iteration))
    assert not _leaves_equal(compared["state1"].params["policy"], s_new.params["policy"])


def test_reward_value_matches_the_plain_heads_form(compared):
    """``reward_value`` (one matrix-vector product on flattened rows) equals the de-normalised outputs
    reduced by the head discounts (MCPO) or taken at ``[..., 0]`` (CPO), on [T, N] rows, with the
    state's normaliser and with one far from (0, 1)."""
    for name in ("reward_value", "reward_value_odd_norm"):
        got, want = compared["parts"][name]
        assert got.shape == want.shape and got.ndim == 2, name
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5, err_msg=name)
    got, want = compared["parts"]["cost_value"]
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


def test_estimate_matches_a_full_pass_over_next_obs(compared):
    """``estimate`` (bootstrap values from the next row, ``bootstrap.next_values``, and the matrix-vector V)
    gives the advantages, targets and c of the plain forms with V(next_obs) at every step."""
    est, ref = compared["parts"]["estimate"]
    for name in update.Estimates._fields:
        if getattr(est, name) is None:  # the J_C window of Config.cost_window > 1 only
            assert getattr(ref, name) is None, name
            continue
        np.testing.assert_allclose(np.asarray(getattr(est, name)), np.asarray(getattr(ref, name)), rtol=1e-4,
                                   atol=1e-4, err_msg=name)
    got, want = compared["parts"]["constraint_value"]
    _assert_tree_close(got, want, rtol=1e-6, atol=1e-7, what="constraint_value")
    assert float(ref.cost_estimate) > 0  # episodes ended unsafe: c is informative


def test_policy_batch_and_surrogate_gradients_match_the_vjp(compared):
    _assert_tree_close(*compared["parts"]["policy_batch"], rtol=1e-6, atol=1e-6, what="policy_batch")
    (g, b, surr), (g_ref, b_ref, surr_ref) = compared["parts"]["gradients"]
    for got, want, name in ((g, g_ref, "g"), (b, b_ref, "b")):
        assert np.linalg.norm(want) > 0, name
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * np.abs(want).max(), err_msg=name)
    np.testing.assert_allclose(surr, surr_ref, rtol=1e-5, atol=1e-7)


def test_fisher_product_matches_the_hessian_vector_product(compared):
    """``fisher_product`` (J^T M J) equals the jvp of the KL's gradient on the Fisher subsample, and so do the
    CG solutions of both (separate loops against one vmapped loop)."""
    got, want = compared["parts"]["fvp"]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5 * np.abs(want).max())
    got, want = compared["parts"]["cg"]
    np.testing.assert_allclose(got, want, rtol=2e-3, atol=1e-4 * np.abs(want).max())


def test_blocked_surrogates_match_the_whole_batch(compared):
    """``surrogates_and_kl`` with ``eval_block`` (100 rows, the last block padded) equals the whole-batch
    means, at theta_k (KL 0) and at a perturbed theta."""
    for name in ("surrogates_theta_k", "surrogates_theta_p"):
        got, want = compared["parts"][name]
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-6, err_msg=name)
    assert float(compared["parts"]["surrogates_theta_p"][1][2]) > 0


def test_line_search_matches_evaluating_every_candidate(compared):
    (theta, acc, kl, frac), (ref_theta, ref_acc, ref_kl, ref_frac) = compared["parts"]["line_search"]
    assert float(acc) == float(ref_acc) and float(frac) == float(ref_frac)
    np.testing.assert_allclose(theta, ref_theta, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(kl, ref_kl, rtol=1e-4, atol=1e-8)


def test_fit_values_matches_the_plain_fit(compared):
    """``fit_values`` (one table gather, the fast permutation, scans) equals the plain fit: plain indexing,
    ``jax.random.permutation``, Adam written out."""
    got, want = compared["parts"]["fit_values"]
    _assert_tree_close(got, want, rtol=1e-4, atol=1e-6, what="fit_values")


# ------------------------------------------------------------------------------------------------
# Validation


def test_make_static_rejects_a_bad_config_env_or_env_params():
    env, params = envs_jax.make("LakeWorld")
    _, forage_params = envs_jax.make("Foraging")
    config = Config(algo="cpo", **TINY)
    with pytest.raises(ValueError, match="config must be an mcpo_jax.config.Config"):
        update.make_static(config.to_dict(), env, params)
    with pytest.raises(ValueError, match="env str does not meet the env contract .* missing or invalid reset, step"):
        update.make_static(config, "LakeWorld", params)
    with pytest.raises(ValueError, match="env_params must be"):
        update.make_static(config, env, forage_params)
    with pytest.raises(ValueError, match="env_params must be"):
        update.make_static(config, env, {"rho": 0.25})
    with pytest.raises(ValueError, match="env_params must be"):
        update.make_train(config, env, None)
    # A wrapped env is accepted as it is and not wrapped twice.
    static = update.make_static(config, env, params)
    assert update.make_static(config, static.env, params).env is static.env


def test_make_static_sizes():
    env, params = envs_jax.make("LakeWorld")
    for algo, k in (("cpo", 1), ("mcpo", TINY["n_heads"] + 1)):
        static = update.make_static(Config(algo=algo, **TINY), env, params)
        assert static.reward.outputs == k and static.fvp_stride == 5
        assert (static.obs_dim, static.act_dim) == (2, 2)
    assert update.make_static(Config(fvp_fraction=0.3), env, params).fvp_stride == 3
    assert update.make_static(Config(fvp_fraction=1.0), env, params).fvp_stride == 1


@pytest.mark.parametrize(
    "field,value",
    [("delta", 0.0), ("delta", 1.0), ("delta", -0.1), ("gamma", 1.0), ("gamma", -0.5), ("kl_step", 0.0),
     ("kl_step", -1.0), ("num_envs", 0), ("num_steps", -3), ("num_iterations", 0), ("cg_iters", 0),
     ("algo", "ppo"), ("advantage", "td"), ("n_heads", 0), ("hidden", ()), ("gamma", float("nan")),
     ("value_lr", float("inf")), ("num_envs", 2.5), ("eval_block", -1), ("eval_block", 1.5), ("eval_block", True),
     ("fvp_fraction", 0.0), ("fvp_fraction", 1.5), ("value_minibatches", 0), ("line_search_steps", 0),
     ("value_epochs", 0)],
)
def test_bad_config_raises_value_error_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        Config(**{field: value})


@pytest.mark.parametrize("field,value", [("fvp", "hessian"), ("kernels", "legacy"), ("value_shuffle", "independent"),
                                         ("line_search_first", 0)])
def test_removed_numerics_fields_are_unknown(field, value):
    """The fields that chose between numerics are gone: naming one is an unknown field, not silently ignored."""
    with pytest.raises(ValueError, match=f"unknown Config field '{field}'"):
        Config(**{field: value})
    assert field not in Config().to_dict()


def test_unknown_config_field_raises_value_error_with_a_suggestion():
    with pytest.raises(ValueError, match="unknown Config field 'gama'.*did you mean 'gamma'"):
        Config(gama=0.9)


def test_masked_mc_needs_mcpo():
    with pytest.raises(ValueError, match="advantage"):
        Config(algo="cpo", advantage="masked_mc")
    Config(algo="mcpo", advantage="masked_mc")
