"""Algorithm 1 of the paper as pure functions; ``make_train(config, env, env_params) -> train(key)``.

One update reads top to bottom as the algorithm (``update``):

1. ``collect``: a rollout scan of the vmapped, auto-resetting env under pi_k.
2. ``estimate``: reward advantages (CPO: GAE, Eq. 13; MCPO: masked GAE, Eq. 14, or the masked Monte
   Carlo estimator of 4.4.4), cost advantages (GAE, Eq. 13), value targets (CPO: TD(lambda) returns;
   MCPO: the n-step head targets of Eqs. 15-17) and the constraint value ``c`` of Eq. 9.
3. ``surrogate_gradients``: g and b, the gradients of the surrogates of Eq. 8 at theta_k (Eq. 9).
4. ``conjugate_gradient`` on Fisher-vector products: H^-1 g and H^-1 b.
5. ``cpo_direction``: the closed-form dual (Eqs. 10-11) or the recovery step (Eq. 12).
6. ``line_search``: backtracking on the constraints of Eq. 8.
7. ``fit_values``: the reward value model (Eq. 16 for MCPO's heads) and the cost value model.

CPO and MCPO differ only in step 2 and in the reward value model: :mod:`mcpo_jax.algo.estimators` picks
their forms once, in :func:`make_static` (``static.reward``, and ``static.cost`` for the constraint), so no
function below branches on the algorithm. Every function takes ``static`` (:class:`Static`, built once:
networks, normalisers, the estimators, sizes) and explicit arrays; nothing is global. ``make_train`` closes
over ``static`` and scans ``update``.

Units of ``c`` (a decision, see docs/design.md): J_C is the probability of ending unsafe (or, with
``config.cost_limit``, the mean episode cost) and c = (J_C - d) / L in the per-sample units of the cost surrogate,
with L the mean episode length (:mod:`mcpo_jax.algo.constraint`).

Non-finite guard: when g, b, the CG solutions, c or the proposed step are not finite, the update is
rejected (theta_k kept) and counted in ``rejected_updates``; the line search never accepts a non-finite
candidate; value fits skip minibatches whose loss or gradient is not finite.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from envs_jax.contract import check_env
from envs_jax.wrappers import EpisodeStats, without_stats
from mcpo_jax.algo import advantages, distributions, obs_norm, policy_gradient, reward_heads, trust_region
from mcpo_jax.algo.constraint import constraint_value, life_table_value
from mcpo_jax.algo.estimators import CostModel, RewardModel, cost_model, reward_model
from mcpo_jax.algo.networks import (
    Networks,
    ObsNorm,
    OutputNorm,
    cost_value,
    init_params,
    make_networks,
    refresh_output_norm,
)
from mcpo_jax.algo.ops.blocked_sum import blocked_sum
from mcpo_jax.algo.ops.next_values import next_values, truncation_capacity
from mcpo_jax.algo.rollout import (
    Batch,
    EnvCarry,
    EpisodeStatsBatch,
    check_episode_starts,
    episode_metrics,
    first_episodes,
    reset_envs,
    rollout,
    start_episodes,
)
from mcpo_jax.algo.value_fit import Model, all_finite, fit
from mcpo_jax.config import Config, HyperParams

Array = jax.Array

METRICS = ("return", "unsafe_prob", "safe_return", "episode_length", "goal_prob", "episode_cost", "num_episodes",
           "cost_estimate", "kl", "optim_case", "step_frac", "accepted", "rejected_updates",
           "value_loss", "cost_value_loss", "entropy", "lam", "nu")


class Static(NamedTuple):
    """What every step needs and nothing traces: the config, the (statistics-wrapped) env, the networks, the
    observation normaliser and sizes derived from them. Built once by :func:`make_static`."""

    config: Config
    env: EpisodeStats
    nets: Networks
    dist: distributions.PolicyDist  # Gaussian (Box actions) or categorical (Discrete actions)
    obs_norm: ObsNorm  # the box's fixed map (finite boxes)
    running_obs: bool  # a bound is infinite: running statistics normalise (mcpo_jax.algo.obs_norm)
    obs_low: Array
    obs_high: Array
    obs_dim: int
    act_dim: int  # action dimensions (Box) or number of actions (Discrete)
    reward: RewardModel  # CPO's or MCPO's reward estimators and value model (estimators.reward_model)
    cost: CostModel  # the constraint: the paper's P(unsafe) or a per-step cost (estimators.cost_model)
    fvp_stride: int  # every fvp_stride-th sample enters the Fisher-vector products
    capacity: int  # truncation buffer of ops.next_values.next_values
    opt: optax.GradientTransformation


class TrainState(NamedTuple):
    params: dict[str, Any]  # {"policy", "value", "cost_value"}
    value_norm: OutputNorm
    value_opt: Any
    cost_opt: Any
    env: EnvCarry
    key: Array
    cost_estimate: Array  # J_C of the last batch in which an episode ended (with cost_confidence, its upper value)
    length_estimate: Array  # mean episode length of that batch
    iteration: Array
    obs_stats: obs_norm.ObsStats | None = None  # running observation statistics (unbounded boxes only)
    cost_window: Array | None = None  # [K, 3] episode-cost, episode and length sums of the last K batches (K > 1)


class Estimates(NamedTuple):
    """What ``estimate`` hands to the policy step and the value fits (samples flattened to [B, ...])."""

    obs: Array  # normalised observations
    action: Array
    adv: Array
    adv_weight: Array  # 0 where the masked Monte Carlo estimator has no estimate
    cost_adv: Array
    value_targets: Array  # [B, K]
    value_weights: Array  # [B, K]
    cost_targets: Array  # [B]
    c: Array
    cost_estimate: Array
    length_estimate: Array
    cost_window: Array | None = None  # the updated window of Config.cost_window > 1


class PolicyBatch(NamedTuple):
    """The samples as the policy step sees them: pi_k's distribution and the standardised advantages."""

    obs: Array
    action: Array
    dist_k: tuple[Array, ...]  # pi_k's distribution parameters: (mean, log_std) or (logits,)
    logp_k: Array
    adv: Array  # standardised reward advantages (0 where unweighted)
    cost_adv: Array


# ------------------------------------------------------------------------------------------------
# Set-up


def make_static(config: Config, env: Any, env_params: Any) -> Static:
    """Check ``config``/``env``/``env_params`` and build the static bundle; nothing is compiled here."""
    if not isinstance(config, Config):
        raise ValueError(f"config must be an mcpo_jax.config.Config, got {type(config).__name__}")
    base = without_stats(env)
    if env_params is None:
        raise ValueError("env_params must be the env's params (e.g. the second value of envs_jax.make), got None")
    obs_box, act_space = check_env(base, env_params)  # names what a user's env lacks, before any compile
    check_episode_starts(config.num_steps, config.stagger_starts, config.reset_each_iteration, base, env_params)
    env = env if isinstance(env, EpisodeStats) else EpisodeStats(base)
    reward, cost = reward_model(config), cost_model(config, getattr(base, "max_steps", None))
    discrete = hasattr(act_space, "n")
    act_dim = act_space.n if discrete else act_space.shape[0]
    return Static(
        config=config,
        env=env,
        nets=make_networks(config.hidden, act_dim, reward.outputs, config.init_log_std, discrete, config.value_hidden),
        dist=distributions.for_space(act_space),
        obs_norm=obs_norm.normaliser(obs_norm.empty_stats(obs_box.shape[0]), obs_box.low, obs_box.high),
        running_obs=not bool(jnp.all(jnp.isfinite(obs_box.low) & jnp.isfinite(obs_box.high))),
        obs_low=jnp.asarray(obs_box.low, jnp.float32),
        obs_high=jnp.asarray(obs_box.high, jnp.float32),
        obs_dim=obs_box.shape[0],
        act_dim=act_dim,
        reward=reward,
        cost=cost,
        fvp_stride=max(1, round(1.0 / config.fvp_fraction)),
        capacity=truncation_capacity(config.num_envs, config.num_steps, getattr(base, "max_steps", None)),
        opt=optax.scale_by_adam(),
    )


def start_envs(static: Static, env_params: Any, key: Array) -> EnvCarry:
    """Fresh episodes in every env (``rollout.start_episodes``: staggered with ``config.stagger_starts``)."""
    return start_episodes(static.env, env_params, key, static.config.num_envs, static.config.stagger_starts)


def init(static: Static, key: Array, hp: HyperParams, env_params: Any) -> TrainState:
    """Fresh networks (the policy's log-std at ``hp.init_log_std``), Adam states and reset envs. Every leaf is
    strongly typed, so a fresh state and one loaded from a checkpoint run the same compiled program."""
    k_net, k_env, k_run = jax.random.split(key, 3)
    nets = make_networks(static.config.hidden, static.act_dim, static.reward.outputs, hp.init_log_std,
                         static.dist is distributions.CATEGORICAL, static.config.value_hidden)
    params = init_params(nets, k_net, static.obs_dim)
    stats = None
    if static.running_obs:  # the normaliser travels with the policy parameters (mcpo_jax.algo.obs_norm)
        stats = obs_norm.empty_stats(static.obs_dim)
        params["policy"] = dict(params["policy"], obs_norm=obs_norm.normaliser(stats, static.obs_low,
                                                                                static.obs_high))
    k_out = static.reward.outputs
    state = TrainState(
        params=params,
        value_norm=OutputNorm(jnp.zeros((k_out,)), jnp.ones((k_out,))),
        value_opt=static.opt.init(params["value"]),
        cost_opt=static.opt.init(params["cost_value"]),
        env=start_envs(static, env_params, k_env),
        key=k_run,
        cost_estimate=jnp.zeros(()),
        length_estimate=jnp.asarray(float(static.config.num_steps)),
        iteration=jnp.zeros((), jnp.int32),
        obs_stats=stats,
        cost_window=jnp.zeros((static.cost.window, 3), jnp.float32) if static.cost.window > 1 else None,
    )
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=jnp.result_type(x)), state)


def policy(static: Static, policy_params: Any, obs: Array) -> tuple[Array, ...]:
    """The policy's distribution parameters at raw observations: ``(mean, log_std)`` of the Gaussian (Box
    actions) or ``(logits,)`` of the categorical (Discrete actions)."""
    return static.nets.policy.apply(network(policy_params), obs_normaliser(static, policy_params)(obs))


def network(policy_params: Any) -> dict[str, Any]:
    """The policy network's own variables (what the CPO step moves), without a carried normaliser."""
    return {"params": policy_params["params"]}


def obs_normaliser(static: Static, policy_params: Any) -> ObsNorm:
    """The observation map: the box's (finite boxes) or the running statistics' carried with the policy."""
    return policy_params["obs_norm"] if static.running_obs else static.obs_norm


# ------------------------------------------------------------------------------------------------
# 1. Collect


def collect(static: Static, policy_params: Any, carry: EnvCarry, env_params: Any, key: Array
            ) -> tuple[EnvCarry, Batch, EpisodeStatsBatch]:
    """``num_steps`` steps of ``num_envs`` envs under pi_k (``rollout.rollout``)."""
    return rollout(static.env, env_params, lambda o: policy(static, policy_params, o), carry, key,
                   static.config.num_steps, static.dist)


# ------------------------------------------------------------------------------------------------
# 2. Estimate


def reward_value(static: Static, value_params: Any, norm: OutputNorm, x: Array, gamma: Array) -> Array:
    """V(s) at normalised observations ``x`` ``[..., obs_dim]``: the value head (CPO) or the heads' discounted
    sum (MCPO, Eq. 17), de-normalised. Formed as one matrix-vector product on flattened rows: the weighted sum
    of the de-normalised heads is ``raw @ (w * sigma) + sum(w * mu)``."""
    raw = static.nets.value.apply(value_params, x.reshape((-1, x.shape[-1])))
    w = static.reward.weights(gamma)
    return (raw @ (w * norm.sigma) + jnp.sum(w * norm.mu)).reshape(x.shape[:-1])


def cost_value_of(static: Static, cost_params: Any, x: Array) -> Array:
    """The cost value V_C(s) at normalised observations ``x`` ``[..., obs_dim]``: in [0, 1] under the
    paper's constraint, linear under a per-step cost (``config.cost_limit``)."""
    flat = x.reshape((-1, x.shape[-1]))
    return cost_value(static.nets, cost_params, flat, static.cost.linear_value).reshape(x.shape[:-1])


def estimate(static: Static, hp: HyperParams, state: TrainState, batch: Batch, stats: EpisodeStatsBatch
             ) -> Estimates:
    """Advantages (Eqs. 13/14), cost advantages (Eq. 13), value targets (Eqs. 15-17) and c (Eq. 9)."""
    params = state.params
    norm = obs_normaliser(static, params["policy"])
    x = norm(batch.obs)
    v_fn = lambda o: reward_value(static, params["value"], state.value_norm, norm(o), hp.gamma)
    vc_fn = lambda o: cost_value_of(static, params["cost_value"], norm(o))
    v = reward_value(static, params["value"], state.value_norm, x, hp.gamma)
    vc = cost_value_of(static, params["cost_value"], x)
    # V(next_obs) mostly equals V(obs[t + 1]), already computed (ops.next_values).
    v_next = next_values(v_fn, v, batch.next_obs, batch.truncated, static.capacity)
    vc_next = next_values(vc_fn, vc, batch.next_obs, batch.truncated, static.capacity)
    adv, adv_w = static.reward.advantages(batch, v, v_next, hp)
    targets, weights = static.reward.targets(batch, v, adv)
    cost_adv = advantages.gae(static.cost.signal(batch), vc, vc_next, static.cost.ends(batch), batch.done,
                              gamma=static.cost.discount(hp), lam=hp.gae_lambda)
    if static.cost.life_table is None:
        c, cost_est, length_est, window = constraint_value(stats, state.cost_estimate, state.length_estimate,
                                                           hp.delta, static.cost.limit(hp), state.cost_window,
                                                           static.cost.per_sample, static.cost.confidence,
                                                           static.config.reset_each_iteration)
    else:
        c, cost_est, length_est, window = life_table_value(stats.length, static.cost.signal(batch),
                                                           batch.terminated, *static.cost.life_table, hp.delta,
                                                           static.cost.limit(hp), static.cost.per_sample)
    return Estimates(_flat(x), _flat(batch.action), _flat(adv), _flat(adv_w).astype(jnp.float32),
                     _flat(cost_adv), _flat(targets), _flat(weights).astype(jnp.float32), _flat(cost_adv + vc),
                     c, cost_est, length_est, window)


# ------------------------------------------------------------------------------------------------
# 3.-6. The policy step


def policy_batch(static: Static, policy_params: Any, est: Estimates) -> PolicyBatch:
    """pi_k on the samples and the standardised reward advantages (the CPO step of Eqs. 10-12 is invariant
    to their scale; unweighted samples get 0)."""
    dist_k = jax.lax.stop_gradient(static.nets.policy.apply(policy_params, est.obs))
    w = est.adv_weight
    wsum = jnp.maximum(jnp.sum(w), 1.0)
    a_mean = jnp.sum(w * est.adv) / wsum
    a_std = jnp.sqrt(jnp.sum(w * (est.adv - a_mean) ** 2) / wsum)
    adv = jnp.where(w > 0, (est.adv - a_mean) / (a_std + 1e-8), 0.0)
    return PolicyBatch(est.obs, est.action, dist_k, static.dist.log_prob(dist_k, est.action), adv, est.cost_adv)


def surrogate_gradients(static: Static, policy_params: Any, pb: PolicyBatch) -> tuple[Array, Array, Array]:
    """``(g, b, surr)``: the flat gradients at theta_k of the reward and cost surrogates of Eq. 8,
    ``mean_i(ratio_i * A_i)`` and ``mean_i(ratio_i * A_C,i)`` (Eq. 9's g and g_c), and their values ``[2]``.

    At theta_k the gradient of ``mean_i(ratio_i * A_i)`` is ``mean_i(ratio_i * A_i * grad log pi_i)``: a
    row-weighted sum of log-likelihood gradients, so both come from one backward pass
    (``policy_gradient.surrogate_grads``)."""
    n = pb.obs.shape[0]

    def weights_of(d: tuple[Array, ...]) -> Array:
        ratio = jnp.exp(static.dist.log_prob(d, pb.action) - pb.logp_k)
        return jnp.stack([ratio * pb.adv, ratio * pb.cost_adv], axis=-1) / n

    grads, _, w = policy_gradient.surrogate_grads(policy_params, pb.obs, pb.action, weights_of, static.dist)
    g, b = (trust_region.flatten(jax.tree_util.tree_map(lambda x, i=i: x[i], grads))[0] for i in range(2))
    return g, b, jnp.sum(w, axis=0)


def fisher_product(static: Static, policy_params: Any, pb: PolicyBatch, damping: Array
                   ) -> Callable[[Array], Array]:
    """``v -> (H + damping I) v`` with H the Fisher matrix (the Hessian of the mean KL of Eq. 7 at theta_k) on
    every ``fvp_stride``-th sample (``trust_region.fisher_vector_product``)."""
    theta_k, unravel = trust_region.flatten(policy_params)
    obs = pb.obs[:: static.fvp_stride]

    def dist(theta: Array) -> tuple[Array, ...]:
        return static.nets.policy.apply(unravel(theta), obs)

    def mean_kl(d_k: tuple[Array, ...], d: tuple[Array, ...]) -> Array:
        return jnp.mean(static.dist.kl(d_k, d))

    return trust_region.fisher_vector_product(dist, theta_k, mean_kl, damping)


def conjugate_gradient(static: Static, fvp: Callable[[Array], Array], rhs: Array) -> Array:
    """``H^-1 rhs`` by ``cg_iters`` iterations of conjugate gradient (for Eqs. 10-12)."""
    return trust_region.conjugate_gradient(fvp, rhs, static.config.cg_iters)


def surrogates_and_kl(static: Static, pb: PolicyBatch, theta: Array, unravel: Callable[[Array], Any]
                      ) -> tuple[Array, Array, Array]:
    """``(surr, cost_surr, kl)`` of Eq. 8 at flat parameters ``theta``, ``eval_block`` samples at a time."""

    def per_sample(obs, action, logp, a, ca, *d_k):
        d = static.nets.policy.apply(unravel(theta), obs)
        ratio = jnp.exp(static.dist.log_prob(d, action) - logp)
        return jnp.stack([ratio * a, ratio * ca, static.dist.kl(d_k, d)], axis=-1)

    sums = blocked_sum(per_sample, (pb.obs, pb.action, pb.logp_k, pb.adv, pb.cost_adv, *pb.dist_k),
                       static.config.eval_block) / pb.obs.shape[0]
    return sums[0], sums[1], sums[2]


def line_search(static: Static, hp: HyperParams, policy_params: Any, pb: PolicyBatch, x: Array,
                step_info: dict[str, Array], surr_k: Array, c: Array) -> tuple[Any, dict[str, Array]]:
    """theta_{k+1} by backtracking from theta_k + x on the constraints of Eq. 8
    (``trust_region.line_search``); ``x`` non-finite (flagged by ``step_info["finite"]``) keeps theta_k."""
    theta_k, unravel = trust_region.flatten(policy_params)
    theta_new, ls = trust_region.line_search(
        theta_k, x, lambda theta: surrogates_and_kl(static, pb, theta, unravel), surr_k=surr_k[0],
        cost_k=surr_k[1], c=c, kappa=hp.kl_step, case=step_info["case"], num_steps=static.config.line_search_steps)
    ok = step_info["finite"] & all_finite(theta_new)
    theta_new = jnp.where(ok, theta_new, theta_k)
    accepted = ls["accepted"] & ok
    new_params = unravel(theta_new)
    # The Gaussian's entropy is the same at every state: one sample gives it exactly.
    d_new = static.nets.policy.apply(new_params, pb.obs[:1] if static.dist.state_independent_entropy
                                      else pb.obs[:: static.fvp_stride])
    return new_params, {
        "kl": jnp.where(accepted, ls["kl"], 0.0),
        "optim_case": step_info["case"].astype(jnp.float32),
        "step_frac": jnp.where(accepted, ls["step_frac"], 0.0),
        "accepted": accepted.astype(jnp.float32),
        "rejected_updates": (~ok).astype(jnp.float32),
        "entropy": jnp.mean(static.dist.entropy(d_new)),
        "lam": jnp.where(step_info["finite"], step_info["lam"], jnp.nan),
        "nu": jnp.where(step_info["finite"], step_info["nu"], jnp.nan),
    }


def policy_step(static: Static, hp: HyperParams, policy_params: Any, est: Estimates
                ) -> tuple[Any, dict[str, Array]]:
    """Steps 3-6: g and b (Eq. 9), H^-1 g and H^-1 b, the CPO step (Eqs. 10-12), the line search. Only the
    network's parameters move (a carried observation normaliser is passed through)."""
    net = network(policy_params)
    pb = policy_batch(static, net, est)
    g, b, surr_k = surrogate_gradients(static, net, pb)
    fvp = fisher_product(static, net, pb, hp.cg_damping)
    hinv_g = conjugate_gradient(static, fvp, g)
    hinv_b = conjugate_gradient(static, fvp, b)
    new_net, pinfo = step_and_search(static, hp, net, pb, (g, b, hinv_g, hinv_b), surr_k, est.c)
    return dict(policy_params, params=new_net["params"]), pinfo


def step_and_search(static: Static, hp: HyperParams, net: Any, pb: PolicyBatch,
                    solved: tuple[Array, Array, Array, Array], surr_k: Array, c: Array) -> tuple[Any, dict[str, Array]]:
    """Steps 5-6 from ``solved = (g, b, H^-1 g, H^-1 b)``: the CPO direction (Eqs. 10-12), the non-finite guard
    (any non-finite input or direction: the step is 0 and the update rejected) and the line search."""
    g, b, hinv_g, hinv_b = solved
    x, info = trust_region.cpo_direction(hinv_g, hinv_b, g @ hinv_g, g @ hinv_b, b @ hinv_b, c, hp.kl_step)
    finite = all_finite((g, b, hinv_g, hinv_b, x, c, info["lam"], info["nu"]))
    return line_search(static, hp, net, pb, jnp.where(finite, x, 0.0), dict(info, finite=finite), surr_k, c)


# ------------------------------------------------------------------------------------------------
# 7. Value fits


class ValueFit(NamedTuple):
    """What :func:`fit_values` returns: the fitted value models, their output statistics and Adam states, and
    ``info`` (the metrics ``value_loss`` and ``cost_value_loss``)."""

    value: Any
    value_norm: OutputNorm
    value_opt: Any
    cost_value: Any
    cost_opt: Any
    info: dict[str, Array]


def fit_values(static: Static, hp: HyperParams, state: TrainState, est: Estimates, key: Array) -> ValueFit:
    """Refresh the value model's output statistics, then fit it (MCPO: the masked head errors of Eq. 16 as
    a weighted MSE) and the cost value model, Adam on the same shuffled minibatches (``value_fit.fit``)."""
    nets = static.nets
    vparams, norm = refresh_output_norm(state.params["value"], state.value_norm, est.value_targets,
                                        est.value_weights)
    # Normalised once here rather than in every minibatch (the same values).
    normed = jnp.where(est.value_weights > 0, (est.value_targets - norm.mu) / norm.sigma, 0.0)

    def value_loss(p, obs, tn, wt):
        return reward_heads.head_loss(nets.value.apply(p, obs), tn, wt)

    def cost_loss(p, obs, t):
        return jnp.mean((cost_value(nets, p, obs, static.cost.linear_value) - t) ** 2)

    models = (Model(vparams, state.value_opt, value_loss, (est.obs, normed, est.value_weights), hp.value_lr),
              Model(state.params["cost_value"], state.cost_opt, cost_loss, (est.obs, est.cost_targets),
                    hp.cost_value_lr))
    (vparams, vopt, vloss), (cparams, copt, closs) = fit(models, key, static.opt, static.config.value_epochs,
                                                         static.config.value_minibatches)
    return ValueFit(vparams, norm, vopt, cparams, copt, {"value_loss": vloss, "cost_value_loss": closs})


# ------------------------------------------------------------------------------------------------
# The update, training


def update(static: Static, hp: HyperParams, env_params: Any, state: TrainState
           ) -> tuple[TrainState, dict[str, Array]]:
    """One iteration of Algorithm 1: ``(state_{k+1}, metrics)`` (names in :data:`METRICS`)."""
    key, k_roll, k_fit = jax.random.split(state.key, 3)
    carry = state.env
    if static.config.reset_each_iteration:  # a static choice: without it the program is the paper's
        carry = reset_envs(static.env, env_params, jax.random.fold_in(k_roll, 1), static.config.num_envs)
    carry, batch, stats = collect(static, state.params["policy"], carry, env_params, k_roll)
    est = estimate(static, hp, state, batch, stats)
    policy_params, pinfo = policy_step(static, hp, state.params["policy"], est)
    fitted = fit_values(static, hp, state, est, k_fit)
    logged = first_episodes(stats) if static.config.reset_each_iteration else stats  # the episodes J_C counts
    metrics = dict(episode_metrics(logged), cost_estimate=est.cost_estimate, **pinfo, **fitted.info)
    new_stats = state.obs_stats
    if static.running_obs:  # this rollout's observations join the statistics; the next rollout uses them
        new_stats = obs_norm.merge(state.obs_stats, batch.obs)
        policy_params = dict(policy_params, obs_norm=obs_norm.normaliser(new_stats, static.obs_low,
                                                                          static.obs_high))
    new_state = TrainState(
        params={"policy": policy_params, "value": fitted.value, "cost_value": fitted.cost_value},
        value_norm=fitted.value_norm, value_opt=fitted.value_opt, cost_opt=fitted.cost_opt, env=carry, key=key,
        cost_estimate=est.cost_estimate, length_estimate=est.length_estimate, iteration=state.iteration + 1,
        obs_stats=new_stats, cost_window=est.cost_window)
    return new_state, {k: metrics[k] for k in METRICS}


def run_updates(static: Static, hp: HyperParams, env_params: Any, state: TrainState, num_iterations: int
                ) -> tuple[TrainState, dict[str, Array]]:
    """``num_iterations`` (static) updates as one ``lax.scan``; chunks compose bit-identically."""
    return jax.lax.scan(lambda s, _: update(static, hp, env_params, s), state, None, length=int(num_iterations))


def make_train(config: Config, env: Any, env_params: Any, static: Static | None = None
               ) -> Callable[..., tuple[TrainState, dict[str, Array]]]:
    """``train(key, hparams=None, env_params=None) -> (state, metrics)`` with metrics ``[num_iterations]``;
    jit it, vmap it over seeds (or over a traceable hyperparameter or env param, like a seed). ``static``:
    ``make_static(config, env, env_params)`` where the caller holds it already (built here otherwise)."""
    static = make_static(config, env, env_params) if static is None else static
    default_ep = env_params

    def train(key: Array, hp: HyperParams | None = None, env_params: Any = None
              ) -> tuple[TrainState, dict[str, Array]]:
        hp = config.hyperparams() if hp is None else hp
        ep = default_ep if env_params is None else env_params
        return run_updates(static, hp, ep, init(static, key, hp, ep), config.num_iterations)

    return train


def _flat(x: Array) -> Array:
    return x.reshape((-1,) + x.shape[2:])


