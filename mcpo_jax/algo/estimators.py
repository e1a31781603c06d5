"""What CPO and MCPO estimate from the rewards and costs, chosen once per config (in ``update.make_static``).

CPO and MCPO share the whole update and differ only here (Section 4): the reward value model and its targets,
and the reward advantages. A :class:`RewardModel` bundles those choices, so the update reads as one algorithm
with no branch on the algorithm's name:

- CPO: one value output, TD(lambda) targets ``A + V``, GAE (Eq. 13).
- MCPO: ``n`` reward heads and a bootstrap head, ``V(s) = sum_k gamma^k R_k(s) + gamma^n R_n(s)`` (Eq. 17), the
  head targets of Eqs. 15-16, and masked GAE (Eq. 14) or the masked Monte Carlo estimator (Section 4.4.4).

A :class:`CostModel` is the constraint: the paper's ``P(unsafe) <= 1 - delta`` (the cost is the unsafe flag, the
cost value a sigmoid) or, with ``Config.cost_limit``, the CMDP constraint on the episode sum of the env's
per-step cost (a linear cost value; docs/design.md, "Per-step costs"); and how it is estimated: the cost
discount, the iterations J_C pools, the units of c, the cost value's output, whether a time limit ends the
cost-to-go (docs/design.md, "The cost side's options"; the defaults are the paper's).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mcpo_jax.algo import advantages, reward_heads
from mcpo_jax.algo.rollout import Batch
from mcpo_jax.config import Config, HyperParams

Array = jax.Array


class RewardModel(NamedTuple):
    """The reward side of CPO or MCPO; see the module docstring."""

    outputs: int  # of the value model: 1 (CPO) or n_heads + 1 (MCPO)
    weights: Callable[[Array], Array]  # gamma -> the weights of the de-normalised outputs in V(s)
    advantages: Callable[[Batch, Array, Array, HyperParams], tuple[Array, Array]]  # -> (A, weight of A) [T, N]
    targets: Callable[[Batch, Array, Array], tuple[Array, Array]]  # (batch, V, A) -> value targets, weights


class CostModel(NamedTuple):
    """The constraint; see the module docstring."""

    signal: Callable[[Batch], Array]  # the per-step cost the cost advantages and value model see
    linear_value: bool  # the cost value model's output: linear (a per-step cost) or a sigmoid (a probability)
    limit: Callable[[HyperParams], Array | None]  # d of J_C <= d; None: the paper's 1 - delta
    discount: Callable[[HyperParams], Array]  # the cost advantages' and cost value's gamma
    per_sample: bool  # c = (J_C - d) / L (the surrogate's units) or c = J_C - d
    window: int  # iterations whose ended episodes J_C and L pool
    life_table: tuple[int, int] | None  # (horizon, age bins) of the life-table J_C and L; None: ended episodes
    # The steps after which the cost advantages do not bootstrap: unsafe or goal ends, and with
    # cost_truncation="terminal" time limits too (the episode ended safe: its cost-to-go is 0).
    ends: Callable[[Batch], Array]
    confidence: float  # z of the upper confidence value J_C + z s.e. (0: the mean, the paper's)


def reward_model(config: Config) -> RewardModel:
    """CPO's or MCPO's :class:`RewardModel` for ``config`` (``algo``, ``advantage`` and ``value_model``)."""
    if config.algo == "cpo":
        return RewardModel(1, _one_output, _gae, _td_lambda_targets)
    estimator = {"gae": _masked_gae, "masked_mc": _masked_mc, "unmasked_gae": _gae}[config.advantage]
    if config.value_model == "scalar":
        return RewardModel(1, _one_output, estimator, _td_lambda_targets)
    return RewardModel(config.n_heads + 1, partial(reward_heads.head_discounts, n=config.n_heads), estimator,
                       partial(_head_targets, n=config.n_heads,
                               lambda_bootstrap=config.head_bootstrap == "lambda_return"))


def cost_model(config: Config, max_steps: int | None = None) -> CostModel:
    """The :class:`CostModel` of ``config``: a per-step cost when ``cost_limit`` is set, else the paper's,
    with the cost side's options (``cost_gamma``, ``cost_window``, ``cost_estimator``, ``constraint_units``,
    ``cost_value_output``, ``cost_truncation``, ``cost_confidence``). ``max_steps`` (the env's episode limit)
    is the horizon of the life-table estimator."""
    if config.per_step_cost:
        signal, limit = (lambda batch: batch.cost), (lambda hp: hp.cost_limit)
    else:
        signal, limit = (lambda batch: batch.unsafe.astype(jnp.float32)), (lambda hp: None)
    linear = config.per_step_cost if config.cost_value_output is None else config.cost_value_output == "linear"
    discount = (lambda hp: hp.gamma) if config.cost_gamma is None else (lambda hp: hp.cost_gamma)
    life_table = None
    if config.cost_estimator == "life_table":
        if max_steps is None or config.life_table_bins > max_steps:
            raise ValueError(f"life_table_bins must be <= the env's max_steps ({max_steps}), "
                             f"got {config.life_table_bins}")
        life_table = (int(max_steps), config.life_table_bins)
    if config.cost_truncation == "terminal":
        ends = lambda batch: batch.terminated | batch.truncated  # noqa: E731
    else:
        ends = lambda batch: batch.terminated  # noqa: E731
    return CostModel(signal, linear, limit, discount, config.constraint_units == "per_sample", config.cost_window,
                     life_table, ends, float(config.cost_confidence))


def _one_output(gamma: Array) -> Array:
    return jnp.ones((1,), jnp.float32)


def _gae(batch: Batch, v: Array, v_next: Array, hp: HyperParams) -> tuple[Array, Array]:
    adv = advantages.gae(batch.reward, v, v_next, batch.terminated, batch.done, gamma=hp.gamma, lam=hp.gae_lambda)
    return adv, jnp.ones_like(batch.reward)


def _masked_gae(batch: Batch, v: Array, v_next: Array, hp: HyperParams) -> tuple[Array, Array]:
    adv = advantages.masked_gae(batch.reward, v, v_next, batch.terminated, batch.done, batch.unsafe, gamma=hp.gamma,
                                lam=hp.gae_lambda)
    return adv, jnp.ones_like(batch.reward)


def _masked_mc(batch: Batch, v: Array, v_next: Array, hp: HyperParams) -> tuple[Array, Array]:
    return advantages.masked_mc(batch.reward, v, v_next, batch.terminated, batch.truncated, batch.done,
                                batch.unsafe, gamma=hp.gamma)


def _td_lambda_targets(batch: Batch, v: Array, adv: Array) -> tuple[Array, Array]:
    return (adv + v)[..., None], jnp.ones_like(batch.reward)[..., None]


def _head_targets(batch: Batch, v: Array, adv: Any, n: int, lambda_bootstrap: bool = False) -> tuple[Array, Array]:
    """Eqs. 15-17's targets; the bootstrap head's is V_old at t + n or, with ``lambda_bootstrap``
    (``Config.head_bootstrap="lambda_return"``), the masked lambda-return V_old + A there: both free of the
    unsafe reward, since the masked advantages are."""
    old = v + adv if lambda_bootstrap else v
    return reward_heads.head_targets(batch.reward, batch.terminated, batch.truncated, batch.unsafe, old, n)
