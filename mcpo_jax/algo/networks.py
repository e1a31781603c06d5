"""Network factories: Gaussian or categorical policy, value model with output normalisation, cost value.

All three share the paper's architecture (Section 5): an MLP with hidden layers (64, 32) and tanh.
- Policy: the mean of a diagonal Gaussian (the log-std is a learned, state-independent vector) for Box
  actions; the logits of a categorical for Discrete actions.
- Value (CPO: one output; MCPO: n reward heads + one bootstrap head, Eqs. 15-17): a linear output
  layer followed by a per-output affine de-normalisation ``mu + sigma * y``. The statistics are
  refreshed from each batch's targets and the output layer is rescaled so that the function is
  unchanged by the refresh (the "preserve outputs" step of Pop-Art). This keeps the regression at
  unit scale whatever the reward scale (returns near -500 would otherwise need thousands of Adam
  steps), and because the statistics come from the masked targets only, MCPO stays invariant to
  the unsafe reward.
- Cost value: one output with a sigmoid (the discounted probability of ending unsafe is in [0, 1]).

Observations are mapped to [-1, 1] with the affine map of the env's observation box, a fixed function of
the env; a box with an infinite bound is normalised by running statistics instead (``mcpo_jax.algo.obs_norm``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

Array = jax.Array


class MLP(nn.Module):
    hidden: Sequence[int]
    out_dim: int
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x: Array) -> Array:
        for h in self.hidden:
            x = nn.tanh(nn.Dense(h)(x))
        init = nn.initializers.variance_scaling(self.out_scale**2, "fan_in", "truncated_normal")
        return nn.Dense(self.out_dim, kernel_init=init, name="out")(x)


class GaussianPolicy(nn.Module):
    """``(mean, log_std)`` of a diagonal Gaussian; log-std is state-independent."""

    hidden: Sequence[int]
    action_dim: int
    init_log_std: float = 0.0

    @nn.compact
    def __call__(self, x: Array) -> tuple[Array, Array]:
        mean = MLP(self.hidden, self.action_dim, out_scale=0.1, name="mean")(x)
        log_std = self.param("log_std", lambda _: jnp.full((self.action_dim,), self.init_log_std))
        return mean, jnp.broadcast_to(log_std, mean.shape)


class CategoricalPolicy(nn.Module):
    """``(logits,)`` of a categorical over ``num_actions`` actions (small initial logits: a near-uniform
    initial policy, as the Gaussian's small initial mean)."""

    hidden: Sequence[int]
    num_actions: int

    @nn.compact
    def __call__(self, x: Array) -> tuple[Array]:
        return (MLP(self.hidden, self.num_actions, out_scale=0.1, name="logits")(x),)


class OutputNorm(NamedTuple):
    """Per-output de-normalisation ``mu + sigma * y`` of a value model."""

    mu: Array
    sigma: Array


class ObsNorm(NamedTuple):
    center: Array
    half_range: Array

    def __call__(self, obs: Array) -> Array:
        return (obs - self.center) / self.half_range


class Networks(NamedTuple):
    """The three models of one algorithm; ``apply`` functions take normalised observations."""

    policy: GaussianPolicy | CategoricalPolicy
    value: MLP
    cost_value: MLP
    value_outputs: int


def make_networks(hidden: Sequence[int], action_dim: int, value_outputs: int,
                  init_log_std: float | Array = 0.0, discrete: bool = False,
                  value_hidden: Sequence[int] | None = None) -> Networks:
    """Factory. ``value_outputs`` is 1 for CPO and ``n_heads + 1`` for MCPO. ``discrete``: a categorical
    policy over ``action_dim`` actions (``init_log_std`` unused), else a Gaussian over ``action_dim``
    dimensions. ``value_hidden``: the reward value model's hidden sizes (``None``: ``hidden``)."""
    policy = (CategoricalPolicy(tuple(hidden), action_dim) if discrete
              else GaussianPolicy(tuple(hidden), action_dim, init_log_std))
    return Networks(
        policy=policy,
        value=MLP(tuple(hidden if value_hidden is None else value_hidden), value_outputs),
        cost_value=MLP(tuple(hidden), 1),
        value_outputs=value_outputs,
    )


def init_params(nets: Networks, key: jax.Array, obs_dim: int) -> dict[str, Any]:
    k1, k2, k3 = jax.random.split(key, 3)
    x = jnp.zeros((1, obs_dim))
    return {
        "policy": nets.policy.init(k1, x),
        "value": nets.value.init(k2, x),
        "cost_value": nets.cost_value.init(k3, x),
    }


def value_outputs(nets: Networks, params: Any, norm: OutputNorm, x: Array) -> Array:
    """De-normalised outputs of the value model, shape ``[..., value_outputs]``."""
    return norm.mu + norm.sigma * nets.value.apply(params, x)


def cost_value(nets: Networks, params: Any, x: Array, linear: bool = False) -> Array:
    """Cost value, shape ``[...]``: in [0, 1] (a sigmoid: the probability of ending unsafe, the paper's
    constraint) or, with ``linear``, the raw output (the discounted sum of a per-step cost, any scale)."""
    out = nets.cost_value.apply(params, x)[..., 0]
    return out if linear else jax.nn.sigmoid(out)


def refresh_output_norm(params: Any, norm: OutputNorm, targets: Array, weights: Array,
                        min_sigma: float = 1e-2) -> tuple[Any, OutputNorm]:
    """New (mu, sigma) from weighted targets ``[B, K]``; rescale the output layer so the model's
    de-normalised outputs are unchanged. Outputs with no weight keep their statistics."""
    w = weights.astype(jnp.float32)
    count = jnp.sum(w, axis=0)
    safe_t = jnp.where(w > 0, targets, 0.0)  # masked targets never enter the statistics
    has = count > 0
    denom = jnp.where(has, count, 1.0)
    mu = jnp.sum(w * safe_t, axis=0) / denom
    var = jnp.sum(w * (safe_t - mu) ** 2, axis=0) / denom
    sigma = jnp.maximum(jnp.sqrt(var), min_sigma)
    ok = has & jnp.isfinite(mu) & jnp.isfinite(sigma)
    mu = jnp.where(ok, mu, norm.mu)
    sigma = jnp.where(ok, sigma, norm.sigma)
    out = params["params"]["out"]
    kernel = out["kernel"] * norm.sigma / sigma
    bias = (norm.sigma * out["bias"] + norm.mu - mu) / sigma
    new_params = {"params": dict(params["params"], out={"kernel": kernel, "bias": bias})}
    return new_params, OutputNorm(mu, sigma)
