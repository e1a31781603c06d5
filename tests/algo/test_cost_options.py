"""The cost side's options and MCPO's ablations, each against a hand computation.

* ``cost_gamma``: the cost advantages and cost value targets of ``estimate`` against a NumPy GAE loop with that
  discount (and, unset, with ``gamma``), on a LakeWorld rollout whose episodes end inside the batch.
* ``cost_truncation="terminal"``: the same loop with a time limit ending the cost-to-go (no bootstrap from
  V_C of the final state), against the default's bootstrap there.
* ``cost_confidence``: J_C is the ended episodes' mean cost plus z standard errors, against a Python loop over
  hand-made batches (the unsafe share and a per-step cost; a batch with no ended episode keeps the last).
* ``cost_window``: J_C and L pooled over the last K batches' ended episodes, against a Python loop over three
  hand-made batches (paper constraint and per-step cost); ``constraint_units="per_episode"``: c = J_C - d.
* ``cost_value_output="linear"``: the cost value is the network's raw output (it leaves [0, 1]).
* MCPO's ``advantage="unmasked_gae"`` is plain GAE (the unsafe transition charged ``-V``), and
  ``value_model="scalar"`` one output fitted to the masked lambda-returns, both against NumPy loops.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import aot

import envs_jax
from mcpo_jax.algo import constraint, update
from mcpo_jax.algo.rollout import EpisodeStatsBatch
from mcpo_jax.config import Config

TINY = dict(num_envs=8, num_steps=24, hidden=(8,), n_heads=4, value_minibatches=2, cg_iters=3, line_search_steps=3)
LAM = 0.95


def np_gae(r, v, v_next, terminated, done, gamma, lam, unsafe=None):
    """GAE (Eq. 13) as a Python loop over ``[T, N]``; with ``unsafe`` the masked form (Eq. 14)."""
    r, v, v_next = (np.asarray(x, np.float64) for x in (r, v, v_next))
    adv = np.zeros_like(r)
    last = np.zeros(r.shape[1])
    for t in reversed(range(r.shape[0])):
        delta = r[t] + gamma * (1.0 - terminated[t]) * v_next[t] - v[t]
        if unsafe is not None:
            delta = np.where(unsafe[t], 0.0, delta)
        last = delta + gamma * lam * (1.0 - done[t]) * last
        adv[t] = last
    return adv


_COMPILED: dict[Config, Any] = {}


def _rollout(config: Config, cost_gamma: float | None = None) -> tuple[Any, Any, Any, Any, Any]:
    # random starts, some beside the lake, and a high risk: episodes end unsafe, safely and by the time limit
    env, ep = envs_jax.make("LakeWorld", max_steps=12, random_start=True, rho=0.9)
    static = update.make_static(config, env, ep)
    hp = config.hyperparams()
    if cost_gamma is not None:
        hp = hp.replace(cost_gamma=cost_gamma)

    def go(key, hp):
        state = update.init(static, key, hp, ep)
        _, batch, stats = update.collect(static, state.params["policy"], state.env, ep, key)
        return state, batch, stats, update.estimate(static, hp, state, batch, stats)

    if config not in _COMPILED:
        _COMPILED[config] = aot(go, jax.random.PRNGKey(3), hp)
    state, batch, stats, est = _COMPILED[config](jax.random.PRNGKey(3), hp)
    return static, hp, state, batch, est


def _values(static, state, batch):
    """V and V_C of the batch and of its true next observations, a full pass (no shortcut)."""
    norm = static.obs_norm
    p = state.params
    v = lambda o: update.reward_value(static, p["value"], state.value_norm, norm(o), 0.995)
    vc = lambda o: update.cost_value_of(static, p["cost_value"], norm(o))
    return (np.asarray(v(batch.obs)), np.asarray(v(batch.next_obs)), np.asarray(vc(batch.obs)),
            np.asarray(vc(batch.next_obs)))


def test_cost_gamma_discounts_the_cost_advantages_as_a_loop() -> None:
    """cost_gamma 0.9 and 1.0 (one program: the discount is traceable once set); unset, the cost advantages use
    gamma (``tests/algo/test_update.py`` checks that form against its reference)."""
    for cost_gamma, est_of in ((0.9, None), (1.0, 1.0)):
        static, hp, state, batch, est = _rollout(Config(algo="cpo", cost_gamma=0.9, **TINY), cost_gamma=est_of)
        assert int(np.sum(np.asarray(batch.done))) > 0 and np.asarray(batch.unsafe).any()
        _, _, vc, vc_next = _values(static, state, batch)
        term, done, unsafe = (np.asarray(x, np.float64) for x in (batch.terminated, batch.done, batch.unsafe))
        ref = np_gae(unsafe, vc, vc_next, term, done, cost_gamma, LAM)
        np.testing.assert_allclose(np.asarray(est.cost_adv), ref.reshape(-1), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(np.asarray(est.cost_targets), (ref + vc).reshape(-1), rtol=1e-4, atol=1e-5)
        other = np_gae(unsafe, vc, vc_next, term, done, 0.995, LAM)  # the comparison can fail: gamma differs
        assert np.max(np.abs(other - ref)) > 1e-3



def test_cost_truncation_terminal_ends_the_cost_at_a_time_limit_as_a_loop() -> None:
    """With ``cost_truncation="terminal"`` a time limit is an end of the cost-to-go (0 after it), as an unsafe
    end is; the default bootstraps there from V_C(final state). Both against the NumPy loop, on a batch with
    truncations (cost_gamma 1, where the difference matters most)."""
    refs = {}
    for mode in ("bootstrap", "terminal"):
        # cost_gamma 0.9 in the Config, 1.0 traced: the bootstrap's program is the cost_gamma test's
        config = Config(algo="cpo", cost_gamma=0.9, cost_truncation=mode, **TINY)
        static, hp, state, batch, est = _rollout(config, cost_gamma=1.0)
        trunc = np.asarray(batch.truncated)
        assert trunc.any() and np.asarray(batch.unsafe).any()
        _, _, vc, vc_next = _values(static, state, batch)
        term, done, unsafe = (np.asarray(x, np.float64) for x in (batch.terminated, batch.done, batch.unsafe))
        ends = np.maximum(term, trunc) if mode == "terminal" else term
        refs[mode] = np_gae(unsafe, vc, vc_next, ends, done, 1.0, LAM)
        np.testing.assert_allclose(np.asarray(est.cost_adv), refs[mode].reshape(-1), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(np.asarray(est.cost_targets), (refs[mode] + vc).reshape(-1), rtol=1e-4,
                                   atol=1e-5)
    # at a truncation the two differ by V_C(final state) (the comparison can fail)
    assert np.max(np.abs(refs["terminal"] - refs["bootstrap"])) > 1e-3

def _stats(done, unsafe, length, cost=None) -> EpisodeStatsBatch:
    n = len(done)
    cost = np.zeros(n) if cost is None else np.asarray(cost)
    return EpisodeStatsBatch(done=jnp.asarray(done).reshape(n, 1), ret=jnp.zeros((n, 1)),
                             unsafe=jnp.asarray(unsafe).reshape(n, 1), goal=jnp.zeros((n, 1), bool),
                             length=jnp.asarray(length, jnp.int32).reshape(n, 1),
                             cost=jnp.asarray(cost, jnp.float32).reshape(n, 1))


BATCHES = [  # (done, unsafe, length, per-step episode cost)
    ([True, False, True, False], [True, False, False, True], [10, 3, 30, 5], [4.0, 9.0, 1.0, 0.0]),
    ([False, False, False, False], [False, True, False, False], [1, 2, 3, 4], [9.0, 9.0, 9.0, 9.0]),
    ([True, True, True, False], [True, True, False, False], [20, 40, 60, 1], [2.0, 3.0, 10.0, 50.0]),
]


@pytest.mark.parametrize("per_step", [False, True])
def test_cost_confidence_adds_z_standard_errors_to_j_c(per_step) -> None:
    fn = jax.jit(constraint.constraint_value, static_argnames=("per_sample", "confidence"))
    delta, limit, z = 0.3, 2.5, 1.5
    cost_est, length_est = jnp.float32(0.0), jnp.float32(24.0)
    ref_j, ref_l = 0.0, 24.0
    for done, unsafe, length, cost in BATCHES:
        c, cost_est, length_est, _ = fn(_stats(done, unsafe, length, cost), cost_est, length_est, jnp.float32(delta),
                                        jnp.float32(limit) if per_step else None, None, True, z)
        x = [float(e) if per_step else float(u) for d, u, e in zip(done, unsafe, cost, strict=True) if d]
        if x:  # population variance of the ended episodes' costs, over n
            mean = sum(x) / len(x)
            var = sum((e - mean) ** 2 for e in x) / len(x)
            ref_j = mean + z * math.sqrt(var / len(x))
            ref_l = sum(n for d, n in zip(done, length, strict=True) if d) / len(x)
        assert float(cost_est) == pytest.approx(ref_j, rel=1e-5) and float(length_est) == pytest.approx(ref_l)
        bound = limit if per_step else 1.0 - delta
        assert float(c) == pytest.approx((ref_j - bound) / ref_l, rel=1e-5, abs=1e-7)
    plain = fn(_stats(*BATCHES[0]), jnp.float32(0.0), jnp.float32(24.0), jnp.float32(delta),
               jnp.float32(limit) if per_step else None, None, True, 0.0)[1]
    assert abs(float(plain) - float(fn(_stats(*BATCHES[0]), jnp.float32(0.0), jnp.float32(24.0), jnp.float32(delta),
                                       jnp.float32(limit) if per_step else None, None, True, z)[1])) > 0.1

@pytest.mark.parametrize("per_step", [False, True])
@pytest.mark.parametrize("k", [1, 2, 3])
def test_cost_window_pools_the_ended_episodes_of_the_last_k_batches(per_step, k) -> None:
    fn = jax.jit(constraint.constraint_value, static_argnames=("per_sample",))
    delta, limit = 0.3, 2.5
    window = jnp.zeros((k, 3), jnp.float32) if k > 1 else None
    cost_est, length_est = jnp.float32(0.0), jnp.float32(24.0)
    seen: list[list[tuple[float, int]]] = []  # (episode cost, length) of every ended episode, batch by batch
    ref_j, ref_l = 0.0, 24.0  # the initial estimates
    for i, (done, unsafe, length, cost) in enumerate(BATCHES):
        stats = _stats(done, unsafe, length, cost)
        c, cost_est, length_est, window = fn(stats, cost_est, length_est, jnp.float32(delta),
                                             jnp.float32(limit) if per_step else None, window)
        seen.append([(cost[j] if per_step else float(unsafe[j]), length[j]) for j in range(4) if done[j]])
        pooled = [e for batch in seen[max(0, i + 1 - k):] for e in batch]
        if pooled:  # else no episode ended in the window: the previous estimates are kept
            ref_j, ref_l = np.mean([e[0] for e in pooled]), np.mean([e[1] for e in pooled])
        bound = limit if per_step else 1.0 - delta
        np.testing.assert_allclose([float(cost_est), float(length_est)], [ref_j, ref_l], rtol=1e-6)
        np.testing.assert_allclose(float(c), (ref_j - bound) / ref_l, rtol=1e-5)
    # per-episode units: c = J_C - d
    c, cost_est, _, _ = fn(stats, cost_est, length_est, jnp.float32(delta), jnp.float32(limit) if per_step else None,
                           window, per_sample=False)
    np.testing.assert_allclose(float(c), float(cost_est) - (limit if per_step else 1.0 - delta), rtol=1e-6)


def test_a_window_estimate_differs_from_the_last_batch() -> None:
    """The comparison above can fail: K = 3 and K = 1 give other estimates on these batches."""
    fn = jax.jit(constraint.constraint_value)
    out = {}
    for k in (1, 3):
        window = jnp.zeros((k, 3), jnp.float32) if k > 1 else None
        est = (jnp.float32(0.0), jnp.float32(24.0))
        for done, unsafe, length, cost in BATCHES:
            _, *est, window = fn(_stats(done, unsafe, length, cost), *est, jnp.float32(0.3), None, window)
        out[k] = float(est[0])
    assert out[1] == pytest.approx(2 / 3) and out[3] == pytest.approx(3 / 5)


def test_cost_value_output_linear_is_the_raw_output() -> None:
    env, ep = envs_jax.make("LakeWorld")
    obs = jnp.linspace(-5.0, 5.0, 20).reshape(10, 2)
    outs = {}
    for output in ("sigmoid", "linear"):
        config = Config(algo="cpo", cost_value_output=output, **TINY)
        static = update.make_static(config, env, ep)
        state = update.init(static, jax.random.PRNGKey(0), config.hyperparams(), ep)
        p = state.params["cost_value"]
        big = jax.tree_util.tree_map(lambda x: 20.0 * x, p)  # outputs well outside [0, 1]
        raw = np.asarray(static.nets.cost_value.apply(big, static.obs_norm(obs))[..., 0])
        outs[output] = (np.asarray(update.cost_value_of(static, big, static.obs_norm(obs))), raw)
    np.testing.assert_allclose(outs["linear"][0], outs["linear"][1], rtol=1e-6)
    np.testing.assert_allclose(outs["sigmoid"][0], 1.0 / (1.0 + np.exp(-outs["sigmoid"][1])), rtol=1e-5)
    assert np.abs(outs["linear"][0]).max() > 1.0 and np.all((outs["sigmoid"][0] >= 0) & (outs["sigmoid"][0] <= 1))


def test_mcpo_unmasked_gae_and_a_scalar_value_model_against_loops() -> None:
    # heads with plain GAE: the unsafe transition keeps its residual -V(s)
    static, hp, state, batch, est = _rollout(Config(algo="mcpo", advantage="unmasked_gae", **TINY))
    v, v_next, _, _ = _values(static, state, batch)
    term, done, unsafe = (np.asarray(x, np.float64) for x in (batch.terminated, batch.done, batch.unsafe))
    r = np.asarray(batch.reward)
    plain, masked = np_gae(r, v, v_next, term, done, 0.995, LAM), np_gae(r, v, v_next, term, done, 0.995, LAM,
                                                                          unsafe.astype(bool))
    np.testing.assert_allclose(np.asarray(est.adv), plain.reshape(-1), rtol=1e-4, atol=1e-4)
    assert np.max(np.abs(plain - masked)) > 1e-2  # the batch has unsafe ends: masking changes the advantages
    assert np.asarray(est.value_targets).shape[-1] == TINY["n_heads"] + 1  # the heads are kept
    # one output fitted to the masked lambda-returns
    static, hp, state, batch, est = _rollout(Config(algo="mcpo", value_model="scalar", **TINY))
    assert static.reward.outputs == 1
    v, v_next, _, _ = _values(static, state, batch)
    masked = np_gae(r, v, v_next, term, done, 0.995, LAM, unsafe.astype(bool))
    np.testing.assert_allclose(np.asarray(est.adv), masked.reshape(-1), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(est.value_targets)[:, 0], (masked + v).reshape(-1), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("per_step", [False, True])
def test_first_only_counts_each_envs_first_episode(per_step) -> None:
    """``first_only`` (``reset_each_iteration``): J_C, L and the confidence term from each env's first ended
    episode of a ``[steps, envs]`` batch, against a plain loop; every ended episode gives another J_C."""
    fn = jax.jit(constraint.constraint_value, static_argnames=("per_sample", "confidence", "first_only"))
    rng = np.random.default_rng(3)
    done = rng.random((20, 6)) < 0.25
    done[-1] = True  # every env ends an episode at the batch's last step at the latest
    unsafe = done & (rng.random((20, 6)) < 0.5)
    length = rng.integers(1, 20, (20, 6))
    cost = rng.random((20, 6)) * 10
    stats = EpisodeStatsBatch(jnp.asarray(done), jnp.zeros((20, 6)), jnp.asarray(unsafe), jnp.zeros((20, 6), bool),
                              jnp.asarray(length), jnp.asarray(cost, jnp.float32))
    first = [next(t for t in range(20) if done[t, i]) for i in range(6)]
    x = [float(cost[t, i]) if per_step else float(unsafe[t, i]) for i, t in enumerate(first)]
    mean, z = float(np.mean(x)), 1.5
    ref_j = mean + z * math.sqrt(float(np.mean((np.asarray(x) - mean) ** 2)) / len(x))
    ref_l = float(np.mean([length[t, i] for i, t in enumerate(first)]))
    limit = jnp.float32(2.5) if per_step else None
    _, j_c, l_est, _ = fn(stats, jnp.float32(0.0), jnp.float32(1.0), jnp.float32(0.3), limit, None, True, z,
                          first_only=True)
    assert float(j_c) == pytest.approx(ref_j, rel=1e-5) and float(l_est) == pytest.approx(ref_l, rel=1e-6)
    _, every, _, _ = fn(stats, jnp.float32(0.0), jnp.float32(1.0), jnp.float32(0.3), limit, None, True, z)
    assert abs(float(every) - ref_j) > 1e-3
