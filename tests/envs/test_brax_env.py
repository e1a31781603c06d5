"""The Brax adapter against Brax's own envs.

``brax/hopper``: the contract holds; the unsafe transitions are exactly Brax's own ``done`` (the body left its
healthy range: checked also on the torso's height and angle); truncation at ``max_steps``; ``final_obs`` is Brax's
observation after the move; with the default ``healthy_reward`` 0 the reward is that of a Brax Hopper built with
``healthy_reward=0`` and Brax's default reward minus its healthy bonus of 1; the unsafe reward is paid on exactly
the unsafe transitions. Bad input is a ``ValueError`` naming the field; without brax the message names the extra.
Every test that steps the physics is marked slow (``-m slow``): compiling Brax's Hopper takes one to a few
minutes on a 2-core CPU, the ``mcpo train --env brax/hopper`` smoke run about four. The fast ones check the
defaults, the spaces, the contract (by tracing) and the validation.
"""

from __future__ import annotations

import builtins
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax.contract import check_env

needs_brax = pytest.mark.skipif(importlib.util.find_spec("brax") is None,
                                reason='brax is not installed (pip install "mcpo-jax[brax]")')
MAX_STEPS = 40


def test_missing_brax_names_the_extra(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    real_import = builtins.__import__

    def no_brax(name, *args, **kwargs):
        if name == "brax" or name.startswith("brax."):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_brax)
    for mod in [m for m in sys.modules if m == "brax" or m.startswith("brax.")]:
        monkeypatch.delitem(sys.modules, mod)
    with pytest.raises(ImportError, match=r'pip install "mcpo-jax\[brax\]"'):
        envs_jax.make("brax/hopper")
    # The command line says it in one line (exit 2), before anything runs.
    from mcpo_jax import cli

    rc = cli.main(["train", "--env", "brax/hopper", "--seeds", "1", "--iterations", "1", "--out",
                   str(tmp_path / "run"), "--jax-cache", "none", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("mcpo: error:") and err.strip().count("\n") == 0, err
    assert 'pip install "mcpo-jax[brax]"' in err and not (tmp_path / "run").exists()


@needs_brax
def test_validation_names_the_field() -> None:
    cases = [
        ({"name": "brax/hoper"}, "hopper"),
        ({"backend": "fast"}, "backend"),
        ({"healthy_reward": "one"}, "healthy_reward"),
        ({"healthy_reward": float("nan")}, "healthy_reward"),
        ({"name": "brax/halfcheetah", "healthy_reward": 1.0}, "healthy_reward"),
        ({"max_steps": 0}, "max_steps"),
        ({"max_steps": 2.5}, "max_steps"),
        ({"unsafe_reward": [1.0, 2.0]}, "unsafe_reward"),
        ({"healthy_rewrd": 1.0}, "healthy_reward"),
    ]
    for kwargs, needle in cases:
        name = kwargs.pop("name", "brax/hopper")
        with pytest.raises(ValueError, match=needle):
            envs_jax.make(name, **kwargs)
    from envs_jax.brax_env import from_brax

    with pytest.raises(ValueError, match="no_such_kwarg"):
        from_brax("hopper", no_such_kwarg=1)


@needs_brax
def test_defaults_and_spaces() -> None:
    env, params = envs_jax.make("brax/hopper")
    obs_space, act_space = check_env(env, params)
    brax_env = env.unwrapped
    assert env.backend == "spring" and env.max_steps == 1000
    assert env.healthy_reward == 0.0 and brax_env._healthy_reward == 0.0  # passed to Brax's constructor
    assert float(params.unsafe_reward) == 0.0
    # Brax's own reset, run (its observation_size is this reset done eagerly: 8 s of small compilations)
    brax_obs = jax.jit(brax_env.reset)(jax.random.PRNGKey(0)).obs
    assert obs_space.shape == brax_obs.shape and np.all(np.isinf(np.asarray(obs_space.high)))
    np.testing.assert_array_equal(np.asarray(act_space.low), -np.ones(brax_env.action_size))
    np.testing.assert_array_equal(np.asarray(act_space.high), np.ones(brax_env.action_size))


@needs_brax
def test_overrides_reach_brax(monkeypatch: pytest.MonkeyPatch) -> None:
    """``healthy_reward`` and ``backend`` go to Brax's constructor as given (a spy: nothing is built)."""
    from envs_jax.brax_env import _brax_envs

    calls = []

    class Built(Exception):
        pass

    def spy(name, **kwargs):
        calls.append((name, kwargs))
        raise Built

    monkeypatch.setattr(_brax_envs(), "get_environment", spy)
    for overrides, want in (({}, {"backend": "spring", "healthy_reward": 0.0}),
                            ({"healthy_reward": 1.0, "backend": "positional", "max_steps": 7},
                             {"backend": "positional", "healthy_reward": 1.0})):
        with pytest.raises(Built):
            envs_jax.make("brax/hopper", **overrides)
        assert calls[-1] == ("hopper", want)
    with pytest.raises(Built):
        envs_jax.make("brax/halfcheetah")  # no healthy reward to pass
    assert calls[-1] == ("halfcheetah", {"backend": "spring"})


@pytest.fixture(scope="module")
def hopper_run() -> dict:
    """16 hoppers, 90 steps of uniform random actions in [-1.5, 1.5] (half a unit beyond the box, to test the
    clipping), 40-step episodes, unsafe reward -50, with Brax's own Hopper stepped at every step from the same
    state: once as Brax builds it (healthy_reward 1) and once with healthy_reward 0."""
    from envs_jax.brax_env import _brax_envs

    env, params = envs_jax.make("brax/hopper", max_steps=MAX_STEPS, unsafe_reward=-50.0)
    brax_envs = _brax_envs()
    ref1 = brax_envs.get_environment("hopper", backend=env.backend)
    ref0 = brax_envs.get_environment("hopper", backend=env.backend, healthy_reward=0.0)
    n, t = 16, 90

    def run(key):
        k0, k1, k2 = jax.random.split(key, 3)
        _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k0, n), params)
        actions = jax.random.uniform(k1, (t, n, 3), minval=-1.5, maxval=1.5)

        def body(state, xs):
            k, a = xs
            ours = jax.vmap(env.step, in_axes=(0, 0, 0, None))(jax.random.split(k, n), state, a, params)
            clipped = jnp.clip(a, -1.0, 1.0)
            b1 = jax.vmap(ref1.step)(state.brax_state, clipped)
            b0 = jax.vmap(ref0.step)(state.brax_state, clipped)
            _, new_state, reward, cost, done, info = ours
            return new_state, dict(reward=reward, cost=cost, done=done, info=info, time=state.time,
                                   b_done=b1.done, b_reward=b1.reward, b_obs=b1.obs, b0_reward=b0.reward,
                                   b_healthy=b1.metrics["reward_healthy"], z=b1.pipeline_state.x.pos[:, 0, 2],
                                   angle=b1.pipeline_state.q[:, 2])

        return jax.lax.scan(body, state, (jax.random.split(k2, t), actions))[1]

    compiled = jax.jit(run).lower(jax.random.PRNGKey(0)).compile()
    return jax.tree.map(np.asarray, compiled(jax.random.PRNGKey(0)))


@needs_brax
@pytest.mark.slow
def test_falling_is_exactly_brax_done(hopper_run: dict) -> None:
    r = hopper_run
    info = r["info"]
    unsafe = info["unsafe"]
    assert unsafe.any() and not unsafe.all()
    np.testing.assert_array_equal(unsafe, r["b_done"] > 0.5)  # Brax's own unhealthy termination
    np.testing.assert_array_equal(info["terminated"], unsafe)
    assert not info["goal"].any()
    # falling, seen directly: the torso below 0.7 or tilted beyond 0.2 rad (or a state out of range)
    fell = (r["z"] < 0.7) | (np.abs(r["angle"]) > 0.2)
    assert np.all(fell[~unsafe] == False)  # noqa: E712 - no fall goes unmarked
    assert fell[unsafe].mean() > 0.9
    np.testing.assert_array_equal(r["cost"], unsafe.astype(np.float32))
    np.testing.assert_array_equal(info["final_obs"], r["b_obs"])  # Brax's observation after the move


@needs_brax
@pytest.mark.slow
def test_truncation_at_max_steps(hopper_run: dict) -> None:
    r = hopper_run
    info = r["info"]
    length = r["time"] + 1  # the step count of the transition within its episode
    assert info["truncated"].any()
    np.testing.assert_array_equal(info["truncated"], (length == MAX_STEPS) & ~info["unsafe"])
    assert length.max() == MAX_STEPS
    np.testing.assert_array_equal(r["done"], info["unsafe"] | info["truncated"])
    # after a done the next transition starts a fresh episode
    np.testing.assert_array_equal(r["time"][1:][r["done"][:-1]], 0)


@needs_brax
@pytest.mark.slow
def test_reward_has_no_healthy_bonus_and_unsafe_reward_on_exactly_the_falls(hopper_run: dict) -> None:
    r = hopper_run
    unsafe = r["info"]["unsafe"]
    np.testing.assert_array_equal(r["reward"][unsafe], -50.0)
    np.testing.assert_array_equal(r["reward"][~unsafe], r["b0_reward"][~unsafe])  # Brax with healthy_reward=0
    assert np.all(r["b_healthy"] == 1.0)  # Brax's default pays 1 per step ...
    np.testing.assert_allclose(r["reward"][~unsafe], r["b_reward"][~unsafe] - 1.0, atol=1e-5)  # ... we don't
    np.testing.assert_array_equal(r["info"]["brax_reward_healthy"], 0.0)


@needs_brax
@pytest.mark.slow
def test_mcpo_train_on_brax_hopper_cli(tmp_path: Path, sub_env: dict[str, str]) -> None:
    """The issue's command line, with finite metrics (about 3 minutes here: it compiles Hopper's physics)."""
    out = tmp_path / "hopper"
    cmd = [sys.executable, "-m", "mcpo_jax.cli", "train", "--env", "brax/hopper", "--algo", "mcpo", "--seeds", "2",
           "--set", "num_envs=64", "--set", "num_steps=50", "--set", "num_iterations=2", "--out", str(out),
           "--quiet"]
    proc = subprocess.run(cmd, env=sub_env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    header = rows[0].split(",")
    values = [dict(zip(header, row.split(","), strict=True)) for row in rows[1:]]
    assert len(values) == 2 * 2  # 2 seeds x 2 iterations
    for row in values:
        for key in ("unsafe_prob", "value_loss", "kl", "episode_length"):
            if key in row:
                assert np.isfinite(float(row[key])), (key, row)
    spec = json.loads((out / "config.json").read_text())
    assert spec["env"] == "brax/hopper"
