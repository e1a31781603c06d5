"""EpisodeStats against a plain Python accumulation over a rollout with auto-resets."""

from __future__ import annotations

import copy
import pickle

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax.wrappers import EpisodeStats

NUM_ENVS = 16
NUM_STEPS = 160


def _rollout(env, params, key):
    """Scan ``env.step`` (vmapped, auto-resetting) under uniform random actions in [-1, 1]^2."""

    @jax.jit
    def run(key):
        k_reset, k_run = jax.random.split(key)
        _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, NUM_ENVS), params)

        def body(state, k):
            k_act, k_step = jax.random.split(k)
            action = jax.random.uniform(k_act, (NUM_ENVS, 2), minval=-1.0, maxval=1.0)
            obs, state, reward, cost, done, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k_step, NUM_ENVS), state, action, params
            )
            return state, dict(info, obs=obs, reward=reward, cost=cost, done=done)

        return jax.lax.scan(body, state, jax.random.split(k_run, NUM_STEPS))[1]

    return jax.tree_util.tree_map(np.asarray, run(key))


def test_episode_stats_match_python_accumulation() -> None:
    # A large goal disc, random starts and a short time limit make all three kinds of end common.
    env, params = envs_jax.make("LakeWorld", random_start=True, max_steps=12, goal_radius=2.0, rho=0.3,
                                unsafe_reward=-500.0)
    wrapped = EpisodeStats(env)
    key = jax.random.key(4)
    tr = _rollout(wrapped, params, key)
    base = _rollout(env, params, key)

    # The wrapper is transparent: same observations, rewards, costs and ends as the bare env. (The floats to
    # eight rounding errors of their scale: the fast suite's legacy kernel emitters round the same sums differently in
    # the two programs' fusions; with XLA's default emitters they are the same bits, as test_bits.py checks
    # for whole trainings.)
    for k in ("obs", "reward", "cost", "done", "terminated", "truncated", "unsafe", "goal", "final_obs"):
        if np.issubdtype(tr[k].dtype, np.floating):
            scale = max(1.0, float(np.max(np.abs(base[k]))))
            np.testing.assert_allclose(tr[k], base[k], rtol=0, atol=8 * np.finfo(np.float32).eps * scale, err_msg=k)
        else:
            np.testing.assert_array_equal(tr[k], base[k], err_msg=k)

    ret = [0.0] * NUM_ENVS
    length = [0] * NUM_ENVS
    cost_sum = [0.0] * NUM_ENVS
    ends = {"unsafe": 0, "goal": 0, "truncated": 0}
    reward, cost, done, unsafe, goal = (tr[k].tolist() for k in ("reward", "cost", "done", "unsafe", "goal"))
    for t in range(NUM_STEPS):
        for i in range(NUM_ENVS):
            ret[i] += reward[t][i]
            length[i] += 1
            cost_sum[i] += cost[t][i]
            assert bool(tr["episode_done"][t, i]) == done[t][i]
            if not done[t][i]:
                continue
            assert tr["episode_return"][t, i] == pytest.approx(ret[i], rel=1e-5, abs=1e-3), (t, i)
            assert tr["episode_length"][t, i] == length[i], (t, i)
            assert tr["episode_cost"][t, i] == pytest.approx(cost_sum[i], rel=1e-6), (t, i)
            assert bool(tr["episode_unsafe"][t, i]) == unsafe[t][i]
            assert bool(tr["episode_goal"][t, i]) == goal[t][i]
            safe_ret = 0.0 if unsafe[t][i] else ret[i]
            assert tr["episode_safe_return"][t, i] == pytest.approx(safe_ret, rel=1e-5, abs=1e-3)
            ends["unsafe" if unsafe[t][i] else "goal" if goal[t][i] else "truncated"] += 1
            ret[i], length[i], cost_sum[i] = 0.0, 0, 0.0
    assert all(count >= 5 for count in ends.values()), ends
    assert np.all(tr["episode_length"] <= 12)


def test_episode_stats_delegates_to_the_env() -> None:
    env, params = envs_jax.make("LakeWorld")
    wrapped = EpisodeStats(env)
    assert wrapped.name == "LakeWorld" and wrapped.unwrapped is env and wrapped.max_steps == 100
    assert wrapped.action_space(params).shape == (2,)
    obs, state = wrapped.reset(jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(obs), [-4.5, 4.5])
    assert float(state.episode_return) == 0.0 and int(state.episode_length) == 0
    obs, state, reward, *_ = jax.jit(wrapped.step)(jax.random.key(1), state, jnp.array([1.0, -1.0]))
    assert float(state.episode_return) == pytest.approx(float(reward)) and int(state.episode_length) == 1


def test_episode_stats_survives_copy_and_pickle() -> None:
    """Forwarding unknown attributes must not recurse on an instance built without ``__init__``."""
    wrapped = EpisodeStats(envs_jax.make("CoastWorld", max_steps=7)[0])
    for clone in (copy.copy(wrapped), copy.deepcopy(wrapped), pickle.loads(pickle.dumps(wrapped))):
        assert isinstance(clone, EpisodeStats) and clone.max_steps == 7 and clone.name == "CoastWorld"
    with pytest.raises(AttributeError):
        _ = wrapped.no_such_attribute
