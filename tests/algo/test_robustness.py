"""Robustness: non-finite guards (a NaN reward is rejected, theta_k kept, counted in ``rejected_updates``;
value fits skip non-finite minibatches; CG and the CPO dual stay finite on degenerate input) and input
valid random env overrides and hyperparameters run one tiny iteration whose values they reach.

One tiny CPO update is compiled once per module: its iteration takes the traceable hyperparameters and the
env params as arguments, so every drawn case that passes validation reuses the same program. Drawn static
fields (shapes, counts, choices) are therefore either the base value or invalid.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import aot
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import envs_jax
from mcpo_jax.algo import evaluate as ev
from mcpo_jax.algo import trust_region, update
from mcpo_jax.algo.update import METRICS
from mcpo_jax.algo.value_fit import Model, fit
from mcpo_jax.config import Config

BASE = Config(algo="cpo", num_envs=16, num_steps=32, num_iterations=1, n_heads=4, value_epochs=1,
              value_minibatches=2, cg_iters=4, line_search_steps=4)


def _finite(tree: Any) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree_util.tree_leaves(tree))




@pytest.fixture(scope="module")
def base() -> dict[str, Any]:
    """The base env and one jitted iteration ``(key, hparams, env_params) -> (params_0, state, metrics)``."""
    env, params = envs_jax.make("LakeWorld")
    static = update.make_static(BASE, env, params)

    def one_iteration(key: jax.Array, hp: Any, ep: Any) -> tuple[Any, Any, dict[str, jax.Array]]:
        state = update.init(static, key, hp, ep)
        new_state, metrics = update.update(static, hp, ep, state)
        return state.params, new_state, metrics

    run = aot(one_iteration, jax.random.PRNGKey(0), BASE.hyperparams(), params)
    return {"env": env, "params": params, "static": static, "run": run}


# ------------------------------------------------------------------------------------------------
# Non-finite guards

def test_nan_reward_update_is_rejected_and_counted(base: dict[str, Any]) -> None:
    """Unsafe transitions pay NaN (set on the dataclass, bypassing make()'s validation): CPO's g is NaN, so
    the update is rejected, theta_k kept, every parameter stays finite and rejected_updates counts it."""
    key, hp = jax.random.PRNGKey(0), BASE.hyperparams()
    nan_params = base["params"].replace(unsafe_reward=jnp.nan)
    params0, state, m = jax.device_get(base["run"](key, hp, nan_params))
    assert math.isnan(m["return"]) and m["unsafe_prob"] > 0  # NaN rewards did enter the batch
    assert m["rejected_updates"] == 1.0 and m["accepted"] == 0.0
    assert m["kl"] == 0.0 and m["step_frac"] == 0.0
    for a, b in zip(jax.tree_util.tree_leaves(params0["policy"]), jax.tree_util.tree_leaves(state.params["policy"]),
                    strict=True):
        assert np.array_equal(a, b)  # theta_k kept, bit for bit
    assert _finite(state.params) and _finite(state.value_norm)
    assert set(m) == set(METRICS)

    # Control: the same iteration with a finite unsafe reward is not rejected and moves the policy.
    params0, state, m = jax.device_get(base["run"](key, hp, base["params"]))
    assert m["rejected_updates"] == 0.0 and m["accepted"] == 1.0
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(params0["policy"]),
                                                         jax.tree_util.tree_leaves(state.params["policy"]),
                                                         strict=True))


def _quadratic_fit(targets: np.ndarray, minibatches: int = 4, epochs: int = 3) -> tuple[Any, Any, Any, Any]:
    params = {"w": jnp.zeros(())}
    opt = optax.scale_by_adam()
    opt_state = opt.init(params)
    loss_fn = lambda p, t: jnp.mean((p["w"] - t) ** 2)
    run = lambda p, o, t: fit((Model(p, o, loss_fn, (t,), 0.1),), jax.random.PRNGKey(0), opt, epochs, minibatches)[0]
    out = jax.jit(run)(params, opt_state, jnp.asarray(targets, jnp.float32))
    return params, opt_state, out, opt


def test_value_fit_skips_non_finite_minibatches() -> None:
    # All targets NaN: every minibatch is skipped, parameters and optimiser state stay exactly as they were.
    params, opt_state, (p, o, loss), _ = _quadratic_fit(np.full(16, np.nan))
    assert np.isnan(loss)
    assert np.array_equal(p["w"], params["w"])
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(o), jax.tree_util.tree_leaves(opt_state),
                                                    strict=True))
    # One poisoned target: its minibatch is skipped, the others fit; the result stays finite and moves to 1.
    t = np.ones(16)
    t[5] = np.inf
    _, _, (p, o, loss), _ = _quadratic_fit(t)
    assert np.isfinite(p["w"]) and 0.0 < float(p["w"]) <= 1.0
    assert np.isfinite(loss) and _finite(o)


def _singular_fvp(v: jax.Array) -> jax.Array:
    """Fisher-vector product, no damping, of a policy whose distribution ignores theta[2] (KL
    0.5 (d_0^2 + 3 d_1^2) in its parameters d = theta[:2]): the Fisher diag(1, 3, 0), singular along theta[2]."""
    dist = lambda theta: theta[:2]
    kl_of_dist = lambda d_k, d: 0.5 * ((d[0] - d_k[0]) ** 2 + 3.0 * (d[1] - d_k[1]) ** 2)
    return trust_region.fisher_vector_product(dist, jnp.zeros(3), kl_of_dist, 0.0)(v)


_cg = jax.jit(lambda rhs: trust_region.conjugate_gradient(_singular_fvp, rhs, 10))


def test_cg_and_dual_stay_finite_through_a_singular_fisher() -> None:
    """With an undamped singular Fisher, CG on g = 0, b = 0, b along the null direction and b in the range,
    then the CPO step for every sign of c, stay finite (s = 0 and q = 0 included)."""
    vectors = {"zero": jnp.zeros(3), "null": jnp.array([0.0, 0.0, 1.0]), "range": jnp.array([1.0, -2.0, 0.0])}
    sol = {k: _cg(v) for k, v in vectors.items()}
    assert np.array_equal(sol["zero"], np.zeros(3)) and np.array_equal(sol["null"], np.zeros(3))
    np.testing.assert_allclose(sol["range"], [1.0, -2.0 / 3.0, 0.0], rtol=1e-5)
    for name_g in vectors:
        for name_b in vectors:
            g, b, hg, hb = vectors[name_g], vectors[name_b], sol[name_g], sol[name_b]
            for c in (-0.1, 0.0, 0.1):
                x, info = trust_region.cpo_direction(hg, hb, g @ hg, g @ hb, b @ hb, c, 0.01)
                assert _finite((x, info["lam"], info["nu"])), (name_g, name_b, c)


def test_cg_stays_finite_when_b_leaves_the_range_of_a_singular_fisher() -> None:
    x = _cg(jnp.array([1.0, -2.0, 0.5]))
    assert _finite(x) and float(jnp.max(jnp.abs(x))) < 1e3


# ------------------------------------------------------------------------------------------------
# Valid random inputs run: one iteration of the base program with drawn hyperparameters and env params.
# (Invalid inputs, one field at a time, are in test_validation.py.)

VALID_CONFIG = {
    "gamma": st.floats(0.0, 0.999), "gae_lambda": st.floats(0.0, 1.0), "kl_step": st.floats(1e-4, 1.0),
    "delta": st.floats(0.01, 0.99), "cg_damping": st.floats(0.0, 10.0), "value_lr": st.floats(1e-5, 0.1),
    "cost_value_lr": st.floats(1e-5, 0.1), "init_log_std": st.floats(-3.0, 1.0),
}
_POINT = st.tuples(st.floats(-4.5, 4.5), st.floats(-4.5, 4.5))
VALID_ENV = {
    "rho": st.floats(0.0, 1.0), "unsafe_reward": st.floats(-5000.0, 100.0), "goal_radius": st.floats(0.1, 2.0),
    "max_action": st.floats(0.1, 2.0), "goal": _POINT, "start": _POINT.map(np.asarray),
}


@settings(max_examples=20, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(config=st.fixed_dictionaries({}, optional=VALID_CONFIG), env=st.fixed_dictionaries({}, optional=VALID_ENV))
@example(config={}, env={})
@example(config={"gamma": 0.9, "kl_step": 0.05, "cg_damping": 0.0, "delta": 0.5, "init_log_std": -2.0},
         env={"rho": 0.9, "unsafe_reward": -5000.0, "goal": (3.0, -3.0), "start": np.array([4.0, 4.0])})
def test_valid_random_inputs_run_one_iteration(base: dict[str, Any], config: dict[str, Any],
                                              env: dict[str, Any]) -> None:
    """Every traceable value reaches the program (the initial log-std is the drawn ``init_log_std``, an
    accepted step stays inside the drawn KL radius) and the result is finite."""
    cfg = BASE.replace(**config)
    _, params = envs_jax.make("LakeWorld", **env)
    params_0, state, m = jax.device_get(base["run"](jax.random.PRNGKey(1), cfg.hyperparams(), params))
    assert set(m) == set(METRICS)
    assert _finite(state.params["policy"]) and m["rejected_updates"] == 0.0
    np.testing.assert_array_equal(params_0["policy"]["params"]["log_std"],
                                  np.full(2, cfg.init_log_std, np.float32))
    if m["accepted"]:
        assert m["kl"] <= np.float32(cfg.kl_step) * (1 + 1e-4) + 1e-7, (m["kl"], cfg.kl_step)
    else:  # rejected by the line search: theta_k is kept
        assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(params_0["policy"]),
                                                        jax.tree_util.tree_leaves(state.params["policy"]),
                                                        strict=True))


# ------------------------------------------------------------------------------------------------
# evaluate: input checks (before anything is traced)

def _policy(pp: Any, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    return jnp.zeros(obs.shape[:-1] + (2,)), jnp.zeros(2)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"num_episodes": 0}, "num_episodes must be an integer >= 1"),
    ({"num_episodes": 2.0}, "num_episodes must be an integer >= 1"),
    ({"num_episodes": True}, "num_episodes must be an integer >= 1"),
    ({"key": 0}, "key must be one PRNG key"),
    ({"key": jax.random.split(jax.random.PRNGKey(0), 3)}, "key must be one PRNG key"),
    ({"env_params": "foraging"}, "env_params must be the params of LakeWorld"),
])
def test_evaluate_checks_its_input(base: dict[str, Any], kwargs: dict[str, Any], match: str) -> None:
    args = {"env": base["env"], "env_params": base["params"], "policy": _policy, "policy_params": None,
            "key": jax.random.PRNGKey(0), "num_episodes": 4}
    args.update(kwargs)
    if isinstance(args["env_params"], str):
        args["env_params"] = envs_jax.make("Foraging")[1]
    with pytest.raises(ValueError, match=match):
        ev.evaluate(**args)


def test_vector_field_and_trajectory_check_their_input(base: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match="n must be an integer >= 1"):
        ev.vector_field(_policy, None, n=0)
    with pytest.raises(ValueError, match="bound must be a finite number > 0"):
        ev.vector_field(_policy, None, bound=math.inf)
    with pytest.raises(ValueError, match="start must be a position of shape"):
        ev.deterministic_trajectory(base["env"], base["params"], _policy, None, start=jnp.zeros(3))
    with pytest.raises(ValueError, match="env_params must be the params of LakeWorld"):
        ev.deterministic_trajectory(base["env"], envs_jax.make("Foraging")[1], _policy, None)
    x, y, u, v = ev.vector_field(_policy, None, bound=np.float32(2.0), n=3)
    assert x.shape == (3, 3) and float(x.max()) == 2.0
