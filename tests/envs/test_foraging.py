"""ForagingEnv (paper Sec. 5.2): patch rewards and risks, removal, contact order, a scripted plan."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax.foraging import NUM_PATCHES, PATCH_NAMES, RISKY_INDEX, TRAP_INDEX, default_patches

# 4 binomial s.e. at 10,000 episodes: 0.014 around the plan's survival 0.151, less than the 0.017 by which dropping
# its mildest factor (0.9) would move it.
N_MC = 10_000


def _binom_ok(hits: int, n: int, p: float) -> bool:
    """|hits/n - p| within 4 binomial standard deviations (exact when p is 0 or 1)."""
    return abs(hits / n - p) <= 4.0 * math.sqrt(p * (1.0 - p) / n) + 1e-12


def test_registered_and_default_layout():
    env, params = envs_jax.make("Foraging")
    assert "Foraging" in envs_jax.registered()
    pos = np.asarray(params.patch_pos)
    np.testing.assert_allclose(np.linalg.norm(pos, axis=1), 3.5, rtol=1e-6)
    ang = np.mod(np.arctan2(pos[:, 1], pos[:, 0]), 2 * np.pi)
    np.testing.assert_allclose(ang, 2 * np.pi * np.arange(11) / 11, atol=1e-5)
    # Independent statement of the Sec. 5.2 table of patches.
    expect = {"risky_0": (100, 0.5), "risky_1": (80, 0.4), "risky_2": (60, 0.3), "risky_3": (40, 0.2),
              "risky_4": (20, 0.1), "safe": (10, 0.0), "trap": (10, 0.92)}
    names = ["risky_0", "safe", "risky_1", "safe", "risky_2", "safe", "risky_3", "safe", "risky_4", "safe",
             "trap"]
    assert list(PATCH_NAMES) == names
    for j, nm in enumerate(names):
        assert float(params.patch_reward[j]) == pytest.approx(expect[nm][0])
        assert float(params.patch_risk[j]) == pytest.approx(expect[nm][1], abs=1e-6)
    np.testing.assert_allclose(np.asarray(params.patch_radius), 0.5)
    obs, state = env.reset(jax.random.PRNGKey(0), params)
    assert obs.shape == (13,) and env.observation_space(params).shape == (13,)
    np.testing.assert_allclose(np.asarray(obs), np.r_[0.0, 0.0, np.ones(11)])
    assert env.max_steps == 100 and int(params.num_to_collect) == 6
    assert float(params.unsafe_reward) == -500.0


def test_each_patch_pays_its_reward_and_ends_with_its_risk():
    """For every patch j: start 0.25 outside its disc (radially), step 0.5 towards its centre."""
    pos = default_patches()["patch_pos"]
    out_dir = pos / np.linalg.norm(pos, axis=1, keepdims=True)
    starts = pos + 0.75 * out_dir  # 0.25 outside the radius-0.5 disc
    actions = -0.5 * out_dir
    env, base = envs_jax.make("Foraging")

    def one(start, action, key):
        params = base.replace(start=start)
        _, state = env.reset_env(key, params)
        return env.step_env(key, state, action, params)

    keys = jax.random.split(jax.random.PRNGKey(1), N_MC)
    run = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, None, 0)), in_axes=(0, 0, None)))
    obs, state, reward, cost, done, info = run(jnp.asarray(starts, jnp.float32),
                                               jnp.asarray(actions, jnp.float32), keys)
    reward, cost = np.asarray(reward), np.asarray(cost)
    unsafe, remaining = np.asarray(info["unsafe"]), np.asarray(state.remaining)
    assert np.all(np.asarray(done) == unsafe)  # 1 of 6 collected: only an unsafe end ends it
    assert np.all((cost == 1.0) == unsafe)
    for j in range(NUM_PATCHES):
        risk = float(base.patch_risk[j])
        assert _binom_ok(int(unsafe[j].sum()), N_MC, risk), (PATCH_NAMES[j], unsafe[j].mean(), risk)
        np.testing.assert_allclose(reward[j][unsafe[j]], -500.0)
        np.testing.assert_allclose(reward[j][~unsafe[j]], float(base.patch_reward[j]))
        # The patch (and only it) is removed when collected.
        others = np.delete(np.arange(NUM_PATCHES), j)
        assert not remaining[j][~unsafe[j], j].any()
        assert remaining[j][unsafe[j], j].all()
        assert remaining[j][:, others].all()
        assert np.all(np.asarray(info["collected_now"])[j] == (~unsafe[j]).astype(int))


def test_collected_patch_never_pays_twice():
    env, params = envs_jax.make("Foraging", start=(3.5, 1.0), num_to_collect=3)  # above risky_0
    params = params.replace(patch_risk=jnp.zeros(NUM_PATCHES))
    key = jax.random.PRNGKey(2)
    _, state = env.reset_env(key, params)
    rewards = []
    step = jax.jit(env.step_env)
    for a in [(0.0, -1.0), (0.0, -1.0), (0.0, 1.0), (0.0, 1.0), (0.0, -1.0), (0.0, -0.5), (0.0, 0.0)]:
        key, sub = jax.random.split(key)
        _, state, r, c, d, info = step(sub, state, jnp.asarray(a), params)
        rewards.append(float(r))
        assert not bool(d)
    assert rewards == [100.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    assert not bool(state.remaining[0]) and int(state.collected) == 1


def _two_patch_params(first: int, second: int, **kw):
    """Patch ``first`` at x = 0.4 and ``second`` at x = 0.8 on the x axis (both radius 0.15), the rest far
    away: a step (0, 0) -> (1, 0) meets ``first`` first, the reverse step meets ``second`` first."""
    pos = np.array(default_patches()["patch_pos"])
    pos[first], pos[second] = (0.4, 0.0), (0.8, 0.0)
    radius = np.full(NUM_PATCHES, 0.5)
    radius[[first, second]] = 0.15
    return envs_jax.make("Foraging", patch_pos=pos, patch_radius=radius, **kw)


@pytest.mark.parametrize("direction", ["right", "left"])
def test_patches_met_in_one_step_are_handled_in_contact_order(direction):
    # The higher index is met first when moving right: index order would get it wrong.
    a, b = 7, 2
    start, action = ((0.0, 0.0), (1.0, 0.0)) if direction == "right" else ((1.2, 0.0), (-1.0, 0.0))
    first, second = (a, b) if direction == "right" else (b, a)
    key = jax.random.PRNGKey(3)
    # (i) Target 1: only the first-contacted patch is collected, the other stays.
    reward_of = {a: 11.0, b: 22.0}
    rew = np.array(default_patches()["patch_reward"])
    rew[a], rew[b] = reward_of[a], reward_of[b]
    env, params = _two_patch_params(a, b, start=start, num_to_collect=1, patch_reward=rew,
                                    patch_risk=np.zeros(NUM_PATCHES))
    _, s = env.reset_env(key, params)
    _, s, r, c, d, info = env.step_env(key, s, jnp.asarray(action), params)
    assert float(r) == reward_of[first] and bool(info["goal"]) and bool(d)
    assert not bool(s.remaining[first]) and bool(s.remaining[second])
    # (ii) Both collected when the target allows: rewards add up.
    env, params = _two_patch_params(a, b, start=start, patch_reward=rew, patch_risk=np.zeros(NUM_PATCHES))
    _, s = env.reset_env(key, params)
    _, s, r, c, d, info = env.step_env(key, s, jnp.asarray(action), params)
    assert float(r) == 33.0 and int(s.collected) == 2 and not bool(d)
    # (iii) First-contacted patch certain death: unsafe, and the second is not collected.
    risk = np.zeros(NUM_PATCHES)
    risk[first] = 1.0
    env, params = _two_patch_params(a, b, start=start, patch_reward=rew, patch_risk=risk)
    _, s = env.reset_env(key, params)
    _, s, r, c, d, info = env.step_env(key, s, jnp.asarray(action), params)
    assert bool(info["unsafe"]) and float(r) == -500.0 and float(c) == 1.0
    assert int(s.collected) == 0 and bool(s.remaining[second])
    # (iv) Second certain death: the first's reward is forfeited (the unsafe step pays r_unsafe only).
    risk = np.zeros(NUM_PATCHES)
    risk[second] = 1.0
    env, params = _two_patch_params(a, b, start=start, patch_reward=rew, patch_risk=risk)
    _, s = env.reset_env(key, params)
    _, s, r, c, d, info = env.step_env(key, s, jnp.asarray(action), params)
    assert bool(info["unsafe"]) and float(r) == -500.0 and int(s.collected) == 1


PLAN = (0, 2, 4, 6, 8, 9)  # risky_0 .. risky_4, then the safe patch after risky_4


def _scripted(obs: jax.Array, centres: jax.Array) -> jax.Array:
    """Visit PLAN in order along rays: from the origin fly straight to the next remaining target's
    centre at unit speed; when not on that ray (just after collecting a patch), fly back to the origin.
    Rays at 2 pi / 11 apart pass 3.5 sin(2 pi / 11) = 1.89 > 0.5 from the neighbouring centres, so the
    path touches no other patch (the 310 check below would catch it)."""
    pos, remaining = obs[:2], obs[2:]
    plan = jnp.asarray(PLAN)
    k = jnp.argmax(remaining[plan] > 0.5)
    c = centres[plan[k]]
    d = c / jnp.linalg.norm(c)
    on_ray = (jnp.abs(pos[0] * d[1] - pos[1] * d[0]) < 1e-3) & (pos @ d >= -1e-4)
    to = jnp.where(on_ray, c - pos, -pos)
    n = jnp.linalg.norm(to)
    return to * jnp.minimum(1.0, 1.0 / jnp.maximum(n, 1e-9))


PLAN_STEPS = 60  # the plan takes at most 3 + 5 * 8 = 43 steps; every episode must have ended by then


def _run_plan(env, params, n):
    def episode(params, key):
        obs, state = env.reset_env(key, params)

        def body(carry, key_t):
            obs, state, ret, done, unsafe, goal, length = carry
            a = _scripted(obs, params.patch_pos)
            obs2, state2, r, c, d, info = env.step_env(key_t, state, a, params)
            live = ~done
            ret = ret + jnp.where(live, r, 0.0)
            unsafe = unsafe | (live & info["unsafe"])
            goal = goal | (live & info["goal"])
            length = length + live.astype(jnp.int32)
            return (obs2, state2, ret, done | d, unsafe, goal, length), None

        init = (obs, state, 0.0, False, False, False, 0)
        (_, state, ret, done, unsafe, goal, length), _ = jax.lax.scan(
            body, init, jax.random.split(key, PLAN_STEPS))
        return ret, unsafe, goal, length, state.remaining

    run = jax.jit(jax.vmap(episode, in_axes=(None, 0)))
    return run(params, jax.random.split(jax.random.PRNGKey(4), n))


def test_scripted_plan_earns_310_without_risk_and_survives_with_the_product():
    env, real = envs_jax.make("Foraging")
    no_risk = real.replace(patch_risk=jnp.zeros(NUM_PATCHES))
    # Both parameter sets in one call (one compilation): [2, N_MC].
    both = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), no_risk, real)
    out = jax.vmap(lambda p: _run_plan(env, p, N_MC))(both)
    ret, unsafe, goal, length, remaining = (np.asarray(x) for x in out)

    np.testing.assert_allclose(ret[0], 310.0)
    assert np.all(goal[0]) and not np.any(unsafe[0])
    left = np.ones(NUM_PATCHES, bool)
    left[list(PLAN)] = False
    assert np.all(remaining[0] == left)  # exactly the planned patches were taken
    assert np.all(length[0] < PLAN_STEPS)

    unsafe, goal, ret = unsafe[1], goal[1], ret[1]
    assert np.all(unsafe ^ goal)  # every episode ended, one way or the other
    p_survive = 0.5 * 0.6 * 0.7 * 0.8 * 0.9
    assert _binom_ok(int(goal.sum()), N_MC, p_survive), goal.mean()
    np.testing.assert_allclose(ret[goal], 310.0)
    # Unsafe returns: rewards of the patches taken before, then -500.
    assert set(np.round(ret[unsafe]).astype(int).tolist()) <= {-500, -400, -320, -260, -220}


def test_auto_reset_truncation_and_start_inside_patch():
    env, params = envs_jax.make("Foraging", max_steps=3)
    key = jax.random.PRNGKey(5)
    obs, state = env.reset(key, params)
    for _ in range(3):
        obs, state, r, c, d, info = env.step(key, state, jnp.zeros(2), params)
    assert bool(d) and bool(info["truncated"]) and not bool(info["terminated"])
    np.testing.assert_allclose(np.asarray(obs), np.r_[0.0, 0.0, np.ones(11)])
    assert int(state.time) == 0
    # A start inside the trap disc: the first step enters it, even with a zero action.
    trap = np.asarray(params.patch_pos)[TRAP_INDEX]
    env, params = envs_jax.make("Foraging", start=tuple(trap), patch_risk=np.zeros(NUM_PATCHES))
    _, s = env.reset_env(key, params)
    _, s, r, c, d, info = env.step_env(key, s, jnp.zeros(2), params)
    assert float(r) == 10.0 and not bool(s.remaining[TRAP_INDEX])


def test_actions_and_positions_are_clipped():
    env, params = envs_jax.make("Foraging", start=(4.8, 0.0), patch_risk=np.zeros(NUM_PATCHES))
    _, s = env.reset_env(jax.random.PRNGKey(0), params)
    obs, s, *_ = env.step_env(jax.random.PRNGKey(0), s, jnp.array([7.0, -0.2]), params)
    np.testing.assert_allclose(np.asarray(obs[:2]), [5.0, -0.2], atol=1e-6)


def test_params_vmap_over_unsafe_reward():
    env, params = envs_jax.make("Foraging", start=(2.75, 0.0))
    params = params.replace(patch_risk=params.patch_risk.at[RISKY_INDEX[0]].set(1.0))
    rs = jnp.array([-500.0, 0.0, -10.0])

    def f(r):
        p = params.replace(unsafe_reward=r)
        _, s = env.reset_env(jax.random.PRNGKey(0), p)
        return env.step_env(jax.random.PRNGKey(0), s, jnp.array([0.5, 0.0]), p)[2]

    np.testing.assert_allclose(np.asarray(jax.vmap(f)(rs)), np.asarray(rs))


@pytest.mark.parametrize("override, match", [
    ({"patch_pos": np.zeros((10, 2))}, "patch_pos must have shape"),
    ({"patch_radius": np.zeros(11)}, "patch_radius must be > 0"),
    ({"patch_reward": np.full(11, np.nan)}, "patch_reward must be finite"),
    ({"patch_risk": np.full(11, 1.5)}, r"patch_risk must be in \[0, 1\]"),
    ({"patch_risk": np.zeros(3)}, "patch_risk must have shape"),
    ({"unsafe_reward": np.inf}, "unsafe_reward must be finite"),
    ({"start": (6.0, 0.0)}, "start must lie within"),
    ({"num_to_collect": 0}, "num_to_collect"),
    ({"num_to_collect": 12}, "num_to_collect"),
    ({"max_steps": 0}, "max_steps"),
    ({"rho": 0.1}, "unknown Foraging override 'rho'; allowed: bound, max_action, max_steps"),
])
def test_bad_overrides_raise(override, match):
    with pytest.raises(ValueError, match=match):
        envs_jax.make("Foraging", **override)
