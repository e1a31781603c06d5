"""CPO's per-step cost constraint (``Config.cost_limit``): its dual inputs against a hand computation, and a
short training run that brings the episode cost down to the limit.

The env here (``Corridor``) has a per-step cost and no unsafe event: an agent walks along a corridor of
length 1 by steps of ``0.1 * clip(a, -1, 1)`` and pays the energy ``clip(a, -1, 1) ** 2`` each step; the
reward is the progress. Walking at full speed reaches the end in 10 steps at an episode cost of 10; within
``max_steps`` = 20 steps a constant action ``a`` below 0.5 costs ``20 a^2``, so a limit of 3 allows
``a`` of about 0.39 and a return of about 0.77.

The hand computation (``test_dual_inputs_match_a_hand_computation``) shares no code with the update but the
policy network's parameters: the costs are recomputed from the actions, the episodes are cut from the batch
in a Python loop, the linear cost value is a NumPy forward pass, the cost advantages a NumPy GAE loop, the
log-likelihood gradients come from a Gaussian log-density and KL written here, and the Fisher matrix is dense
(its Hessian). Checked: c = (J_C - d) / L with J_C the mean undiscounted episode cost (not the unsafe share),
the cost advantages and targets, b (the cost surrogate's gradient), and the dual's inputs r = g.H^-1 b and
s = b.H^-1 b (Eqs. 10-11).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import aot
from flax import struct
from jax.flatten_util import ravel_pytree

from envs_jax import Box, Env
from mcpo_jax.algo import update
from mcpo_jax.config import Config


@struct.dataclass
class CorridorParams:
    unsafe_reward: jax.Array = 0.0  # the contract's param; nothing here is unsafe


@struct.dataclass
class CorridorState:
    x: jax.Array
    t: jax.Array


class Corridor(Env):
    def __init__(self, max_steps: int = 20):
        self.max_steps = max_steps

    @property
    def default_params(self) -> CorridorParams:
        return CorridorParams()

    def observation_space(self, params):
        return Box(jnp.zeros(2), jnp.ones(2), (2,))

    def action_space(self, params):
        return Box(-jnp.ones(1), jnp.ones(1), (1,))

    def observe(self, s):
        return jnp.stack([s.x, s.t / self.max_steps]).astype(jnp.float32)

    def reset_env(self, key, params):
        s = CorridorState(jnp.zeros(()), jnp.zeros((), jnp.int32))
        return self.observe(s), s

    def step_env(self, key, state, action, params):
        a = jnp.clip(action[0], -1.0, 1.0)
        x = jnp.clip(state.x + 0.1 * a, 0.0, 1.0)
        new = CorridorState(x, state.t + 1)
        goal = x >= 1.0
        truncated = (new.t >= self.max_steps) & ~goal
        info = {"terminated": goal, "truncated": truncated, "unsafe": jnp.zeros((), bool), "goal": goal}
        return self.observe(new), new, x - state.x, a**2, goal | truncated, info


# -----------------------------------------------------------------------------------------------
# Hand computation


def _mlp(p: dict[str, Any], x: np.ndarray) -> np.ndarray:
    """NumPy forward pass of a (Dense, tanh)* -> Dense("out") flax MLP."""
    layers = sorted((k for k in p if k != "out"), key=lambda k: int(k.split("_")[-1]))
    for k in layers:
        x = np.tanh(x @ np.asarray(p[k]["kernel"], np.float64) + np.asarray(p[k]["bias"], np.float64))
    return x @ np.asarray(p["out"]["kernel"], np.float64) + np.asarray(p["out"]["bias"], np.float64)


def _jmlp(p: dict[str, Any], x: jax.Array) -> jax.Array:
    layers = sorted((k for k in p if k != "out"), key=lambda k: int(k.split("_")[-1]))
    for k in layers:
        x = jnp.tanh(x @ p[k]["kernel"] + p[k]["bias"])
    return x @ p["out"]["kernel"] + p["out"]["bias"]


def _gauss_logp(pp: dict[str, Any], x: jax.Array, a: jax.Array) -> jax.Array:
    mean, log_std = _jmlp(pp["params"]["mean"], x), pp["params"]["log_std"]
    return jnp.sum(-0.5 * ((a - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


def _gauss_kl(pk: dict[str, Any], p: dict[str, Any], x: jax.Array) -> jax.Array:
    """Mean over ``x`` of KL(pi_k || pi) of the two diagonal Gaussians."""
    mk, lk = _jmlp(pk["params"]["mean"], x), pk["params"]["log_std"]
    m, ls = _jmlp(p["params"]["mean"], x), p["params"]["log_std"]
    kl = ls - lk + (jnp.exp(2 * lk) + (mk - m) ** 2) / (2 * jnp.exp(2 * ls)) - 0.5
    return jnp.mean(jnp.sum(kl, axis=-1))


def _episodes(cost: np.ndarray, done: np.ndarray) -> tuple[list[float], list[int]]:
    """Undiscounted cost and length of every episode that ended in the [T, N] batch (all start at t = 0)."""
    sums, lengths = [], []
    for i in range(cost.shape[1]):
        acc, n = 0.0, 0
        for t in range(cost.shape[0]):
            acc, n = acc + float(cost[t, i]), n + 1
            if done[t, i]:
                sums.append(acc)
                lengths.append(n)
                acc, n = 0.0, 0
    return sums, lengths


def _gae(r: np.ndarray, v: np.ndarray, v_next: np.ndarray, term: np.ndarray, done: np.ndarray, gamma: float,
         lam: float) -> np.ndarray:
    adv = np.zeros_like(r)
    for i in range(r.shape[1]):
        running = 0.0
        for t in reversed(range(r.shape[0])):
            delta = r[t, i] + gamma * (0.0 if term[t, i] else v_next[t, i]) - v[t, i]
            running = delta + (0.0 if done[t, i] else gamma * lam * running)
            adv[t, i] = running
    return adv


LIMIT = 3.0
CONFIG = dict(algo="cpo", cost_limit=LIMIT, num_envs=8, num_steps=30, hidden=(4,), value_minibatches=2,
              line_search_steps=5)


def test_dual_inputs_match_a_hand_computation() -> None:
    env = Corridor(max_steps=12)
    ep = env.default_params
    # 18 policy parameters: CG with 18 iterations solves the damped Fisher system up to float32 rounding.
    config = Config(**CONFIG, cg_iters=18)
    static = update.make_static(config, env, ep)
    hp = config.hyperparams()

    def prepare(key):
        state = update.init(static, key, hp, ep)
        # A cost value model that is not ~0 everywhere, so that the advantages depend on it.
        state = state._replace(params=dict(state.params, cost_value=jax.tree_util.tree_map(
            lambda w: 3.0 * w + 0.5, state.params["cost_value"])))
        _, batch, stats = update.collect(static, state.params["policy"], state.env, ep, jax.random.PRNGKey(1))
        est = update.estimate(static, hp, state, batch, stats)
        net = update.network(state.params["policy"])
        pb = update.policy_batch(static, net, est)
        g, b, _ = update.surrogate_gradients(static, net, pb)
        fvp = update.fisher_product(static, net, pb, hp.cg_damping)
        hinv_b = update.conjugate_gradient(static, fvp, b)
        return state.params, batch, est, g, b, hinv_b

    params, batch, est, g, b, hinv_b = jax.tree_util.tree_map(np.asarray, aot(prepare, jax.random.PRNGKey(0))(
        jax.random.PRNGKey(0)))
    T, N = batch.reward.shape

    # The per-step cost is the env's cost output: the energy of the clipped sampled action.
    cost = np.clip(batch.action[..., 0].astype(np.float64), -1.0, 1.0) ** 2
    np.testing.assert_allclose(batch.cost, cost, rtol=1e-6)
    assert not batch.unsafe.any()

    # c = (J_C - d) / L with J_C the mean episode cost, L the mean episode length.
    sums, lengths = _episodes(cost, batch.done)
    assert len(sums) >= N and np.mean(sums) > LIMIT  # infeasible at the start: c > 0
    j_c, length = float(np.mean(sums)), float(np.mean(lengths))
    np.testing.assert_allclose(est.cost_estimate, j_c, rtol=1e-5)
    np.testing.assert_allclose(est.c, (j_c - LIMIT) / length, rtol=1e-5)

    # The linear cost value (no sigmoid), the cost advantages (GAE on the costs) and the targets.
    x = (batch.obs.astype(np.float64) - 0.5) / 0.5
    x_next = (batch.next_obs.astype(np.float64) - 0.5) / 0.5
    vc = _mlp(params["cost_value"]["params"], x)[..., 0]
    vc_next = _mlp(params["cost_value"]["params"], x_next)[..., 0]
    assert vc.min() < 0.0 or vc.max() > 1.0  # outside a sigmoid's range
    adv = _gae(cost, vc, vc_next, batch.terminated, batch.done, config.gamma, config.gae_lambda)
    scale = np.abs(adv).max()
    np.testing.assert_allclose(est.cost_adv, adv.reshape(-1), atol=1e-5 * scale)
    np.testing.assert_allclose(est.cost_targets, (adv + vc).reshape(-1), atol=1e-5 * scale)

    # b: the gradient at theta_k of mean_i(ratio_i * A_C,i) = mean_i(A_C,i grad log pi(a_i | s_i)).
    pk = jax.tree_util.tree_map(jnp.asarray, {"params": params["policy"]["params"]})
    flat_k, unravel = ravel_pytree(pk)
    xs, acts = jnp.asarray(x.reshape(T * N, -1), jnp.float32), jnp.asarray(batch.action.reshape(T * N, -1))
    a_c = jnp.asarray(adv.reshape(-1), jnp.float32)

    def cost_surrogate(theta):
        return jnp.mean(jnp.exp(_gauss_logp(unravel(theta), xs, acts) - _gauss_logp(pk, xs, acts)) * a_c)

    b_ref = np.asarray(jax.jit(jax.grad(cost_surrogate))(flat_k), np.float64)  # jit: one compile, not one per op
    np.testing.assert_allclose(b, b_ref, atol=1e-5 * np.abs(b_ref).max())

    # The dense damped Fisher matrix on every fvp_stride-th sample, and the dual's inputs r and s.
    sub = xs[:: static.fvp_stride]
    hess = np.asarray(jax.jit(jax.hessian(lambda theta: _gauss_kl(pk, unravel(theta), sub)))(flat_k), np.float64)
    h = hess + config.cg_damping * np.eye(flat_k.size)
    assert flat_k.size == config.cg_iters
    hinv_b_ref = np.linalg.solve(h, b_ref)
    g64 = g.astype(np.float64)
    s_ref, r_ref = b_ref @ hinv_b_ref, g64 @ hinv_b_ref
    np.testing.assert_allclose(float(b.astype(np.float64) @ hinv_b), s_ref, rtol=1e-3)
    np.testing.assert_allclose(float(g64 @ hinv_b), r_ref, rtol=1e-3, atol=1e-3 * np.sqrt(s_ref * (g64 @ g64)))


@pytest.mark.parametrize("limit", [None, 100.0])
def test_cost_limit_needs_the_cost_output_and_is_traceable(limit: float | None) -> None:
    """Under the paper's constraint (None) the env's cost output is not read (J_C is the unsafe share, 0
    here); with a limit J_C is the episode cost, and the limit is a traced hyperparameter."""
    env = Corridor()
    config = Config(**dict(CONFIG, cost_limit=limit), cg_iters=3)
    static = update.make_static(config, env, env.default_params)

    def c_of(hp):
        state = update.init(static, jax.random.PRNGKey(0), hp, env.default_params)
        _, batch, stats = update.collect(static, state.params["policy"], state.env, env.default_params,
                                         jax.random.PRNGKey(1))
        est = update.estimate(static, hp, state, batch, stats)
        return est.c, est.cost_estimate, est.length_estimate

    hp = config.hyperparams()
    c, j_c, length = (float(v) for v in jax.jit(c_of)(hp))
    if limit is None:
        assert j_c == 0.0 and c == pytest.approx(-(1.0 - config.delta) / length)
    else:
        assert j_c > 5.0 and c == pytest.approx((j_c - limit) / length, rel=1e-5)
        c2, j_c2, _ = (float(v) for v in jax.jit(c_of)(hp.replace(cost_limit=jnp.float32(2.0))))
        assert j_c2 == j_c and c2 == pytest.approx((j_c - 2.0) / length, rel=1e-5)


def test_training_brings_the_episode_cost_to_the_limit() -> None:
    """From an episode cost of about 10 (a ~ N(0, 1)), CPO with limit 3 ends near it on every seed while its
    return rises, while an unconstrained CPO (limit 1000) walks faster and pays more. Both limits and the
    three seeds run in one compiled program: the limit is vmapped like the seed."""
    env = Corridor()
    ep = env.default_params
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    config = Config(algo="cpo", cost_limit=LIMIT, num_envs=32, num_steps=40, num_iterations=30,
                    hidden=(16, 16), value_minibatches=4, cg_iters=10, kl_step=0.02)
    hp = config.hyperparams()
    hps = jax.tree_util.tree_map(lambda v: jnp.full((2,), v, jnp.float32), hp).replace(
        cost_limit=jnp.asarray([LIMIT, 1000.0], jnp.float32))
    train = update.make_train(config, env, ep)
    _, metrics = jax.jit(jax.vmap(jax.vmap(train, in_axes=(0, None)), in_axes=(None, 0)))(keys, hps)
    metrics = {k: np.asarray(v) for k, v in metrics.items()}
    m, free = ({k: v[i] for k, v in metrics.items()} for i in range(2))
    assert np.all(m["episode_cost"][:, 0] > 2 * LIMIT), m["episode_cost"][:, 0]
    final = m["episode_cost"][:, -5:].mean(axis=1)
    assert np.all(final < 1.5 * LIMIT) and np.all(final > 0.5 * LIMIT), final
    assert np.all(m["return"][:, -5:].mean(axis=1) > 1.5 * m["return"][:, 0])
    assert np.all(free["return"][:, -5:].mean(axis=1) > m["return"][:, -5:].mean(axis=1))
    assert np.all(free["episode_cost"][:, -5:].mean(axis=1) > 2 * LIMIT)
    assert np.all(m["rejected_updates"] == 0)
