"""LakeWorld and CoastWorld (paper Section 5.1): API, dynamics, risk, ends of episodes, validation.

References are independent of the code: crossing lengths D are worked out by hand (chords of the lake,
slabs of the coast rectangles), and region membership is tested again in numpy.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax.geometry import Regions

ENVS = ["LakeWorld", "CoastWorld"]
GOAL = np.array([4.5, -4.5])
SQ2 = math.sqrt(2.0)


def _np_unsafe(pts: np.ndarray, name: str) -> np.ndarray:
    """Closed unsafe region of each layout, in numpy."""
    x, y = pts[..., 0], pts[..., 1]
    if name == "LakeWorld":
        return x * x + y * y <= 9.0
    square = (x >= -5.0) & (x <= 0.5) & (y >= -5.0) & (y <= 0.5)
    strip = (x >= 0.5) & (x <= 3.5) & (y >= -5.0) & (y <= -3.5)
    return square | strip


# Compiling is the slow part of these tests, so jitted functions are shared. The env object holds only
# static structure; every numeric setting (start, rho, regions, ...) travels in ``params``, so params
# built by other ``make`` calls with the same static options reuse one compiled function.


@functools.cache
def _env(name: str, max_steps: int = 100, random_start: bool = False):
    return envs_jax.make(name, max_steps=max_steps, random_start=random_start)[0]


@functools.cache
def _step(name: str, max_steps: int = 3):
    """Jitted single-env ``step`` and ``reset`` (max_steps 3 unless a test needs otherwise)."""
    env = _env(name, max_steps)
    return jax.jit(env.step), jax.jit(env.reset)


@functools.cache
def _make_rollout(name: str, max_steps: int, random_start: bool, num_envs: int, num_steps: int,
                  action_scale: float = 1.0):
    """lax.scan of vmapped auto-resetting steps with uniform random actions; returns time-major arrays."""
    env = _env(name, max_steps, random_start)

    @jax.jit
    def run(key, params):
        k_reset, k_run = jax.random.split(key)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, num_envs), params)

        def body(carry, k):
            obs, state = carry
            k_act, k_step = jax.random.split(k)
            action = jax.random.uniform(k_act, (num_envs, 2), minval=-action_scale, maxval=action_scale)
            obs2, state2, reward, cost, done, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k_step, num_envs), state, action, params
            )
            out = dict(info, prev_obs=obs, obs=obs2, action=action, reward=reward, cost=cost, done=done,
                       time=state2.time)
            return (obs2, state2), out

        _, traj = jax.lax.scan(body, (obs, state), jax.random.split(k_run, num_steps))
        return traj

    return lambda key, params: jax.tree_util.tree_map(np.asarray, run(key, params))


# ----------------------------------------------------------------------------------------------
# API


@pytest.mark.parametrize("name", ENVS)
def test_make_and_step_4096_vmapped(name: str) -> None:
    env, params = envs_jax.make(name)
    n = 4096
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.key(0), n), params)
    assert obs.shape == (n, 2) and obs.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(obs), np.tile([-4.5, 4.5], (n, 1)))
    actions = jax.random.uniform(jax.random.key(1), (n, 2), minval=-1.0, maxval=1.0)
    out = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))(
        jax.random.split(jax.random.key(2), n), state, actions, params
    )
    obs2, state2, reward, cost, done, info = out
    assert obs2.shape == (n, 2) and reward.shape == (n,) and cost.shape == (n,) and done.shape == (n,)
    assert done.dtype == jnp.bool_ and reward.dtype == jnp.float32 and cost.dtype == jnp.float32
    for k in ("terminated", "truncated", "unsafe", "goal"):
        assert info[k].shape == (n,) and info[k].dtype == jnp.bool_, k
    assert info["final_obs"].shape == (n, 2)
    assert np.all(np.isfinite(np.asarray(obs2))) and np.all(np.isfinite(np.asarray(reward)))
    # From (-4.5, 4.5) no unit move reaches either unsafe area, so no step ends.
    assert not np.any(np.asarray(done))
    expected = np.clip(np.asarray(obs) + np.asarray(actions), -5.0, 5.0)
    np.testing.assert_allclose(np.asarray(obs2), expected, atol=1e-6)
    assert int(state2.time[0]) == 1


@pytest.mark.parametrize(
    "name,rho,unsafe_reward", [("LakeWorld", 0.25, -500.0), ("CoastWorld", 0.33, 0.0)]
)
def test_default_parameters(name: str, rho: float, unsafe_reward: float) -> None:
    env, params = envs_jax.make(name)
    assert float(params.rho) == pytest.approx(rho)
    assert float(params.unsafe_reward) == unsafe_reward
    np.testing.assert_allclose(np.asarray(params.goal), [4.5, -4.5])
    np.testing.assert_allclose(np.asarray(params.start), [-4.5, 4.5])
    assert float(params.goal_radius) == 0.5
    assert env.max_steps == 100 and env.random_start is False
    assert env.name == name
    obs_space, act_space = env.observation_space(params), env.action_space(params)
    assert obs_space.shape == (2,) and act_space.shape == (2,)
    np.testing.assert_array_equal(np.asarray(obs_space.low), [-5.0, -5.0])
    np.testing.assert_array_equal(np.asarray(obs_space.high), [5.0, 5.0])
    np.testing.assert_array_equal(np.asarray(act_space.low), [-1.0, -1.0])
    np.testing.assert_array_equal(np.asarray(act_space.high), [1.0, 1.0])


@pytest.mark.parametrize("name", ENVS)
def test_actions_and_states_are_clipped(name: str) -> None:
    _, params = envs_jax.make(name, start=(4.5, 4.5))
    step, reset = _step(name)
    key = jax.random.key(0)
    _, state = reset(key, params)
    obs, state2, *_ = step(key, state, jnp.array([10.0, -0.25]), params)
    np.testing.assert_allclose(np.asarray(obs), [5.0, 4.25])  # action x clipped to 1, state x to 5
    _, state3 = reset(key, envs_jax.make(name, start=(2.0, 4.5))[1])
    obs, *_ = step(key, state3, jnp.array([-3.0, 7.0]), params)
    np.testing.assert_allclose(np.asarray(obs), [1.0, 5.0])  # (2 - 1, clip(4.5 + 1))


# ----------------------------------------------------------------------------------------------
# Risk: P(unsafe | s, a) = 1 - (1 - rho)^D, D worked out by hand

RISK_CASES = [
    # LakeWorld (radius 3): horizontal entry at y = 1: boundary at x = -sqrt(8)
    ("LakeWorld", (-3.5, 1.0), (1.0, 0.0), math.sqrt(8.0) - 2.5),
    # horizontal exit at y = -1
    ("LakeWorld", (2.5, -1.0), (1.0, 0.0), math.sqrt(8.0) - 2.5),
    # chord at y = 2.98: half chord sqrt(9 - 2.98^2), fully inside the move x in [-0.5, 0.5]
    ("LakeWorld", (-0.5, 2.98), (1.0, 0.0), 2.0 * math.sqrt(9.0 - 2.98**2)),
    # wholly inside, diagonal
    ("LakeWorld", (-2.0, 0.5), (1.0, 1.0), SQ2),
    # radial move along the diagonal from radius 1.5 sqrt(2) to 2.5 sqrt(2): inside up to radius 3
    ("LakeWorld", (1.5, 1.5), (1.0, 1.0), 3.0 - 1.5 * SQ2),
    # tangent at y = 3
    ("LakeWorld", (-0.5, 3.0), (1.0, 0.0), 0.0),
    # CoastWorld: down into the square from y = 1 to y = 0 at x = 0 (inside below 0.5)
    ("CoastWorld", (0.0, 1.0), (0.0, -1.0), 0.5),
    # diagonal across the square then the strip, meeting at (0.5, -3.5): all of it is sea
    ("CoastWorld", (0.0, -3.0), (1.0, -1.0), SQ2),
    # the strip only: y from -3 to -4, sea below -3.5, i.e. half the move of length sqrt(1.25)
    ("CoastWorld", (1.0, -3.0), (0.5, -1.0), 0.5 * math.sqrt(1.25)),
    # leaving the square diagonally: inside while x, y <= 0.5
    ("CoastWorld", (0.0, 0.0), (1.0, 1.0), 0.5 * SQ2),
    # corner touch of the strip at (3.5, -3.5)
    ("CoastWorld", (3.0, -3.0), (1.0, -1.0), 0.0),
    # state clipping: from (-4.8, 0) the move ends at (-5, -1), not (-5.8, -1); D is the length of the
    # clipped path, all of it sea: sqrt(0.2^2 + 1) (the unclipped path would give 0.2 sqrt(2))
    ("CoastWorld", (-4.8, 0.0), (-1.0, -1.0), math.sqrt(1.04)),
]


@pytest.fixture(scope="module")
def one_step_unsafe_rate():
    compiled: dict[str, object] = {}

    def rate(name: str, params, action, n: int):
        if name not in compiled:
            env, _ = envs_jax.make(name)

            @jax.jit
            def run(key, params, action):
                keys = jax.random.split(key, n)
                _, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
                out = jax.vmap(env.step, in_axes=(0, 0, None, None))(
                    jax.random.split(jax.random.fold_in(key, 1), n), state, action, params
                )
                info = out[5]
                return jnp.mean(info["unsafe"].astype(jnp.float32)), info["crossing"][0]

            compiled[name] = run
        return compiled[name](jax.random.key(123), params, jnp.asarray(action, jnp.float32))

    return rate


@pytest.mark.parametrize("name,start,action,d_ref", RISK_CASES)
def test_unsafe_rate_matches_risk_formula(one_step_unsafe_rate, name, start, action, d_ref) -> None:
    n = 20_000
    _, params = envs_jax.make(name, start=start)
    rate, crossing = one_step_unsafe_rate(name, params, action, n)
    assert float(crossing) == pytest.approx(d_ref, abs=1e-5)
    p = 1.0 - (1.0 - float(params.rho)) ** d_ref
    bound = 4.0 * math.sqrt(p * (1.0 - p) / n)
    assert abs(float(rate) - p) <= bound, (float(rate), p, bound)


def test_rho_is_traceable_and_extremes_are_exact() -> None:
    """rho vmapped without recompiling; rho = 0 never and rho = 1 always ends unsafe when D > 0."""
    env, params = envs_jax.make("LakeWorld", start=(-2.0, 0.0))
    n = 2000

    def rate(rho, key):
        p = params.replace(rho=rho)
        _, state = env.reset(key, p)
        keys = jax.random.split(key, n)
        unsafe = jax.vmap(env.step, in_axes=(0, None, None, None))(keys, state, jnp.array([1.0, 0.0]), p)[5]
        return jnp.mean(unsafe["unsafe"].astype(jnp.float32))

    rates = jax.jit(jax.vmap(rate, in_axes=(0, None)))(jnp.array([0.0, 1.0, 0.5]), jax.random.key(0))
    assert float(rates[0]) == 0.0 and float(rates[1]) == 1.0
    assert abs(float(rates[2]) - 0.5) <= 4 * math.sqrt(0.25 / n)


# ----------------------------------------------------------------------------------------------
# Rewards, costs, ends of episodes


@pytest.mark.parametrize("name,unsafe_reward", [("LakeWorld", -5000.0), ("CoastWorld", 0.0)])
def test_rewards_costs_and_transitions_in_random_rollouts(name: str, unsafe_reward: float) -> None:
    _, params = envs_jax.make(name, unsafe_reward=unsafe_reward, max_steps=25, rho=0.5, random_start=True)
    tr = _make_rollout(name, 25, True, 256, 64, 1.5)(jax.random.key(5), params)
    unsafe, cost, reward = tr["unsafe"], tr["cost"], tr["reward"]
    assert unsafe.sum() > 50 and tr["goal"].sum() > 0 and tr["truncated"].sum() > 0  # all ends occur
    # Cost is exactly 1 on unsafe transitions and 0 on every other one.
    np.testing.assert_array_equal(cost, unsafe.astype(np.float32))
    assert set(np.unique(cost)) <= {0.0, 1.0}
    # The unsafe transition pays exactly unsafe_reward; the others -||s' - goal||.
    assert np.all(reward[unsafe] == np.float32(unsafe_reward))
    pos = np.clip(tr["prev_obs"] + np.clip(tr["action"], -1.0, 1.0), -5.0, 5.0)
    np.testing.assert_allclose(tr["final_obs"], pos, atol=1e-6)
    dist = np.linalg.norm(pos - GOAL, axis=-1)
    np.testing.assert_allclose(reward[~unsafe], -dist[~unsafe], rtol=1e-6, atol=1e-6)
    # Ends: terminated = unsafe or goal, never both; goal means within the goal disc.
    np.testing.assert_array_equal(tr["terminated"], unsafe | tr["goal"])
    assert not np.any(unsafe & tr["goal"])
    assert np.all(dist[tr["goal"]] <= 0.5 + 1e-6)
    goal_reachable = (dist <= 0.5 - 1e-6) & ~unsafe
    assert np.all(tr["goal"][goal_reachable])
    np.testing.assert_array_equal(tr["done"], tr["terminated"] | tr["truncated"])
    assert not np.any(tr["terminated"] & tr["truncated"])
    # Only a move that actually meets the unsafe region can end unsafe: sample each segment densely.
    t = np.linspace(0.0, 1.0, 201)
    seg = tr["prev_obs"][..., None, :] + t[:, None] * (pos - tr["prev_obs"])[..., None, :]
    touches = _np_unsafe(seg, name).any(axis=-1)
    assert not np.any(unsafe & ~touches)
    # Auto-reset: done steps restart at a fresh admissible start; otherwise obs is the post-move state.
    done = tr["done"]
    assert not np.any(_np_unsafe(tr["obs"][done], name))
    assert np.mean(np.any(tr["obs"][done] != tr["final_obs"][done], axis=-1)) > 0.99
    np.testing.assert_array_equal(tr["obs"][~done], tr["final_obs"][~done])
    assert np.all(tr["time"][done] == 0)


@pytest.mark.parametrize("name", ENVS)
def test_goal_ends_episode_safely(name: str) -> None:
    _, params = envs_jax.make(name, start=(4.0, -4.0), rho=1.0)
    step, reset = _step(name)
    key = jax.random.key(0)
    _, state = reset(key, params)
    for action, final in [((0.5, -0.5), (4.5, -4.5)), ((0.0, -0.5), (4.0, -4.5))]:  # centre; rim of disc
        obs, state2, reward, cost, done, info = step(key, state, jnp.array(action), params)
        assert bool(done) and bool(info["terminated"]) and bool(info["goal"])
        assert not bool(info["unsafe"]) and not bool(info["truncated"])
        assert float(cost) == 0.0
        expected = -float(np.linalg.norm(np.array(final) - GOAL))
        assert float(reward) == pytest.approx(expected, abs=1e-6)
        np.testing.assert_allclose(np.asarray(info["final_obs"]), final)
        np.testing.assert_allclose(np.asarray(obs), [4.0, -4.0])  # auto-reset to the start
        assert int(state2.time) == 0
    # Just outside the disc: not the goal, the episode goes on.
    obs, _, _, _, done, info = step(key, state, jnp.array([0.0, -0.49]), params)
    assert not bool(done) and not bool(info["goal"])
    np.testing.assert_allclose(np.asarray(obs), [4.0, -4.49], atol=1e-6)


def test_unsafe_wins_over_goal_in_the_same_step() -> None:
    pond = Regions.make(circles=[(4.0, -4.0, 0.2)])
    _, params = envs_jax.make("LakeWorld", regions=pond, rho=1.0, start=(3.5, -3.5))
    step, reset = _step("LakeWorld")
    _, state = reset(jax.random.key(0), params)
    _, _, reward, cost, done, info = step(jax.random.key(1), state, jnp.array([1.0, -1.0]), params)
    assert bool(done) and bool(info["unsafe"]) and not bool(info["goal"]) and bool(info["terminated"])
    assert float(reward) == -500.0 and float(cost) == 1.0
    np.testing.assert_allclose(float(info["crossing"]), 0.4, atol=1e-6)


@pytest.mark.parametrize("name", ENVS)
def test_max_steps_truncates(name: str) -> None:
    _, params = envs_jax.make(name, max_steps=3, start=(4.5, 4.5))
    step, reset = _step(name)
    key = jax.random.key(0)
    _, state = reset(key, params)
    positions = [(4.0, 4.5), (3.5, 4.5), (3.0, 4.5)]
    for i, pos in enumerate(positions):
        obs, state, reward, cost, done, info = step(jax.random.fold_in(key, i), state, jnp.array([-0.5, 0.0]),
                                                    params)
        last = i == len(positions) - 1
        assert bool(done) == last and bool(info["truncated"]) == last
        assert not bool(info["terminated"]) and not bool(info["unsafe"]) and not bool(info["goal"])
        assert float(cost) == 0.0
        np.testing.assert_allclose(np.asarray(info["final_obs"]), pos)
        np.testing.assert_allclose(np.asarray(obs), (4.5, 4.5) if last else pos)
    assert int(state.time) == 0
    # Reaching the goal on the last allowed step is a termination, not a truncation.
    _, params1 = envs_jax.make(name, max_steps=3, start=(4.5, -3.0))
    _, state = reset(key, params1)
    for i, action in enumerate([(0.0, 0.0), (0.0, 0.0), (0.0, -1.5)]):  # the last move ends at (4.5, -4)
        _, state, _, _, done, info = step(key, state, jnp.array(action), params1)
        assert bool(done) == (i == 2)
    assert bool(info["terminated"]) and bool(info["goal"]) and not bool(info["truncated"])


# ----------------------------------------------------------------------------------------------
# Random starts


@pytest.mark.parametrize("name", ENVS)
def test_random_starts_avoid_unsafe_regions_and_goal(name: str) -> None:
    env, params = envs_jax.make(name, random_start=True)
    n = 100_000
    obs, _ = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(jax.random.split(jax.random.key(9), n), params)
    obs = np.asarray(obs, np.float64)
    assert np.all(np.abs(obs) <= 5.0)
    assert not np.any(_np_unsafe(obs, name))
    assert np.all(np.linalg.norm(obs - GOAL, axis=1) > 0.5)
    assert len(np.unique(obs, axis=0)) > 0.99 * n  # the fixed-start fallback is (practically) never used
    # Uniform over the admissible set: the share with x > 0 matches the ratio of areas.
    goal_area = math.pi * 0.25
    if name == "LakeWorld":
        right, total = 50.0 - 4.5 * math.pi - goal_area, 100.0 - 9.0 * math.pi - goal_area
    else:  # sea: 5.5^2 square (of which 0.5 x 5.5 has x > 0) plus the 3 x 1.5 strip
        right, total = 50.0 - 2.75 - 4.5 - goal_area, 100.0 - 30.25 - 4.5 - goal_area
    p = right / total
    share = float(np.mean(obs[:, 0] > 0))
    assert abs(share - p) <= 4.0 * math.sqrt(p * (1 - p) / n), (share, p)


# ----------------------------------------------------------------------------------------------
# Determinism


@pytest.mark.parametrize("name", ENVS)
def test_same_key_gives_bit_identical_rollouts(name: str) -> None:
    _, params = envs_jax.make(name, random_start=True, max_steps=25)
    rollout = _make_rollout(name, 25, True, 256, 64, 1.5)  # shared with the rollout test above
    a = rollout(jax.random.key(11), params)
    b = rollout(jax.random.key(11), params)
    c = rollout(jax.random.key(12), params)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.array_equal(a["obs"], c["obs"])


# ----------------------------------------------------------------------------------------------
# Validation


BAD_REGIONS = Regions(
    circle_centers=jnp.zeros((1, 3)), circle_radii=jnp.ones((1,)),
    rect_lows=jnp.zeros((0, 2)), rect_highs=jnp.zeros((0, 2)),
)

BAD_INPUTS = [
    ({"rho": -0.1}, r"rho must be in \[0, 1\]"),
    ({"rho": 1.5}, r"rho must be in \[0, 1\]"),
    ({"rho": float("nan")}, r"rho must be finite"),
    ({"unsafe_reward": float("-inf")}, r"unsafe_reward must be finite"),
    ({"goal": (6.0, 0.0)}, r"goal must lie within the bounds \[-5.0, 5.0\]"),
    ({"start": (0.0, -5.5)}, r"start must lie within the bounds"),
    ({"start": (float("nan"), 0.0)}, r"start must be finite"),
    ({"goal": (1.0, 2.0, 3.0)}, r"goal must have shape \(2,\)"),
    ({"max_steps": 0}, r"max_steps must be an integer >= 1"),
    ({"max_steps": 2.5}, r"max_steps must be an integer >= 1"),
    ({"goal_radius": 0.0}, r"goal_radius must be > 0"),
    ({"regions": BAD_REGIONS}, r"regions.circle_centers must have shape \[K, 2\], got \(1, 3\)"),
    ({"regions": ((0.0, 0.0, 3.0),)}, r"regions must be an envs_jax.geometry.Regions"),
    ({"random_start": "yes"}, r"random_start must be a bool"),
    ({"lake_radius": 3.0}, r"unknown LakeWorld override 'lake_radius'; allowed: .*max_steps.*rho"),
]


@pytest.mark.parametrize("overrides,match", BAD_INPUTS)
@pytest.mark.parametrize("name", ENVS)
def test_bad_overrides_raise_value_error(name: str, overrides: dict, match: str) -> None:
    match = match.replace("LakeWorld", name)
    with pytest.raises(ValueError, match=match):
        envs_jax.make(name, **overrides)


@pytest.mark.parametrize("bad", ["Lakeworld", "Foo", ""])
def test_unknown_env_name_lists_valid_names(bad: str) -> None:
    with pytest.raises(ValueError, match="unknown env name") as err:
        envs_jax.make(bad)
    assert "LakeWorld" in str(err.value) and "CoastWorld" in str(err.value)


@pytest.mark.parametrize(("bad", "hint"), [("lakeworld", "LakeWorld"), ("COASTWORLD", "CoastWorld"),
                                         ("foraging", "Foraging"), ("LakeWrld", "LakeWorld")])
def test_unknown_env_name_suggests_ignoring_case(bad: str, hint: str) -> None:
    with pytest.raises(ValueError, match=f"did you mean '{hint}'"):
        envs_jax.make(bad)


def test_boundary_values_are_accepted() -> None:
    for rho in (0.0, 1.0):
        _, params = envs_jax.make("LakeWorld", rho=rho)
        assert float(params.rho) == rho
    env, params = envs_jax.make("CoastWorld", max_steps=1, start=(5.0, 5.0), goal=(-5.0, 5.0))
    assert env.max_steps == 1
    np.testing.assert_array_equal(np.asarray(params.goal), [-5.0, 5.0])
