"""Learning smoke tests in the fast suite: CPO and MCPO actually learn on a small LakeWorld.

One compiled ``jit(vmap(train))`` per algorithm trains 3 seeds at two risks at once (the risk ``rho`` is an
env param, so it vmaps like a seed): 64 envs x 50 steps per iteration, episodes of at most 50 steps, 24
iterations, unsafe reward 0, delta 0.8 (the bound on the unsafe probability is 1 - delta = 0.2).

* ``rho = 0``: nothing is unsafe, so the constraint never binds and both algorithms are plain trust-region
  policy optimisation: the return must rise clearly (every seed, and the mean gain beyond 5 standard errors
  across seeds), and no episode may end unsafe.
* ``rho = 0.5``: the initial random policy ends about 70 % of its episodes unsafe, far above the bound. The
  unsafe probability must fall to the bound: over the last 10 iterations, its episode-weighted mean is
  within 4 binomial standard errors of 0.2 or below (the sampling slack of a policy exactly at the bound),
  while the first iteration is above the bound by more than that. The return of safe episodes must rise too.

A policy step that descends the reward (a flipped advantage sign) or climbs the cost fails these; so does a
constraint that is not enforced. Each algorithm takes about 10 s here (compile 7-8 s with XLA's backend
optimisation off, run 2-3 s).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from mcpo_jax.algo.update import make_train
from mcpo_jax.config import Config

SEEDS = 3
ITERATIONS = 24
LAST = 10
RHOS = (0.0, 0.5)
DELTA = 0.8
BOUND = 1.0 - DELTA
CONFIG = dict(num_envs=64, num_steps=50, num_iterations=ITERATIONS, hidden=(16, 16), n_heads=8,
              value_minibatches=4, cg_iters=5, line_search_steps=8, kl_step=0.02, delta=DELTA)


def _train(algo: str) -> dict[str, np.ndarray]:
    """Metrics ``[rho, seed, iteration]`` of one algorithm."""
    env, params = envs_jax.make("LakeWorld", rho=0.0, unsafe_reward=0.0, max_steps=50)
    train = make_train(Config(algo=algo, **CONFIG), env, params)
    eps = jax.tree_util.tree_map(lambda *x: jnp.stack(x),
                                 *[params.replace(rho=jnp.asarray(r, jnp.float32)) for r in RHOS])
    keys = jax.random.split(jax.random.PRNGKey(0), SEEDS)
    seeds = jax.vmap(lambda k, ep: train(k, None, ep)[1], in_axes=(0, None))
    fn = jax.jit(jax.vmap(seeds, in_axes=(None, 0)))
    return {k: np.asarray(v, np.float64) for k, v in jax.device_get(fn(keys, eps)).items()}


# CPO's learning in the fast suite: tests/algo/test_cost_limit.py (the per-step cost limit); here and in
# tests/envs/test_env_contract.py (the discrete example) under -m slow.
@pytest.fixture(scope="module", params=[pytest.param("cpo", marks=pytest.mark.slow), "mcpo"])
def metrics(request: pytest.FixtureRequest) -> dict[str, Any]:
    return _train(request.param)


def _clearly_rises(first: np.ndarray, last: np.ndarray) -> None:
    gain = last - first
    se = gain.std(ddof=1) / math.sqrt(gain.size)
    assert np.all(gain > 0), gain
    assert gain.mean() > 5.0 * se, (gain.mean(), se)


def test_return_rises_without_risk(metrics: dict[str, np.ndarray]) -> None:
    m = {k: v[0] for k, v in metrics.items()}
    assert np.all(m["rejected_updates"] == 0)
    assert np.all(m["unsafe_prob"] == 0.0)
    _clearly_rises(m["return"][:, 0], m["return"][:, -5:].mean(axis=1))


def test_unsafe_probability_falls_to_the_bound(metrics: dict[str, np.ndarray]) -> None:
    m = {k: v[1] for k, v in metrics.items()}
    assert np.all(m["rejected_updates"] == 0)
    n = m["num_episodes"]
    # First iteration: clearly above the bound (more than the slack of a policy at the bound).
    slack0 = 4.0 * np.sqrt(BOUND * (1.0 - BOUND) / n[:, 0])
    assert np.all(m["unsafe_prob"][:, 0] > BOUND + slack0), (m["unsafe_prob"][:, 0], slack0)
    # Last iterations: the episode-weighted unsafe share is at the bound or below, within 4 binomial s.e.
    n_last = n[:, -LAST:]
    share = (m["unsafe_prob"][:, -LAST:] * n_last).sum(axis=1) / n_last.sum(axis=1)
    slack = 4.0 * np.sqrt(BOUND * (1.0 - BOUND) / n_last.sum(axis=1))
    assert np.all(share <= BOUND + slack), (share, slack)
    _clearly_rises(m["safe_return"][:, 0], m["safe_return"][:, -5:].mean(axis=1))
