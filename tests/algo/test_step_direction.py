"""Direction of the policy step (mcpo_jax.algo.update.policy_step) and the constraint value c, against NumPy.

On one fixed small LakeWorld batch (one ``init``, ``collect`` and ``estimate``), the accepted step is checked
against surrogates recomputed here in NumPy, independently of the library's ``policy_batch``, surrogates and
line search: only the policy network's ``(mean, log_std)`` comes from the library (its flax ``apply``); the
Gaussian log-probabilities, the standardisation of the reward advantages and the surrogates
``mean_i(ratio_i * A_std,i)`` and ``mean_i(ratio_i * A_C,i)`` are formed here in float64.

* reward-driven (feasible, c < 0: cases 2-4): the accepted step raises the reward surrogate and keeps the
  cost surrogate's change within -c (a flipped reward advantage makes the step descend the reward);
* recovery (c >= 0, forced by a delta with 1 - delta below the batch's unsafe share: cases 0-1): the accepted
  step lowers the cost surrogate (a negated cost advantage makes it climb the cost);
* c = (J_C - (1 - delta)) / L: against NumPy on the rollout's own episode statistics and on hand-built
  ones, its sign on both sides of the bound, the 1 - delta term (delta varied) and the division by the mean
  episode length (same unsafe share, different lengths), and the fallback when no episode ended.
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

CONFIG = dict(num_envs=16, num_steps=40, n_heads=4, value_minibatches=2, cg_iters=5, line_search_steps=5,
              hidden=(16, 16))
# Episodes of at most 16 steps, so that several end in the 40-step batch and J_C is estimated from them.
ENV_KWARGS = {"max_steps": 16}
# A surrogate change must exceed this (float32 network outputs, float64 sums here) to count as a change.
TOL = 1e-5


class Setup:
    """One algorithm's static bundle, its prepared batch (under any delta) and its compiled policy step."""

    def __init__(self, algo: str) -> None:
        env, self.env_params = envs_jax.make("LakeWorld", **ENV_KWARGS)
        self.config = Config(algo=algo, **CONFIG)
        self.static = update.make_static(self.config, env, self.env_params)
        self.hp = self.config.hyperparams()
        static, ep = self.static, self.env_params

        def prepare(key, hp):
            state = update.init(static, key, hp, ep)
            _, batch, stats = update.collect(static, state.params["policy"], state.env, ep, jax.random.PRNGKey(1))
            return state.params["policy"], update.estimate(static, hp, state, batch, stats), stats

        self.key = jax.random.PRNGKey(0)
        self._prepare = aot(prepare, self.key, self.hp)
        params, est, _ = self._prepare(self.key, self.hp)
        self._step = aot(lambda hp, p, e: update.policy_step(static, hp, p, e), self.hp, params, est)
        self._apply = jax.jit(static.nets.policy.apply)

    def prepare(self, delta: float) -> tuple[Any, Any, Any, Any]:
        hp = self.hp.replace(delta=delta)
        params, est, stats = self._prepare(self.key, hp)
        return hp, params, est, stats

    def step(self, hp: Any, params: Any, est: Any) -> tuple[Any, dict[str, float]]:
        new_params, info = self._step(hp, params, est)
        return new_params, {k: float(v) for k, v in info.items()}

    def dist(self, params: Any, obs: Any) -> tuple[np.ndarray, np.ndarray]:
        mean, log_std = self._apply(params, obs)
        mean = np.asarray(mean, np.float64)
        return mean, np.broadcast_to(np.asarray(log_std, np.float64), mean.shape)


@pytest.fixture(scope="module", params=["cpo", "mcpo"])
def setup(request: pytest.FixtureRequest) -> Setup:
    return Setup(request.param)


# ------------------------------------------------------------------------------------------------
# NumPy references (share no code with mcpo_jax)


def np_log_prob(mean: np.ndarray, log_std: np.ndarray, x: np.ndarray) -> np.ndarray:
    z = (x - mean) / np.exp(log_std)
    return np.sum(-0.5 * z * z - log_std - 0.5 * math.log(2.0 * math.pi), axis=-1)


def np_standardise(adv: np.ndarray, w: np.ndarray) -> np.ndarray:
    wsum = max(w.sum(), 1.0)
    mu = np.sum(w * adv) / wsum
    sd = math.sqrt(np.sum(w * (adv - mu) ** 2) / wsum)
    return np.where(w > 0, (adv - mu) / (sd + 1e-8), 0.0)


def surrogate_changes(s: Setup, params_k: Any, params_new: Any, est: Any) -> tuple[float, float]:
    """``(reward surrogate change, cost surrogate change)`` from theta_k to theta_{k+1}, in NumPy: the
    surrogates are ``mean_i(ratio_i * A_std,i)`` and ``mean_i(ratio_i * A_C,i)``, the ratio 1 at theta_k."""
    action = np.asarray(est.action, np.float64)
    logp_k = np_log_prob(*s.dist(params_k, est.obs), action)
    logp_new = np_log_prob(*s.dist(params_new, est.obs), action)
    ratio = np.exp(logp_new - logp_k)
    a_std = np_standardise(np.asarray(est.adv, np.float64), np.asarray(est.adv_weight, np.float64))
    a_cost = np.asarray(est.cost_adv, np.float64)
    n = action.shape[0]
    surr = (np.sum(ratio * a_std) - np.sum(a_std)) / n
    cost = (np.sum(ratio * a_cost) - np.sum(a_cost)) / n
    return float(surr), float(cost)


def np_constraint(done: np.ndarray, unsafe: np.ndarray, length: np.ndarray, delta: float,
                  cost_estimate: float = 0.0, length_estimate: float = 1.0) -> float:
    """(J_C - (1 - delta)) / L with J_C the unsafe share and L the mean length of the ended episodes."""
    done = np.asarray(done, bool)
    if done.sum() == 0:
        j_c, length_mean = cost_estimate, length_estimate
    else:
        j_c = np.sum(np.asarray(unsafe, bool) & done) / done.sum()
        length_mean = np.sum(np.where(done, length, 0)) / done.sum()
    return float((j_c - (1.0 - delta)) / max(length_mean, 1.0))


def batch_share(stats: Any) -> float:
    done = np.asarray(stats.done, bool)
    return float(np.sum(np.asarray(stats.unsafe, bool) & done) / done.sum())


# ------------------------------------------------------------------------------------------------
# The policy step's direction


@pytest.mark.parametrize("delta", [0.2, "case2"])
def test_reward_driven_step_raises_reward_surrogate(setup: Setup, delta: Any) -> None:
    """Feasible (c < 0): an accepted step raises the NumPy reward surrogate and keeps the cost change <= -c."""
    if delta == "case2":  # c slightly below 0: the linearised constraint plane cuts the trust region
        _, _, _, stats = setup.prepare(0.2)
        delta = 1.0 - batch_share(stats) - 1e-3
    hp, params, est, _ = setup.prepare(delta)
    c = float(est.c)
    assert c < 0
    new_params, info = setup.step(hp, params, est)
    assert info["accepted"] == 1.0 and info["optim_case"] in (2.0, 3.0, 4.0), info
    d_surr, d_cost = surrogate_changes(setup, params, new_params, est)
    assert d_surr > TOL, (d_surr, info)
    assert d_cost <= -c + TOL, (d_cost, c, info)


@pytest.mark.parametrize("margin", [2e-2, 0.5])
def test_recovery_step_lowers_cost_surrogate(setup: Setup, margin: float) -> None:
    """Infeasible side (c >= 0, 1 - delta below the batch's unsafe share by ``margin``): the accepted step
    lowers the NumPy cost surrogate (case 1, the dual, for a small margin; case 0, Eq. 12, for a large one)."""
    _, _, _, stats = setup.prepare(0.2)
    share = batch_share(stats)
    delta = min(1.0 - share + margin, 1.0 - 1e-6)
    hp, params, est, _ = setup.prepare(delta)
    assert float(est.c) >= 0
    new_params, info = setup.step(hp, params, est)
    assert info["accepted"] == 1.0 and info["optim_case"] in (0.0, 1.0), info
    _, d_cost = surrogate_changes(setup, params, new_params, est)
    assert d_cost < -TOL, (d_cost, info)


def test_surrogate_check_can_fail(setup: Setup) -> None:
    """The reference is not vacuous: the reverse step theta_k - (theta_{k+1} - theta_k) lowers the reward
    surrogate in the reward-driven case."""
    hp, params, est, _ = setup.prepare(0.2)
    new_params, _ = setup.step(hp, params, est)
    reverse = jax.tree_util.tree_map(lambda a, b: 2 * a - b, params, new_params)
    d_surr, _ = surrogate_changes(setup, params, reverse, est)
    assert d_surr < -TOL


# ------------------------------------------------------------------------------------------------
# The constraint value c


def test_estimate_c_matches_numpy_on_rollout(setup: Setup) -> None:
    """``estimate``'s c, J_C and L against NumPy on the rollout's own episode statistics, for several delta."""
    for delta in (0.2, 0.5, 0.9, 0.97):
        _, _, est, stats = setup.prepare(delta)
        done = np.asarray(stats.done, bool)
        assert done.sum() > 0
        ref = np_constraint(done, np.asarray(stats.unsafe), np.asarray(stats.length), delta)
        np.testing.assert_allclose(float(est.c), ref, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(float(est.cost_estimate), batch_share(stats), rtol=1e-6)
        np.testing.assert_allclose(float(est.length_estimate), np.asarray(stats.length)[done].mean(), rtol=1e-6)


def _stats(done: list[bool], unsafe: list[bool], length: list[int]) -> EpisodeStatsBatch:
    n = len(done)
    return EpisodeStatsBatch(done=jnp.asarray(done).reshape(n, 1), ret=jnp.zeros((n, 1)),
                             unsafe=jnp.asarray(unsafe).reshape(n, 1), goal=jnp.zeros((n, 1), bool),
                             length=jnp.asarray(length, jnp.int32).reshape(n, 1), cost=jnp.zeros((n, 1)))


constraint_value = jax.jit(constraint.constraint_value)


def _c(stats: EpisodeStatsBatch, delta: float, cost_estimate: float = 0.0, length_estimate: float = 1.0) -> float:
    return float(constraint_value(stats, jnp.float32(cost_estimate), jnp.float32(length_estimate),
                                  jnp.float32(delta))[0])


# 4 ended episodes, 1 unsafe (J_C = 0.25); entries not done (unsafe or long) must be ignored.
DONE = [True, False, True, True, False, True]
UNSAFE = [True, True, False, False, False, False]
SHORT = [4, 50, 6, 8, 70, 6]  # L = 6
LONG = [12, 3, 18, 24, 1, 18]  # L = 18


def test_constraint_value_against_numpy() -> None:
    for length in (SHORT, LONG):
        for delta in (0.1, 0.5, 0.75, 0.8, 0.9):
            got = _c(_stats(DONE, UNSAFE, length), delta)
            np.testing.assert_allclose(got, np_constraint(np.array(DONE), np.array(UNSAFE), np.array(length), delta),
                                       rtol=1e-6, atol=1e-8)


def test_constraint_value_sign_and_bound() -> None:
    """J_C = 0.25: c < 0 when 1 - delta > 0.25 (feasible), c = 0 at the bound, c > 0 beyond it."""
    stats = _stats(DONE, UNSAFE, SHORT)
    assert _c(stats, 0.5) < 0 and _c(stats, 0.7) < 0
    assert abs(_c(stats, 0.75)) < 1e-7
    assert _c(stats, 0.8) > 0 and _c(stats, 0.95) > 0


def test_constraint_value_delta_term() -> None:
    """c is affine in delta with slope 1 / L: c(d2) - c(d1) = (d2 - d1) / L, and c = (0.25 - (1 - delta)) / 6."""
    stats = _stats(DONE, UNSAFE, SHORT)
    np.testing.assert_allclose(_c(stats, 0.9) - _c(stats, 0.3), 0.6 / 6.0, rtol=1e-5)
    np.testing.assert_allclose(_c(stats, 0.3), (0.25 - 0.7) / 6.0, rtol=1e-5)
    np.testing.assert_allclose(_c(stats, 0.9), (0.25 - 0.1) / 6.0, rtol=1e-5)


def test_constraint_value_divided_by_episode_length() -> None:
    """Same unsafe share, mean lengths 6 and 18: c scales as 1 / L."""
    for delta in (0.3, 0.9):
        short, long = _c(_stats(DONE, UNSAFE, SHORT), delta), _c(_stats(DONE, UNSAFE, LONG), delta)
        np.testing.assert_allclose(short * 6.0, long * 18.0, rtol=1e-5)
        np.testing.assert_allclose(short / long, 3.0, rtol=1e-5)


def test_constraint_value_without_ended_episodes() -> None:
    """No episode ended: the previous J_C and L are used (and L < 1 is clamped to 1)."""
    stats = _stats([False] * 3, [True, False, False], [5, 9, 2])
    np.testing.assert_allclose(_c(stats, 0.8, cost_estimate=0.4, length_estimate=10.0), (0.4 - 0.2) / 10.0,
                               rtol=1e-5)
    np.testing.assert_allclose(_c(stats, 0.5, cost_estimate=0.1, length_estimate=0.5), 0.1 - 0.5, rtol=1e-5)
