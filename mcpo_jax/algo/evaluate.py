"""Evaluation of trained policies (paper Section 5).

- ``evaluate``: N vmapped episodes with the stochastic policy (or its mean), optionally with every
  risk set to 0 (the env's risk-free variant): the paper's *task performance* (Fig. 3c, 10^3 trajectories
  per seed).
- ``deterministic_trajectory``: the path of the mean action from the start (Fig. 2).
- ``vector_field``: the mean action on a grid of 2-D positions, for a policy whose observation starts with a
  position and whose action is a 2-D move (Fig. 2).
- ``eval_row``: one trained row's final evaluation, as the runner and ``mcpo eval`` report it: the sampled-action
  policy (the policy the constraint is about) with the true risk, the mean-action policy with the true risk, and
  the sampled-action policy with every risk set to 0 (the task performance).
Episodes run for a fixed ``max_steps`` under the env's ``step`` with an "alive" mask (what follows the end
of an episode is ignored), so everything is a fixed-cost scan and any env of the contract
(``envs_jax.contract``) can be evaluated. The task performance needs the env's risk-free variant
(:func:`envs_jax.contract.risk_free`, re-exported here); the mean-action path of Fig. 2 the env's
``trajectory`` method (an env with a position defines it: docs/envs.md).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp

from envs_jax.contract import RISK_FIELDS, env_name, has_risk_free, risk_free  # noqa: F401 - public re-exports
from envs_jax.wrappers import without_stats
from mcpo_jax.algo import distributions, update
from mcpo_jax.config import check_int

Array = jax.Array
PolicyFn = Callable[[Any, Array], tuple[Array, ...]]

#: Folded into each seed's key for the final evaluations (so they do not reuse training randomness).
EVAL_SALT = 0x5EED
#: Folded into each seed's key for the mean-action evaluation (``mean``).
MEAN_SALT = 0x3EA7
#: The parts of a row's evaluation (:func:`eval_row`): ``task`` (sampled actions, risks 0), ``eval`` (sampled
#: actions, the true risk) and ``mean`` (the mean action, the true risk).
EVAL_PARTS = ("task", "eval", "mean")
#: Per-row evaluation results (:func:`eval_row`): means over the episodes, and ``episode_cost_se`` the standard
#: error of the mean episode cost over them (its episodes' std / sqrt(N)).
EVAL_FIELDS = ("return", "unsafe_prob", "goal_prob", "length", "episode_cost", "episode_cost_se")


def _check_env_params(env: Any, env_params: Any) -> None:
    """``env_params`` must be the params type of ``env`` (not another env's params)."""
    expected = type(env.default_params)
    if not isinstance(env_params, expected):
        raise ValueError(f"env_params must be the params of {env_name(env)} (a {expected.__name__}), "
                         f"got {type(env_params).__name__}")


def _check_key(key: Any) -> None:
    """``key`` must be one PRNG key: ``jax.random.PRNGKey(seed)`` or ``jax.random.key(seed)``."""
    dtype = getattr(key, "dtype", None)
    shape = getattr(key, "shape", None)
    typed = dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)
    raw = dtype is not None and dtype == jnp.uint32 and shape is not None and len(shape) == 1
    if not ((typed and shape == ()) or raw):
        raise ValueError(f"key must be one PRNG key (jax.random.PRNGKey(seed) or jax.random.key(seed)), got {key!r}")


def evaluate(env: Any, env_params: Any, policy: PolicyFn, policy_params: Any, key: Array, *,
             num_episodes: int = 1000, zero_risk: bool = False, deterministic: bool = False) -> dict[str, Array]:
    """Per-episode ``return``, ``unsafe``, ``goal``, ``length`` and ``cost`` (the undiscounted sum of the env's
    per-step cost output) as arrays ``[num_episodes]``: episode ``i`` resets with ``split(split(key, N)[i])[0]``
    and its step ``t`` draws the action and the env's randomness from ``split(split(split(key, N)[i])[1],
    max_steps)[t]``. ``deterministic``: the distribution's mode (the Gaussian's mean) instead of a sample."""
    check_int("num_episodes", num_episodes)
    env = without_stats(env)
    _check_env_params(env, env_params)
    _check_key(key)
    ep = risk_free(env_params, env) if zero_risk else env_params
    max_steps = env.max_steps
    dist = distributions.for_space(env.action_space(ep))

    def episode(k: Array) -> dict[str, Array]:
        k_reset, k_run = jax.random.split(k)
        obs, state = env.reset(k_reset, ep)

        def step(carry, ks):
            obs, state, alive, ret, length, unsafe, goal, cost = carry
            k_act, k_env = jax.random.split(ks)
            d = policy(policy_params, obs)
            action = dist.mode(d) if deterministic else dist.sample(k_act, d)
            obs2, state2, reward, c, done, info = env.step(k_env, state, action, ep)
            ret = ret + jnp.where(alive, reward, 0.0)
            cost = cost + jnp.where(alive, jnp.asarray(c, jnp.float32), 0.0)
            length = length + alive.astype(jnp.int32)
            unsafe = unsafe | (alive & info["unsafe"])
            goal = goal | (alive & info["goal"])
            alive = alive & ~done
            return (obs2, state2, alive, ret, length, unsafe, goal, cost), None

        init = (obs, state, jnp.array(True), jnp.zeros(()), jnp.zeros((), jnp.int32), jnp.array(False),
                jnp.array(False), jnp.zeros(()))
        (_, _, _, ret, length, unsafe, goal, cost), _ = jax.lax.scan(step, init, jax.random.split(k_run, max_steps))
        return {"return": ret, "unsafe": unsafe, "goal": goal, "length": length, "cost": cost}

    return jax.vmap(episode)(jax.random.split(key, num_episodes))


def deterministic_trajectory(env: Any, env_params: Any, policy: PolicyFn, policy_params: Any,
                             start: Array | None = None, zero_risk: bool = True) -> tuple[Array, Array]:
    """Positions ``[max_steps + 1, 2]`` of the mean-action path from ``start`` (default: the env's
    start) and a mask ``[max_steps + 1]`` of the positions reached before the episode ended: the env's
    ``trajectory(act, params, start)`` with ``act`` the policy's mean action. By default risks are off, so the
    drawn path is the one the policy intends, not one cut short."""
    env = without_stats(env)
    _check_env_params(env, env_params)
    if not callable(getattr(env, "trajectory", None)):
        raise ValueError(f"{env_name(env)} has no trajectory(act, params, start): paths are drawn for envs with "
                         f"a position (docs/envs.md)")
    ep = risk_free(env_params, env) if zero_risk else env_params
    return env.trajectory(lambda obs: policy(policy_params, obs)[0], ep, start)


def vector_field(policy: PolicyFn, policy_params: Any, *, bound: float = 5.0, n: int = 21,
                 extra_obs: Array | None = None) -> tuple[Array, Array, Array, Array]:
    """``X, Y, U, V`` on an ``n x n`` grid: the mean action (clipped to [-1, 1]) at each position.
    ``extra_obs`` is appended to each position (an env's observation beyond the position)."""
    check_int("n", n)
    if isinstance(bound, bool) or not isinstance(bound, numbers.Real) or not 0 < bound < math.inf:
        raise ValueError(f"bound must be a finite number > 0, got {bound!r}")
    xs = jnp.linspace(-bound, bound, n)
    X, Y = jnp.meshgrid(xs, xs)
    pos = jnp.stack([X.ravel(), Y.ravel()], axis=-1)
    obs = pos if extra_obs is None else jnp.concatenate(
        [pos, jnp.broadcast_to(extra_obs, (pos.shape[0],) + jnp.shape(extra_obs))], axis=-1)
    mean, _ = policy(policy_params, obs)
    a = jnp.clip(mean, -1.0, 1.0)
    return X, Y, a[:, 0].reshape(X.shape), a[:, 1].reshape(X.shape)


def episode_means(ev: dict[str, Array]) -> dict[str, Array]:
    """The :data:`EVAL_FIELDS` of :func:`evaluate`'s episodes: their means, and the standard error of the mean
    episode cost (population std / sqrt(N))."""
    n = ev["cost"].shape[0]
    cost = ev["cost"].astype(jnp.float32)
    return {"return": jnp.mean(ev["return"]), "unsafe_prob": jnp.mean(ev["unsafe"].astype(jnp.float32)),
            "goal_prob": jnp.mean(ev["goal"].astype(jnp.float32)),
            "length": jnp.mean(ev["length"].astype(jnp.float32)), "episode_cost": jnp.mean(cost),
            "episode_cost_se": jnp.std(cost) / jnp.sqrt(jnp.float32(n))}


def eval_row(static: Any, policy_params: Any, key: Array, env_params: Any, episodes: int,
             parts: Sequence[str] = EVAL_PARTS) -> dict[str, Any]:
    """One row's evaluation on fresh episodes, ``parts`` of :data:`EVAL_PARTS`: ``episodes`` episodes of the
    sampled-action policy with every risk set to 0 (``task``, when the env has a risk-free variant) and with the
    true risk (``eval``), keys ``split(fold_in(key, EVAL_SALT))`` whichever ``parts`` are asked, and of the
    mean-action policy with the true risk (``mean``, key ``fold_in(key, MEAN_SALT)``); the
    :data:`EVAL_FIELDS` of each (:func:`episode_means`). A policy with running observation statistics is
    evaluated with the statistics it carries, frozen."""
    keys = dict(zip(("task", "eval"), jax.random.split(jax.random.fold_in(key, EVAL_SALT)), strict=True))
    keys["mean"] = jax.random.fold_in(key, MEAN_SALT)
    task = has_risk_free(static.env, env_params)
    res = {}
    for part in parts:
        if part not in keys:
            raise ValueError(f"parts must be among {', '.join(EVAL_PARTS)}; got {part!r}")
        if part == "task" and not task:
            continue
        ev = evaluate(static.env, env_params, partial(update.policy, static), policy_params, keys[part],
                      num_episodes=episodes, zero_risk=part == "task", deterministic=part == "mean")
        res[part] = episode_means(ev)
    return res
