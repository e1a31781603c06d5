"""Training: ``make_train(config, env, env_params) -> train(key)``, one jitted update scanned.

One update (Algorithm 1 of the paper) is a pure function of a ``TrainState``:
  1. ``collect``: a rollout scan of the vmapped env (``rollout.py``) and the value predictions.
  2. ``estimate``: reward advantages (CPO: GAE, Eq. 13; MCPO: masked GAE, Eq. 14, or the masked
     Monte Carlo estimator of 4.4.4), cost advantages (GAE, Eq. 13), value targets (CPO: TD(lambda)
     returns; MCPO: the n-step head targets of Eqs. 15-17) and the constraint value ``c``.
  3. ``policy_step``: g and b, H^-1 g and H^-1 b by conjugate gradient on Fisher-vector products,
     the CPO dual (Eqs. 10-12) and the vectorised backtracking line search.
  4. ``fit_values``: the reward value model and the cost value model, Adam on minibatches.
``CPO`` and ``MCPO`` differ only in step 2 and in the reward value model (``algo``).

Units of ``c`` (a decision, see reference-notes.md): cost is 1 only on the unsafe transition, so the
episode cost J_C is the probability of ending unsafe, estimated as the share of the episodes that
ended in the batch that ended unsafe (the previous estimate is kept when no episode ended; it starts
at 0). The cost surrogate is a per-sample mean, and a change of J_C is about L times a change of the
per-sample mean, with L the mean episode length, so c = (J_C - (1 - delta)) / L in surrogate units
(as in safety-starter-agents).

Non-finite guard: when g, b, the CG solutions, c or the proposed step are not finite, the update is
rejected (theta_k kept) and counted in ``rejected_updates``; the line search never accepts a
non-finite candidate; value fits skip minibatches whose loss or gradient is not finite.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs_jax.core import Env
from envs_jax.wrappers import EpisodeStats
from mcpo_jax import advantages as adv_lib
from mcpo_jax import distributions, policy_gradient, reward_heads, trust_region
from mcpo_jax.blocked import blocked_sum
from mcpo_jax.bootstrap import next_values, truncation_capacity
from mcpo_jax.config import Config, HyperParams
from mcpo_jax.networks import (
    Networks,
    OutputNorm,
    cost_value,
    init_params,
    make_networks,
    obs_norm_from_box,
    refresh_output_norm,
    value_outputs,
)
from mcpo_jax.permutation import permutation
from mcpo_jax.rollout import Batch, EnvCarry, episode_metrics, reset_envs, rollout

Array = jax.Array

METRICS = ("return", "unsafe_prob", "safe_return", "episode_length", "goal_prob", "num_episodes",
           "cost_estimate", "kl", "optim_case", "step_frac", "accepted", "rejected_updates",
           "value_loss", "cost_value_loss", "entropy", "lam", "nu")


class TrainState(NamedTuple):
    params: dict[str, Any]
    value_norm: OutputNorm
    value_opt: Any
    cost_opt: Any
    env: EnvCarry
    key: Array
    cost_estimate: Array
    length_estimate: Array
    iteration: Array


class Estimates(NamedTuple):
    """What ``estimate`` hands to the policy step and the value fits (flattened to [B, ...])."""

    obs: Array
    action: Array
    adv: Array
    adv_weight: Array
    cost_adv: Array
    value_targets: Array  # [B, K]
    value_weights: Array  # [B, K]
    cost_targets: Array  # [B]
    c: Array
    cost_estimate: Array
    length_estimate: Array


class _Objectives(NamedTuple):
    theta_k: Array
    unravel: Callable[[Array], Any]
    surrogate_pair: Callable[[Array], tuple[Array, Array]]  # theta -> ([surr, cost_surr], kl)
    surrogate_blocked: Callable[[Array], tuple[Array, Array]]  # the same, ``config.eval_block`` rows at a time
    kl_sub: Callable[[Array], Array]  # theta -> mean KL on the Fisher subsample
    dist_sub: Callable[[Array], tuple[Array, Array]]  # theta -> (mean, log_std) on the Fisher subsample
    kl_of_dist: Callable[[Any, Any], Array]  # (dist_k, dist) -> mean KL on the Fisher subsample
    surrogate_grads: Callable[[], tuple[Array, Array, Array]]  # () -> (g, b, [surr, cost_surr]) at theta_k


class _Direction(NamedTuple):
    x: Array
    info: dict[str, Array]
    finite: Array
    surr_k: Array
    cost_k: Array


class Trainer(NamedTuple):
    """The pieces of ``make_train``: ``init``, ``update`` and ``run`` are pure and jittable."""

    config: Config
    env: Any
    env_params: Any
    nets: Networks
    init: Callable[..., TrainState]
    update: Callable[..., tuple[TrainState, dict[str, Array]]]
    run: Callable[..., tuple[TrainState, dict[str, Array]]]
    train: Callable[..., tuple[TrainState, dict[str, Array]]]
    policy: Callable[[Any, Array], tuple[Array, Array]]
    phases: dict[str, Callable[..., Any]]


def _flat(x: Array) -> Array:
    return x.reshape((-1,) + x.shape[2:])


def _adam_step(params: Any, opt_state: Any, grads: Any, lr: Array, opt: Any) -> tuple[Any, Any]:
    updates, opt_state = opt.update(grads, opt_state, params)
    params = jax.tree_util.tree_map(lambda p, u: p - lr * u, params, updates)
    return params, opt_state


def _all_finite(tree: Any) -> Array:
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


class _Model(NamedTuple):
    """One model of a value fit: parameters, Adam state, ``loss(params, *rows)``, its data and step size."""

    params: Any
    opt_state: Any
    loss_fn: Callable
    data: tuple
    lr: Array


def _shared_gather(data: list[tuple[Array, ...]]) -> Callable[[Array], list[tuple[Array, ...]]]:
    """``idx -> [tuple(d[idx] for d in model_data) ...]`` as one gather of one table of rows.

    The models' arrays (each distinct array once) are laid side by side as the columns of one
    ``[rows, columns]`` table, so a minibatch is one gather instead of one per array and model (five for
    MCPO's pair, observations twice). Values are exactly those of the separate gathers. Arrays of
    different dtypes are gathered one by one."""
    distinct: list[Array] = []
    for arrays in data:
        distinct += [a for a in arrays if not any(a is d for d in distinct)]
    if len({a.dtype for a in distinct}) > 1:
        return lambda idx: [tuple(a[idx] for a in arrays) for arrays in data]
    n = distinct[0].shape[0]
    table = jnp.concatenate([a.reshape(n, -1) for a in distinct], axis=1)
    ends = np.cumsum([int(np.prod(a.shape[1:], dtype=int)) for a in distinct])
    starts = np.r_[0, ends[:-1]]
    where = [[next(i for i, d in enumerate(distinct) if d is a) for a in arrays] for arrays in data]

    def gather(idx: Array) -> list[tuple[Array, ...]]:
        rows = table[idx]
        parts = [rows[..., s:e].reshape(idx.shape + a.shape[1:])
                 for a, s, e in zip(distinct, starts, ends, strict=True)]
        return [tuple(parts[i] for i in ix) for ix in where]

    return gather


def _fit(models: tuple[_Model, ...], keys: Array, opt: Any, epochs: int, minibatches: int
         ) -> tuple[tuple[Any, Any, Array], ...]:
    """Adam on shuffled minibatches for a fixed number of epochs, for several models in one loop.

    ``keys[i]`` draws model i's permutations; a single key (``keys.shape[0] == 1``) gives every model the
    same minibatches. Non-finite minibatches are skipped (per model). Returns ``(params, opt_state,
    first-epoch mean loss)`` per model (the fit error before most updates)."""
    size = models[0].data[0].shape[0]
    mb = size // minibatches
    shared = keys.shape[0] == 1

    def model_step(p, o, m, rows):
        loss, grads = jax.value_and_grad(m.loss_fn)(p, *rows)
        ok = jnp.isfinite(loss) & _all_finite(grads)
        new_p, new_o = _adam_step(p, o, grads, m.lr, opt)
        keep = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(ok, x, y), a, b)
        return keep(new_p, p), keep(new_o, o), jnp.where(ok, loss, jnp.nan)

    gather = _shared_gather([m.data for m in models]) if shared else None

    def minibatch(c, idxs):
        if shared:
            rows = gather(idxs[0])
        else:
            rows = [tuple(d[idx] for d in m.data) for m, idx in zip(models, idxs, strict=True)]
        out = [model_step(p, o, m, r) for (p, o), m, r in zip(c, models, rows, strict=True)]
        return tuple((p, o) for p, o, _ in out), tuple(loss for _, _, loss in out)

    def epoch(carry, perms):
        carry, losses = jax.lax.scan(minibatch, carry, tuple(perms))
        return carry, tuple(jnp.nanmean(x) for x in losses)

    # All permutations up front (the same bits as jax.random.permutation, without XLA CPU's slow
    # two-operand sort): they depend on the keys only, so XLA can sort while the rollout and the
    # policy step run instead of between the epochs.
    perms = [jnp.stack([permutation(k, size)[: mb * minibatches].reshape(minibatches, mb)
                        for k in jax.random.split(key, epochs)]) for key in keys]
    perms = perms * len(models) if shared else perms  # each [epochs, minibatches, mb]
    carry0 = tuple((m.params, m.opt_state) for m in models)
    carry, losses = jax.lax.scan(epoch, carry0, tuple(perms))
    return tuple((p, o, loss[0]) for (p, o), loss in zip(carry, losses, strict=True))


def make_trainer(config: Config, env: Any, env_params: Any) -> Trainer:
    """Build the pure functions of training for one (config, env); nothing is compiled here."""
    if not isinstance(config, Config):
        raise ValueError(f"config must be an mcpo_jax.config.Config, got {type(config).__name__}")
    base = env._env if isinstance(env, EpisodeStats) else env
    if not isinstance(base, Env):
        raise ValueError(f"env must be an envs_jax.core.Env (e.g. from envs_jax.make), got {type(env).__name__}")
    if type(env_params) is not type(base.default_params):
        raise ValueError(f"env_params must be {type(base.default_params).__name__} (the params of {base.name}), "
                         f"got {type(env_params).__name__}")
    env = env if isinstance(env, EpisodeStats) else EpisodeStats(env)
    obs_box = env.observation_space(env_params)
    act_box = env.action_space(env_params)
    obs_dim, act_dim = obs_box.shape[0], act_box.shape[0]
    obs_norm = obs_norm_from_box(obs_box.low, obs_box.high)
    mcpo = config.algo == "mcpo"
    n = config.n_heads
    k_out = n + 1 if mcpo else 1
    fvp_stride = max(1, round(1.0 / config.fvp_fraction))
    capacity = truncation_capacity(config.num_envs, config.num_steps, getattr(base, "max_steps", None))
    opt = optax.scale_by_adam()

    def nets_for(hp: HyperParams) -> Networks:
        return make_networks(config.hidden, act_dim, k_out, hp.init_log_std)

    nets = make_networks(config.hidden, act_dim, k_out, config.init_log_std)

    def value_of(params, norm, x, gamma):
        if config.kernels == "legacy":
            out = value_outputs(nets, params, norm, x)
            return reward_heads.value_from_heads(out, gamma, n) if mcpo else out[..., 0]
        # The same V as a matrix-vector product on [rows, obs] inputs: XLA CPU otherwise fuses the MLP and
        # the heads' weighted sum into one slow kernel (3x the time of the MLP alone for MCPO).
        raw = nets.value.apply(params, x.reshape((-1, x.shape[-1])))
        w = reward_heads.head_discounts(gamma, n) if mcpo else jnp.ones((1,), raw.dtype)
        return (raw @ (w * norm.sigma) + jnp.sum(w * norm.mu)).reshape(x.shape[:-1])

    def cost_value_of(params, x):
        if config.kernels == "legacy":
            return cost_value(nets, params, x)
        return cost_value(nets, params, x.reshape((-1, x.shape[-1]))).reshape(x.shape[:-1])

    # ------------------------------------------------------------------------------------------
    def init(key: Array, hp: HyperParams | None = None, env_params_: Any = None) -> TrainState:
        hp = config.hyperparams() if hp is None else hp
        ep = env_params if env_params_ is None else env_params_
        k_net, k_env, k_run = jax.random.split(key, 3)
        params = init_params(nets_for(hp), k_net, obs_dim)
        norm = OutputNorm(jnp.zeros((k_out,)), jnp.ones((k_out,)))
        return TrainState(
            params=params,
            value_norm=norm,
            value_opt=opt.init(params["value"]),
            cost_opt=opt.init(params["cost_value"]),
            env=reset_envs(env, ep, k_env, config.num_envs),
            key=k_run,
            cost_estimate=jnp.zeros(()),
            length_estimate=jnp.asarray(float(config.num_steps)),
            iteration=jnp.zeros((), jnp.int32),
        )

    # ------------------------------------------------------------------------------------------
    def policy(policy_params: Any, obs: Array) -> tuple[Array, Array]:
        """``(mean, log_std)`` of the policy at raw observations."""
        return nets.policy.apply(policy_params, obs_norm(obs))

    def collect(state: TrainState, key: Array, ep: Any) -> tuple[EnvCarry, Batch, Any]:
        policy_fn = lambda o: policy(state.params["policy"], o)
        return rollout(env, ep, policy_fn, state.env, key, config.num_steps)

    def estimate(state: TrainState, batch: Batch, stats: Any, hp: HyperParams) -> Estimates:
        x = obs_norm(batch.obs)
        params = state.params
        v_fn = lambda o: value_of(params["value"], state.value_norm, obs_norm(o), hp.gamma)
        vc_fn = lambda o: cost_value_of(params["cost_value"], obs_norm(o))
        v = value_of(params["value"], state.value_norm, x, hp.gamma)
        vc = cost_value_of(params["cost_value"], x)
        if config.kernels == "legacy":
            v_next, vc_next = v_fn(batch.next_obs), vc_fn(batch.next_obs)
        else:
            v_next, vc_next = (next_values(fn, vals, batch.next_obs, batch.truncated, capacity)
                               for fn, vals in ((v_fn, v), (vc_fn, vc)))
        ones = jnp.ones_like(batch.reward)
        if not mcpo:
            adv = adv_lib.gae(batch.reward, v, v_next, batch.terminated, batch.done,
                              gamma=hp.gamma, lam=hp.gae_lambda)
            adv_w = ones
            targets, weights = (adv + v)[..., None], ones[..., None]
        else:
            if config.advantage == "masked_mc":
                adv, adv_w = adv_lib.masked_mc(batch.reward, v, v_next, batch.terminated, batch.truncated,
                                               batch.done, batch.unsafe, gamma=hp.gamma)
            else:
                adv = adv_lib.masked_gae(batch.reward, v, v_next, batch.terminated, batch.done,
                                         batch.unsafe, gamma=hp.gamma, lam=hp.gae_lambda)
                adv_w = ones
            targets, weights = reward_heads.head_targets(batch.reward, batch.terminated, batch.truncated,
                                                         batch.unsafe, v, n)
        cost_adv = adv_lib.gae(batch.cost, vc, vc_next, batch.terminated, batch.done,
                               gamma=hp.gamma, lam=hp.gae_lambda)
        m = episode_metrics(stats)
        ended = m["num_episodes"] > 0
        cost_est = jnp.where(ended, m["unsafe_prob"], state.cost_estimate)
        length_est = jnp.where(ended, m["episode_length"], state.length_estimate)
        c = (cost_est - (1.0 - hp.delta)) / jnp.maximum(length_est, 1.0)
        return Estimates(_flat(x), _flat(batch.action), _flat(adv), _flat(adv_w).astype(jnp.float32),
                         _flat(cost_adv), _flat(targets), _flat(weights).astype(jnp.float32),
                         _flat(cost_adv + vc), c, cost_est, length_est)

    # ------------------------------------------------------------------------------------------
    def objectives(policy_params: Any, est: Estimates) -> _Objectives:
        """The surrogates of Eq. 8 and the KL of Eq. 7 as functions of flat parameters."""
        theta_k, unravel = trust_region.flatten(policy_params)
        mean_k, log_std_k = jax.lax.stop_gradient(nets.policy.apply(policy_params, est.obs))
        logp_k = distributions.log_prob(mean_k, log_std_k, est.action)
        w = est.adv_weight
        wsum = jnp.maximum(jnp.sum(w), 1.0)
        a_mean = jnp.sum(w * est.adv) / wsum
        a_std = jnp.sqrt(jnp.sum(w * (est.adv - a_mean) ** 2) / wsum)
        # Standardised reward advantages: the CPO step (Eqs. 10-12) is invariant to their scale.
        adv = jnp.where(w > 0, (est.adv - a_mean) / (a_std + 1e-8), 0.0)

        def dist(theta, obs):
            return nets.policy.apply(unravel(theta), obs)

        def surrogate_pair(theta):
            mean, log_std = dist(theta, est.obs)
            ratio = jnp.exp(distributions.log_prob(mean, log_std, est.action) - logp_k)
            kl = jnp.mean(distributions.kl(mean_k, log_std_k, mean, log_std))
            return jnp.stack([jnp.mean(ratio * adv), jnp.mean(ratio * est.cost_adv)]), kl

        def surrogate_blocked(theta):
            def per_sample(obs, action, logp, a, ca, m_k, ls_k):
                mean, log_std = dist(theta, obs)
                ratio = jnp.exp(distributions.log_prob(mean, log_std, action) - logp)
                return jnp.stack([ratio * a, ratio * ca, distributions.kl(m_k, ls_k, mean, log_std)], axis=-1)

            sums = blocked_sum(per_sample, (est.obs, est.action, logp_k, adv, est.cost_adv, mean_k, log_std_k),
                               config.eval_block) / est.obs.shape[0]
            return sums[:2], sums[2]

        sub_obs = est.obs[::fvp_stride]
        sub_mean, sub_log_std = mean_k[::fvp_stride], log_std_k[::fvp_stride]

        def kl_sub(theta):
            mean, log_std = dist(theta, sub_obs)
            return jnp.mean(distributions.kl(sub_mean, sub_log_std, mean, log_std))

        def kl_of_dist(d_k, d):
            return jnp.mean(distributions.kl(d_k[0], d_k[1], d[0], d[1]))

        def surrogate_grads():
            # g and b with one backward pass (policy_gradient): the gradient of mean_i(ratio_i * A_i) at
            # theta_k is mean_i(ratio_i * A_i * grad log pi_i), a row-weighted sum of log-likelihood gradients.
            def weights_of(mean, log_std):
                ratio = jnp.exp(distributions.log_prob(mean, log_std, est.action) - logp_k)
                return jnp.stack([ratio * adv, ratio * est.cost_adv], axis=-1) / est.obs.shape[0]

            grads, _, _, w = policy_gradient.surrogate_grads(policy_params, est.obs, est.action, weights_of)
            g, b = (trust_region.flatten(jax.tree_util.tree_map(lambda x, i=i: x[i], grads))[0] for i in range(2))
            return g, b, jnp.sum(w, axis=0)

        return _Objectives(theta_k, unravel, surrogate_pair, surrogate_blocked, kl_sub,
                           lambda theta: dist(theta, sub_obs), kl_of_dist, surrogate_grads)

    def direction(obj: _Objectives, est: Estimates, hp: HyperParams) -> _Direction:
        """g, b (one backward pass; legacy: one vjp), H^-1 g and H^-1 b by CG on Fisher-vector products, the CPO
        step."""
        if config.kernels == "legacy":
            surr, pullback = jax.vjp(lambda t: obj.surrogate_pair(t)[0], obj.theta_k)
            g, b = jax.vmap(lambda ct: pullback(ct)[0])(jnp.eye(2, dtype=obj.theta_k.dtype))
        else:
            g, b, surr = obj.surrogate_grads()
        if config.fvp == "linearized":
            fvp = trust_region.linearized_fvp(obj.dist_sub, obj.theta_k, obj.kl_of_dist, hp.cg_damping)
        else:
            fvp = lambda v: trust_region.fisher_vector_product(obj.kl_sub, obj.theta_k, v, hp.cg_damping)
        if config.kernels == "legacy":
            hinv = jax.vmap(lambda rhs: trust_region.conjugate_gradient(fvp, rhs, config.cg_iters))(jnp.stack([g, b]))
        else:
            hinv = jnp.stack([trust_region.conjugate_gradient(fvp, rhs, config.cg_iters) for rhs in (g, b)])
        q, r, s = g @ hinv[0], g @ hinv[1], b @ hinv[1]
        x, info = trust_region.cpo_direction(hinv[0], hinv[1], q, r, s, est.c, hp.kl_step)
        finite = _all_finite((g, b, hinv, x, est.c, info["lam"], info["nu"]))
        return _Direction(jnp.where(finite, x, 0.0), info, finite, surr[0], surr[1])

    def search(obj: _Objectives, est: Estimates, hp: HyperParams, d: _Direction) -> tuple[Any, dict[str, Array]]:
        """The vectorised backtracking line search; non-finite proposals are rejected and counted."""

        def evaluate(theta):
            pair, kl = (obj.surrogate_blocked if config.eval_block > 0 else obj.surrogate_pair)(theta)
            return pair[0], pair[1], kl

        theta_new, ls = trust_region.line_search(
            obj.theta_k, d.x, evaluate, surr_k=d.surr_k, cost_k=d.cost_k, c=est.c, kappa=hp.kl_step,
            case=d.info["case"], num_steps=config.line_search_steps, first=config.line_search_first)
        ok = d.finite & _all_finite(theta_new)
        theta_new = jnp.where(ok, theta_new, obj.theta_k)
        accepted = ls["accepted"] & ok
        new_params = obj.unravel(theta_new)
        _, log_std_new = nets.policy.apply(new_params, est.obs[:1])
        out = {
            "kl": jnp.where(accepted, ls["kl"], 0.0),
            "optim_case": d.info["case"].astype(jnp.float32),
            "step_frac": jnp.where(accepted, ls["step_frac"], 0.0),
            "accepted": accepted.astype(jnp.float32),
            "rejected_updates": (~ok).astype(jnp.float32),
            "entropy": jnp.mean(distributions.entropy(log_std_new[0])),
            "lam": jnp.where(d.finite, d.info["lam"], jnp.nan),
            "nu": jnp.where(d.finite, d.info["nu"], jnp.nan),
        }
        return new_params, out

    def policy_step(policy_params: Any, est: Estimates, hp: HyperParams) -> tuple[Any, dict[str, Array]]:
        """Eqs. 9-12 and the line search: the new policy parameters and their metrics."""
        obj = objectives(policy_params, est)
        return search(obj, est, hp, direction(obj, est, hp))

    # ------------------------------------------------------------------------------------------
    def fit_values(state: TrainState, est: Estimates, key: Array, hp: HyperParams):
        k_v, k_c = jax.random.split(key)
        vparams, norm = refresh_output_norm(state.params["value"], state.value_norm, est.value_targets,
                                            est.value_weights)

        def value_loss(p, obs, tn, wt):
            pred = nets.value.apply(p, obs)
            return jnp.sum(wt * (pred - tn) ** 2) / jnp.maximum(jnp.sum(wt), 1.0)

        # Normalised once here rather than in every minibatch (the same values).
        normed = jnp.where(est.value_weights > 0, (est.value_targets - norm.mu) / norm.sigma, 0.0)

        def cost_loss(p, obs, t):
            return jnp.mean((cost_value(nets, p, obs) - t) ** 2)

        models = (_Model(vparams, state.value_opt, value_loss, (est.obs, normed, est.value_weights),
                         hp.value_lr),
                  _Model(state.params["cost_value"], state.cost_opt, cost_loss, (est.obs, est.cost_targets),
                         hp.cost_value_lr))
        keys = jnp.stack([k_v, k_c]) if config.value_shuffle == "independent" else k_v[None]
        (vparams, vopt, vloss), (cparams, copt, closs) = _fit(models, keys, opt, config.value_epochs,
                                                              config.value_minibatches)
        return vparams, norm, vopt, cparams, copt, {"value_loss": vloss, "cost_value_loss": closs}

    # ------------------------------------------------------------------------------------------
    def update(state: TrainState, hp: HyperParams | None = None, env_params_: Any = None):
        hp = config.hyperparams() if hp is None else hp
        ep = env_params if env_params_ is None else env_params_
        key, k_roll, k_fit = jax.random.split(state.key, 3)
        env_carry, batch, stats = collect(state, k_roll, ep)
        est = estimate(state, batch, stats, hp)
        policy_params, pinfo = policy_step(state.params["policy"], est, hp)
        vparams, norm, vopt, cparams, copt, vinfo = fit_values(state, est, k_fit, hp)
        metrics = dict(episode_metrics(stats), cost_estimate=est.cost_estimate, **pinfo, **vinfo)
        new_state = TrainState(
            params={"policy": policy_params, "value": vparams, "cost_value": cparams},
            value_norm=norm, value_opt=vopt, cost_opt=copt, env=env_carry, key=key,
            cost_estimate=est.cost_estimate, length_estimate=est.length_estimate,
            iteration=state.iteration + 1,
        )
        return new_state, {k: metrics[k] for k in METRICS}

    def run(state: TrainState, hp: HyperParams | None = None, env_params_: Any = None,
            num_iterations: int | None = None):
        """``num_iterations`` (static) updates from ``state``: chunks compose bit-identically."""
        iters = config.num_iterations if num_iterations is None else int(num_iterations)
        body = lambda s, _: update(s, hp, env_params_)
        return jax.lax.scan(body, state, None, length=iters)

    def train(key: Array, hp: HyperParams | None = None, env_params_: Any = None):
        """Init, then ``num_iterations`` updates: ``(state, metrics)`` with metrics ``[num_iterations]``."""
        return run(init(key, hp, env_params_), hp, env_params_)

    phases = {
        "collect": collect,
        "estimate": estimate,
        "direction": lambda pp, est, hp: direction(objectives(pp, est), est, hp),
        "line_search": lambda pp, est, hp, d: search(objectives(pp, est), est, hp, d),
        "policy_step": policy_step,
        "fit_values": fit_values,
    }
    return Trainer(config, env, env_params, nets, init, update, run, train, policy, phases)


def make_train(config: Config, env: Any, env_params: Any) -> Callable[..., tuple[TrainState, dict[str, Array]]]:
    """``train(key, hparams=None, env_params=None) -> (state, metrics)``; jit it, vmap it over seeds."""
    return make_trainer(config, env, env_params).train
