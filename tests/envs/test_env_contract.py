"""The env contract (envs_jax.contract): docs/envs.md's example env runs and learns, broken envs are
refused naming what they lack, unbounded observations are normalised by running statistics, and an env
without a risk-free variant is evaluated at its true risk only.

The example env is the code block of docs/envs.md, executed here, so the documentation cannot drift from
what works. It is a Discrete env, so the learning checks below are also the categorical policy's: with no
slip (nothing unsafe) the return must rise clearly; with slip 0.1 the random initial policy ends about half
its episodes unsafe and the unsafe probability must fall to the bound 1 - delta = 0.2 (4 binomial s.e.).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax import Box
from envs_jax.contract import check_env
from mcpo_jax.algo import evaluate as ev
from mcpo_jax.algo import obs_norm, update
from mcpo_jax.config import Config
from mcpo_jax.runner.loop import run

DOC = Path(__file__).resolve().parents[2] / "docs" / "envs.md"


@pytest.fixture(scope="module")
def doc() -> Any:
    """The namespace of docs/envs.md's example (its ``Ledge`` registered for the module, then removed)."""
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    ns: dict[str, Any] = {}
    exec(compile(blocks[0], str(DOC), "exec"), ns)  # noqa: S102 - the documented example itself
    assert "Ledge" in envs_jax.registered()
    yield ns
    envs_jax._REGISTRY.pop("Ledge", None)


@pytest.mark.slow  # kept out of the fast suite's 5 minutes; run with -m slow
def test_the_docs_example_meets_the_contract_and_its_training_snippet_runs(doc: Any) -> None:
    env, params = doc["make_ledge"](slip=0.2, length=4)
    obs_space, act_space = check_env(env, params)
    assert obs_space.shape == (1,) and act_space.n == 2 and env.length == 4
    assert float(params.slip) == 0.2
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    # The snippet as documented, two iterations of 8 envs x 16 steps.
    snippet = (blocks[1].replace("num_iterations=20", "num_iterations=2").replace("num_envs=64", "num_envs=8")
               .replace("num_steps=50", "num_steps=16"))
    assert snippet.count("jax.jit(") == 1
    ns = dict(doc)
    exec(compile(snippet, str(DOC), "exec"), ns)  # noqa: S102
    assert ns["metrics"]["return"].shape == (3, 2)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(ns["state"].params))


def _train(env: Any, params_list: list[Any], algo: str, iterations: int, seeds: int = 3, **cfg: Any) -> dict:
    config = Config(algo=algo, num_iterations=iterations, **{
        "num_envs": 64, "num_steps": 50, "hidden": (16, 16), "n_heads": 8, "value_minibatches": 4,
        "cg_iters": 5, "line_search_steps": 8, "kl_step": 0.02, "delta": 0.8, **cfg})
    train = update.make_train(config, env, params_list[0])
    eps = jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v, jnp.float32) for v in x]), *params_list)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    fn = jax.jit(jax.vmap(jax.vmap(lambda k, ep: train(k, None, ep), in_axes=(0, None)), in_axes=(None, 0)))
    state, m = jax.device_get(fn.lower(keys, eps).compile()(keys, eps))
    return {"state": state, **{k: np.asarray(v, np.float64) for k, v in m.items()}}


# -m slow: the fast suite trains user envs through the contract below (by module and factory name, an
# unbounded observation box), the categorical policy against autodiff and the dense Fisher
# (tests/algo/test_categorical.py), and MCPO's learning on LakeWorld (tests/algo/test_learning_smoke.py).
@pytest.mark.slow
@pytest.mark.parametrize("algo", ["cpo", "mcpo"])
def test_cpo_and_mcpo_learn_the_discrete_example(doc: Any, algo: str) -> None:
    env, base = doc["make_ledge"]()
    m = _train(env, [base.replace(slip=0.0), base.replace(slip=0.1)], algo, iterations=20)
    assert np.all(m["rejected_updates"] == 0)
    # No slip: nothing is unsafe; walking (return -10) beats crawling (-20 on average).
    assert np.all(m["unsafe_prob"][0] == 0)
    first, last = m["return"][0][:, 0], m["return"][0][:, -5:].mean(axis=1)
    gain = last - first
    assert np.all(gain > 0) and gain.mean() > 5 * gain.std(ddof=1) / math.sqrt(gain.size), (first, last)
    # Slip 0.1: from about 0.5 down to the bound 0.2.
    p, n = m["unsafe_prob"][1], m["num_episodes"][1]
    assert np.all(p[:, 0] > 0.2 + 4 * np.sqrt(0.16 / n[:, 0])), p[:, 0]
    share = (p[:, -10:] * n[:, -10:]).sum(axis=1) / n[:, -10:].sum(axis=1)
    assert np.all(share <= 0.2 + 4 * np.sqrt(0.16 / n[:, -10:].sum(axis=1))), share


# ------------------------------------------------------------------------------------------------
# Broken envs are refused, naming what they lack


def _broken(doc: Any, **changes: Any) -> Any:
    env, _ = doc["make_ledge"]()
    for name, value in changes.items():
        setattr(env, name, value)
    return env


def test_broken_envs_are_refused_naming_what_they_lack(doc: Any) -> None:
    with pytest.raises(ValueError, match="object does not meet the env contract .*missing or invalid reset, step, "
                                         "observation_space, action_space, default_params, max_steps"):
        check_env(object())
    with pytest.raises(ValueError, match="max_steps \\(an int >= 1, got 0\\)"):
        check_env(_broken(doc, max_steps=0))
    env, params = doc["make_ledge"]()
    with pytest.raises(ValueError, match="env_params must be LedgeParams"):
        check_env(env, {"slip": 0.1})
    five = _broken(doc)
    five.step = lambda key, state, action, params: env.step(key, state, action, params)[:5]
    with pytest.raises(ValueError, match="got 5 values .*from_gymnax"):
        check_env(five)
    no_goal = _broken(doc)
    no_goal.step_env = lambda *a: (*env.step_env(*a)[:5], {"terminated": jnp.array(False)})
    with pytest.raises(ValueError, match="info lacks truncated, unsafe, goal"):
        check_env(no_goal)
    wide = _broken(doc)
    wide.observation_space = lambda p: Box(jnp.zeros(3), jnp.ones(3), (3,))
    with pytest.raises(ValueError, match="reset returns obs of shape \\(1,\\), the observation space has \\(3,\\)"):
        check_env(wide)
    int_unsafe = _broken(doc)
    int_unsafe.step_env = lambda *a: (*env.step_env(*a)[:5], dict(env.step_env(*a)[5], unsafe=jnp.int32(0)))
    with pytest.raises(ValueError, match="info\\['unsafe'\\] must be a bool scalar"):
        check_env(int_unsafe)
    with pytest.raises(ValueError, match="does not meet the env contract"):
        update.make_static(Config(num_envs=4, num_steps=8, value_minibatches=2), no_goal, params)
    for name in ("LakeWorld", "CoastWorld", "Foraging"):
        check_env(*envs_jax.make(name))


# ------------------------------------------------------------------------------------------------
# Unbounded observations


def test_merged_statistics_equal_numpy_on_the_concatenation() -> None:
    rng = np.random.default_rng(0)
    parts = [rng.normal(3.0, 2.0, size=(n, 3)).astype(np.float32) for n in (5, 40, 1, 17)]
    stats = obs_norm.empty_stats(3)
    for x in parts:
        stats = obs_norm.merge(stats, jnp.asarray(x))
    allx = np.concatenate(parts).astype(np.float64)
    assert float(stats.count) == len(allx)
    np.testing.assert_allclose(stats.mean, allx.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats.m2 / stats.count, allx.var(0), rtol=1e-4)
    low, high = jnp.array([-1.0, -jnp.inf, 0.0]), jnp.array([3.0, jnp.inf, jnp.inf])
    norm = obs_norm.normaliser(stats, low, high)
    np.testing.assert_allclose(norm.center, [1.0, allx[:, 1].mean(), allx[:, 2].mean()], rtol=1e-5)
    np.testing.assert_allclose(norm.half_range, [2.0, allx[:, 1].std(), allx[:, 2].std()], rtol=1e-4)
    fresh = obs_norm.normaliser(obs_norm.empty_stats(3), low, high)  # no data yet: identity where unbounded
    np.testing.assert_array_equal(fresh.center, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(fresh.half_range, [2.0, 1.0, 1.0])


def test_an_unbounded_observation_box_trains_with_finite_metrics(doc: Any) -> None:
    class OpenLedge(doc["Ledge"]):
        """The ledge observed as raw (tiles walked, steps taken) in an unbounded box."""

        def observation_space(self, params):
            return Box(jnp.full(2, -jnp.inf), jnp.full(2, jnp.inf), (2,))

        def observe(self, state):
            return jnp.stack([state.pos, state.t]).astype(jnp.float32)

    env = OpenLedge()
    iters = 3
    m = _train(env, [env.default_params], "cpo", iterations=iters, seeds=2, num_envs=16, num_steps=25, hidden=(8,),
               cg_iters=2, line_search_steps=2, value_minibatches=2)
    for k in ("return", "value_loss", "cost_value_loss", "kl", "entropy"):
        assert np.all(np.isfinite(m[k])), (k, m[k])
    assert np.all(m["rejected_updates"] == 0)
    stats, norm = m["state"].obs_stats, m["state"].params["policy"]["obs_norm"]
    np.testing.assert_array_equal(stats.count[0], iters * 16 * 25)
    np.testing.assert_array_equal(norm.center, stats.mean)  # the carried map is the statistics'
    assert np.all(stats.mean[:, 1] > 0) and np.all(norm.half_range > 0.5)  # steps taken: mean and spread


# ------------------------------------------------------------------------------------------------
# Evaluation without a risk-free variant


def test_an_env_without_a_risk_free_variant_is_evaluated_at_its_true_risk(doc: Any) -> None:
    class RiskyLedge(doc["Ledge"]):
        risk_free = None  # no risk-free variant, and its params have no rho / risk field

    env = RiskyLedge(length=3, max_steps=8)
    params = env.default_params
    assert not ev.has_risk_free(env, params) and ev.has_risk_free(*doc["make_ledge"]())

    def walk(policy_params: Any, obs: jax.Array) -> tuple[jax.Array]:
        return (jnp.broadcast_to(jnp.array([5.0, -5.0]), obs.shape[:-1] + (2,)),)  # nearly always walk

    with pytest.raises(ValueError, match="RiskyLedge has no risk-free variant"):
        ev.evaluate(env, params, walk, None, jax.random.PRNGKey(0), num_episodes=4, zero_risk=True)
    out = ev.evaluate(env, params.replace(slip=1.0), walk, None, jax.random.PRNGKey(0), num_episodes=4,
                      deterministic=True)
    np.testing.assert_array_equal(out["unsafe"], True)  # the first walking step slips
    np.testing.assert_array_equal(out["length"], 1)
    np.testing.assert_allclose(out["return"], -10.0)


def test_a_user_env_by_module_and_factory_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``module.path:factory`` reaches a user's env from ``envs_jax.make``, the runner and the command line.
    The runner's env here has no risk-free variant: it is evaluated at its true risk only (no ``task``)."""
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    risky = ("\n\nclass RiskyLedge(Ledge):\n    risk_free = None\n\n\n"
             "def make_risky(**overrides):\n    env = RiskyLedge()\n"
             "    return env, env.default_params.replace(**overrides)\n")
    (tmp_path / "my_ledge.py").write_text(blocks[0] + risky)
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        env, params = envs_jax.make("my_ledge:make_ledge", slip=0.3, length=5)
        assert (env.length, float(params.slip)) == (5, 0.3)
        with pytest.raises(ValueError, match="cannot import module 'no_such_module'"):
            envs_jax.make("no_such_module:make")
        with pytest.raises(ValueError, match="module 'my_ledge' has no callable 'nope'"):
            envs_jax.make("my_ledge:nope")
        res = run(Config(algo="mcpo", num_envs=8, num_steps=16, num_iterations=1, hidden=(8,), n_heads=2,
                         value_minibatches=2, cg_iters=2, line_search_steps=2), "my_ledge:make_risky",
                  {"slip": 0.0}, seeds=1, eval_episodes=4, progress=False, fast_compile=True)
        assert res["spec"]["env"] == "my_ledge:make_risky"
        assert np.all(np.isfinite(np.asarray(res["metrics"]["return"])))
        assert "eval" in res and "task" not in res
    finally:
        envs_jax._REGISTRY.pop("Ledge", None)
