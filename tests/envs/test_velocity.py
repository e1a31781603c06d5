"""Safety-Gymnasium's velocity tasks on Brax (``brax/<name>-velocity``) and ``from_brax``'s ``cost_fn``.

Fast: the adapter's cost and fall logic on a stand-in Brax env (no physics to compile): ``cost_fn`` against a
Python loop over scripted steps, falls unsafe (the default) or a plain termination (the velocity tasks); the
velocity cost on hand-made Brax states; validation. Slow (``-m slow``, each Brax env compiles for a minute or
more here): every velocity task stepped with scripted actions, its cost against the velocity computed by hand
from the torso's positions in Brax's states, falls not unsafe, the env's healthy reward kept.
"""

from __future__ import annotations

import importlib.util
from types import SimpleNamespace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax.velocity import TASKS

needs_brax = pytest.mark.skipif(importlib.util.find_spec("brax") is None,
                                reason='brax is not installed (pip install "mcpo-jax[brax]")')


class FakeState(NamedTuple):  # the parts of Brax's State the adapter reads, and the stand-in's position
    obs: jax.Array
    done: jax.Array
    reward: jax.Array
    pos: jax.Array
    metrics: dict


class StandIn:
    """A Brax-like env: x moves by the action's first entry; it "falls" (done) once |x| >= 2."""

    observation_size, action_size, dt = 2, 2, 0.1
    sys = None

    def reset(self, key):
        return FakeState(obs=jnp.zeros(2), done=jnp.zeros(()), reward=jnp.zeros(()), pos=jnp.zeros(()),
                         metrics={"x_velocity": jnp.zeros(()), "y_velocity": jnp.zeros(())})

    def step(self, state, action):
        pos = state.pos + action[0]
        return FakeState(obs=jnp.stack([pos, action[1]]), done=(jnp.abs(pos) >= 2.0).astype(jnp.float32),
                         reward=1.0 + action[0], pos=pos,
                         metrics={"x_velocity": action[0] / self.dt, "y_velocity": action[1] / self.dt})


def _adapter(**kwargs):
    from envs_jax.brax_env import BraxEnv

    return BraxEnv(StandIn(), name="brax/standin", max_steps=50, backend="spring", healthy_reward=0.0, **kwargs)


@needs_brax
@pytest.mark.parametrize("falls_unsafe", [True, False])
def test_cost_fn_and_falls_against_a_loop(falls_unsafe: bool) -> None:
    env = _adapter(cost_fn=lambda s, a, ns: jnp.sum(a ** 2) + ns.pos, falls_unsafe=falls_unsafe)
    params = env.default_params.replace(unsafe_reward=jnp.float32(-7.0))
    _, state = env.reset_env(jax.random.PRNGKey(0), params)
    step = jax.jit(lambda s, a: env.step_env(jax.random.PRNGKey(0), s, a, params))
    actions = [np.array([0.8, -0.5]), np.array([0.9, 2.0]), np.array([1.5, 0.0])]  # the third step falls (x = 3.2)
    pos = 0.0
    for t, a in enumerate(actions):
        _, state, reward, cost, done, info = step(state, jnp.asarray(a, jnp.float32))
        clipped = np.clip(a, -1.0, 1.0)
        pos += clipped[0]
        fell = abs(pos) >= 2.0
        assert float(cost) == pytest.approx(float(np.sum(clipped ** 2) + pos), rel=1e-6), t
        assert bool(done) == fell and bool(info["terminated"]) == fell
        assert bool(info["unsafe"]) == (fell and falls_unsafe)
        expected = -7.0 if fell and falls_unsafe else 1.0 + clipped[0]
        assert float(reward) == pytest.approx(expected, rel=1e-6), t
    assert fell  # the loop reached a fall, so the unsafe and reward checks saw both cases


@needs_brax
def test_without_cost_fn_the_cost_is_the_unsafe_flag() -> None:
    env = _adapter()
    _, state = env.reset_env(jax.random.PRNGKey(0), env.default_params)
    costs = []
    for a in ([1.0, 0.0], [1.0, 0.0]):
        _, state, _, cost, _, info = env.step_env(jax.random.PRNGKey(0), state, jnp.asarray(a), env.default_params)
        costs.append((float(cost), bool(info["unsafe"])))
    assert costs == [(0.0, False), (1.0, True)]


@needs_brax
def test_velocity_cost_is_speed_over_the_threshold() -> None:
    from envs_jax.velocity import velocity_cost

    for vx, vy in [(0.5, 0.0), (0.9, 0.0), (-2.0, 0.0), (0.3, 0.5), (0.6, -0.8)]:
        nxt = SimpleNamespace(metrics={"x_velocity": jnp.float32(vx), "y_velocity": jnp.float32(vy)})
        assert float(velocity_cost(0.74, False)(None, None, nxt)) == float(vx > 0.74)
        assert float(velocity_cost(0.74, True)(None, None, nxt)) == float(np.hypot(vx, vy) > 0.74)


@needs_brax
def test_velocity_tasks_validate_their_input() -> None:
    with pytest.raises(ValueError, match=r"unknown velocity task 'brax/hoper-velocity' \(did you mean "
                                         r"'brax/hopper-velocity'\?\)"):
        envs_jax.make("brax/hoper-velocity")
    with pytest.raises(ValueError, match="unknown brax/hopper-velocity override 'healthy_reward'"):
        envs_jax.make("brax/hopper-velocity", healthy_reward=0.0)
    with pytest.raises(ValueError, match="velocity_threshold must be a number > 0"):
        envs_jax.make("brax/hopper-velocity", velocity_threshold=-1.0)
    with pytest.raises(ValueError, match="cost_fn must be None or a callable"):
        envs_jax.from_brax("hopper", cost_fn=3)
    env, _ = envs_jax.make("brax/hopper-velocity")
    assert env.name == "brax/hopper-velocity" and env.velocity_threshold == 0.7402
    assert env.healthy_reward == 1.0 and not env.falls_unsafe and env.max_steps == 1000


def _scripted_steps(name: str, threshold: float | None, planar: bool, steps: int = 12) -> tuple[list, list]:
    """Scripted actions through ``brax/<name>-velocity``: (costs, speeds measured from the torso's positions)."""
    env, params = envs_jax.make(f"brax/{name}-velocity",
                                **({} if threshold is None else {"velocity_threshold": threshold}))
    _, state = env.reset_env(jax.random.PRNGKey(1), params)
    step = jax.jit(lambda s, a: env.step_env(jax.random.PRNGKey(0), s, a, params))
    dt, costs, speeds = float(env.unwrapped.dt), [], []
    shape = env.action_space(params).shape
    for t in range(steps):
        a = jnp.full(shape, 0.8 if t % 3 else -0.8) * jnp.cos(jnp.arange(shape[0]) + t)
        _, nxt, _, cost, _, info = step(state, a)
        before, after = (np.asarray(s.brax_state.pipeline_state.x.pos[0], np.float64) for s in (state, nxt))
        v = (after - before) / dt  # Safety-Gymnasium's velocity: the torso's displacement over the control step
        speeds.append(float(np.hypot(v[0], v[1]) if planar else v[0]))
        costs.append(float(cost))
        assert not bool(info["unsafe"])  # falls end the episode but are not unsafe
        state = nxt
    return costs, speeds


@needs_brax
@pytest.mark.slow
@pytest.mark.parametrize(("name", "planar"), [("hopper", False), ("walker2d", False), ("halfcheetah", False),
                                              ("ant", True)])
def test_each_velocity_task_costs_its_speed_over_the_threshold(name: str, planar: bool) -> None:
    # The task's own threshold, then one between the scripted steps' speeds, so that both costs occur.
    costs, speeds = _scripted_steps(name, None, planar)
    default = TASKS[name][0]
    assert costs == [float(v > default) for v in speeds], (costs, speeds)
    lo, hi = min(speeds), max(speeds)
    assert hi > 0, f"the scripted actions never move {name} forward: {speeds}"
    threshold = (lo + hi) / 2 if lo + hi > 0 else hi / 2
    costs, speeds_again = _scripted_steps(name, threshold, planar)
    assert speeds_again == speeds  # the threshold changes the cost only
    assert costs == [float(v > threshold) for v in speeds], (threshold, costs, speeds)
    assert 0.0 in costs and 1.0 in costs, (threshold, costs)
