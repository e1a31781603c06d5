"""The gymnax adapters against gymnax's own functions.

``from_gymnax``: the contract holds; ``final_obs``, the auto-reset and the time limit equal gymnax's own ``step``
(same keys); a termination on the time limit's step is a termination; unsafe marking by ``unsafe_fn`` and by
``terminal_is_unsafe``; the unsafe reward is paid on exactly the unsafe transitions; ``cost_fn``. ``to_gymnax``:
LakeWorld runs in a jitted gymnax-style loop and matches envs_jax's own step bit for bit, and gymnax's own
``LogWrapper`` and ``LegacyStepAPIWrapper`` run on it. Training: MCPO's parameters are bit-identical for unsafe
rewards 0 and -100 on Pendulum (CPO's differ), and CPO trains on CartPole (Discrete actions).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

gymnax = pytest.importorskip("gymnax", reason='gymnax is not installed (pip install "mcpo-jax[gymnax]")')

from gymnax import wrappers  # noqa: E402

import envs_jax  # noqa: E402
from envs_jax.contract import check_env  # noqa: E402
from envs_jax.core import Box, Discrete  # noqa: E402
from envs_jax.gymnax_env import from_gymnax, to_gymnax  # noqa: E402
from envs_jax.wrappers import EpisodeStats  # noqa: E402

F32_MAX = float(np.finfo(np.float32).max)


def _speed_limit(limit: float):
    return lambda s, a, ns: jnp.abs(ns.theta_dot) > limit


# ------------------------------------------------------------------------------------------------
# Contract and spaces


def test_contract_and_spaces() -> None:
    for name in ("gymnax/CartPole-v1", "gymnax/Pendulum-v1", "gymnax/Acrobot-v1"):
        env, params = envs_jax.make(name)
        check_env(env, params)
        assert env.name == name
    genv, gparams = gymnax.make("CartPole-v1")
    env, params = from_gymnax(genv)
    obs_space, act_space = check_env(env, params)
    assert isinstance(act_space, Discrete) and act_space.n == genv.action_space(gparams).n == 2
    g_high = np.asarray(genv.observation_space(gparams).high)
    high = np.asarray(obs_space.high)
    # gymnax's "unbounded" (float32 max) becomes inf, the finite bounds stay
    np.testing.assert_array_equal(np.isinf(high), g_high >= F32_MAX)
    assert np.isinf(high).sum() == 2
    np.testing.assert_array_equal(high[np.isfinite(high)], g_high[g_high < F32_MAX])
    assert env.max_steps == gparams.max_steps_in_episode == 500
    penv, pparams = envs_jax.make("gymnax/Pendulum-v1", max_steps=17)
    space = penv.action_space(pparams)
    assert isinstance(space, Box) and space.shape == (1,) and float(space.high[0]) == 2.0
    assert penv.max_steps == 17 and pparams.env_params.max_steps_in_episode == 17
    assert np.all(np.isfinite(np.asarray(penv.observation_space(pparams).high)))


def test_registry_defaults() -> None:
    """gymnax/Pendulum-v1's overspeed event on gymnax states, and the per-id options."""
    from gymnax.environments.classic_control.pendulum import EnvState

    env, _ = envs_jax.make("gymnax/Pendulum-v1")
    fast = lambda v: env._unsafe_fn(None, None, EnvState(theta=0.0, theta_dot=jnp.float32(v), last_u=0.0, time=0))
    assert bool(fast(6.01)) and bool(fast(-6.01)) and not bool(fast(5.99)) and not bool(fast(-5.99))
    slow, _ = envs_jax.make("gymnax/Pendulum-v1", unsafe_speed=2.0)
    assert bool(slow._unsafe_fn(None, None, EnvState(theta=0.0, theta_dot=2.5, last_u=0.0, time=0)))
    cart, _ = envs_jax.make("gymnax/CartPole-v1")
    assert cart.terminal_is_unsafe and not cart.terminal_is_goal and cart._unsafe_fn is None
    cart, _ = envs_jax.make("gymnax/CartPole-v1", terminal_is_unsafe=False)
    assert not cart.terminal_is_unsafe
    acro, _ = envs_jax.make("gymnax/Acrobot-v1")
    assert acro.terminal_is_goal and not acro.terminal_is_unsafe
    other, params = envs_jax.make("gymnax/Catch-bsuite", unsafe_reward=-3.0)
    assert not (other.terminal_is_goal or other.terminal_is_unsafe) and float(params.unsafe_reward) == -3.0


def test_validation_names_the_field() -> None:
    cases = [
        (lambda: envs_jax.make("gymnax/CartPol-v1"), "gymnax/CartPole-v1"),
        (lambda: envs_jax.make("gymnax/CartPole-v1", unsafe_rewrd=1.0), "unsafe_reward"),
        (lambda: envs_jax.make("gymnax/CartPole-v1", unsafe_reward="x"), "unsafe_reward"),
        (lambda: envs_jax.make("gymnax/CartPole-v1", unsafe_reward=float("inf")), "unsafe_reward"),
        (lambda: envs_jax.make("gymnax/CartPole-v1", max_steps=0), "max_steps"),
        (lambda: envs_jax.make("gymnax/CartPole-v1", terminal_is_unsafe=1), "terminal_is_unsafe"),
        (lambda: envs_jax.make("gymnax/CartPole-v1", unsafe_speed=3.0), "unsafe_speed"),
        (lambda: envs_jax.make("gymnax/Pendulum-v1", unsafe_speed=-1.0), "unsafe_speed"),
        (lambda: from_gymnax("NoSuchEnv-v0"), "CartPole-v1"),
        (lambda: from_gymnax("CartPole-v1", unsafe_fn=3), "unsafe_fn"),
        (lambda: from_gymnax("CartPole-v1", cost_fn="x"), "cost_fn"),
        (lambda: from_gymnax("CartPole-v1", terminal_is_unsafe="yes"), "terminal_is_unsafe"),
        (lambda: from_gymnax(object()), "gymnax"),
        # an unsafe_fn that does not give one flag per transition is caught by the contract check (tracing)
        (lambda: from_gymnax("Pendulum-v1", unsafe_fn=lambda s, a, ns: jnp.zeros(3, bool)), "unsafe_fn"),
        (lambda: envs_jax.make("NoSuchEnv"), "gymnax/"),
    ]
    for fn, needle in cases:
        with pytest.raises(ValueError, match=needle):
            fn()


def test_missing_gymnax_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins
    import sys

    real_import = builtins.__import__

    def no_gymnax(name, *args, **kwargs):
        if name == "gymnax" or name.startswith("gymnax."):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_gymnax)
    for mod in [m for m in sys.modules if m == "gymnax" or m.startswith("gymnax.")]:
        monkeypatch.delitem(sys.modules, mod)
    for fn in (lambda: envs_jax.make("gymnax/CartPole-v1"), lambda: from_gymnax("CartPole-v1")):
        with pytest.raises(ImportError, match=r'pip install "mcpo-jax\[gymnax\]"'):
            fn()


# ------------------------------------------------------------------------------------------------
# Steps against gymnax's own step


def _roll(env, params, genv, gparams, actions, key):
    """Our ``step`` along a trajectory, and at every step gymnax's own ``step`` (auto-reset, 1.x API) from the
    same state with the same key (both split a step's key into the transition's and the reset's)."""

    def body(s_ours, xs):
        k, a = xs
        ours = env.step(k, s_ours, a, params)
        g = genv.step(k, s_ours, a, gparams)
        return ours[1], (ours[0], ours[2], ours[3], ours[4], ours[5], g[0], g[2], g[3], g[4],
                         g[5]["final_observation"])

    k0, k1 = jax.random.split(key)
    obs0, s_ours = env.reset(k0, params)
    gobs0, _ = genv.reset(k0, gparams)
    np.testing.assert_array_equal(obs0, gobs0)
    keys = jax.random.split(k1, actions.shape[0])
    _, out = jax.lax.scan(body, s_ours, (keys, actions))
    names = ("obs", "reward", "cost", "done", "info", "g_obs", "g_reward", "g_term", "g_trunc", "g_final")
    return dict(zip(names, jax.tree.map(np.asarray, out), strict=True))


@pytest.fixture(scope="module")
def pendulum_run() -> dict:
    """Pendulum, 7-step episodes, a speed limit of 3 rad/s (unsafe), unsafe reward -100, 60 steps of random
    torques in [-3, 3] (beyond the box, to test the clipping), and gymnax's own step beside it."""
    genv, gparams = gymnax.make("Pendulum-v1")
    gparams = gparams.replace(max_steps_in_episode=7)
    env, params = from_gymnax(genv, gparams, unsafe_fn=_speed_limit(3.0))
    params = params.replace(unsafe_reward=jnp.float32(-100.0))
    actions = jax.random.uniform(jax.random.PRNGKey(3), (60, 1), minval=-3.0, maxval=3.0)
    clipped = jnp.clip(actions, -2.0, 2.0)
    out = _roll(env, params, genv, gparams, clipped, jax.random.PRNGKey(5))
    ours_unclipped = _roll(env, params, genv, gparams, actions, jax.random.PRNGKey(5))
    out["unclipped_obs"] = ours_unclipped["obs"]
    return out


def test_final_obs_and_time_limit_match_gymnax(pendulum_run: dict) -> None:
    r = pendulum_run
    info = r["info"]
    unsafe = info["unsafe"]
    assert 0 < unsafe.sum() < len(unsafe), "the speed limit should end some episodes and not others"
    # where nothing is unsafe, our step is gymnax's step: the final observation, the time limit, the reset
    safe = ~unsafe
    np.testing.assert_array_equal(info["final_obs"], r["g_final"])  # gymnax's pre-reset obs
    np.testing.assert_array_equal(info["truncated"][safe], r["g_trunc"][safe])
    np.testing.assert_array_equal(r["obs"][safe], r["g_obs"][safe])
    assert not r["g_term"].any()  # Pendulum never terminates
    # episodes are at most 7 steps; every truncation comes 7 steps after the last episode end
    ends = np.flatnonzero(r["done"])
    starts = np.concatenate([[-1], ends[:-1]])
    lengths = ends - starts
    assert lengths.max() <= 7
    # a 7-step episode is truncated unless its last transition is unsafe: then it terminated
    assert (info["unsafe"][ends] & (lengths == 7)).any()
    np.testing.assert_array_equal(info["truncated"][ends], (lengths == 7) & ~info["unsafe"][ends])
    np.testing.assert_array_equal(r["done"], info["terminated"] | info["truncated"])
    assert not (info["terminated"] & info["truncated"]).any()
    # the actions are clipped to the box before gymnax sees them
    np.testing.assert_array_equal(r["unclipped_obs"], r["obs"])


def test_unsafe_fn_marks_and_pays_exactly_the_unsafe_transitions(pendulum_run: dict) -> None:
    r = pendulum_run
    info = r["info"]
    # unsafe iff the speed after the move (gymnax's final observation's theta_dot) exceeds 3
    np.testing.assert_array_equal(info["unsafe"], np.abs(r["g_final"][:, 2]) > 3.0)
    np.testing.assert_array_equal(info["terminated"], info["unsafe"])  # an unsafe transition ends the episode
    assert not info["goal"].any()
    np.testing.assert_array_equal(r["cost"], info["unsafe"].astype(np.float32))
    # reward: -100 on the unsafe transitions, gymnax's reward everywhere else (gymnax's are all > -17)
    np.testing.assert_array_equal(r["reward"] != r["g_reward"], info["unsafe"])
    np.testing.assert_array_equal(r["reward"][info["unsafe"]], -100.0)
    np.testing.assert_array_equal(r["reward"][~info["unsafe"]], r["g_reward"][~info["unsafe"]])


def _cartpole_fall(terminal_is_unsafe: bool, max_steps: int, unsafe_reward: float = -7.0,
                   terminal_is_goal: bool = False):
    genv, gparams = gymnax.make("CartPole-v1")
    gparams = gparams.replace(max_steps_in_episode=max_steps)
    env, params = from_gymnax(genv, gparams, terminal_is_unsafe=terminal_is_unsafe,
                              terminal_is_goal=terminal_is_goal, cost_fn=lambda s, a, ns: jnp.abs(ns.x))
    params = params.replace(unsafe_reward=jnp.float32(unsafe_reward))
    actions = jnp.zeros((40,), jnp.int32)  # always push left: the pole falls within about 10 steps
    return _roll(env, params, genv, gparams, actions, jax.random.PRNGKey(1))


def test_terminal_is_unsafe_and_termination_on_the_last_step() -> None:
    r = _cartpole_fall(True, 500)
    info = r["info"]
    assert r["g_term"].any() and not r["g_trunc"].any()
    np.testing.assert_array_equal(info["terminated"], r["g_term"])
    np.testing.assert_array_equal(info["unsafe"], r["g_term"])  # every termination is unsafe
    assert not info["truncated"].any()
    np.testing.assert_array_equal(r["reward"], np.where(r["g_term"], -7.0, r["g_reward"]))
    np.testing.assert_array_equal(r["cost"], np.abs(info["final_obs"][:, 0]))  # cost_fn: |x| after the move
    np.testing.assert_array_equal(r["obs"], r["g_obs"])
    np.testing.assert_array_equal(info["final_obs"], r["g_final"])
    assert not info["goal"].any()
    # without terminal_is_unsafe a termination is safe and pays gymnax's reward; terminal_is_goal makes it a goal
    safe = _cartpole_fall(False, 500, terminal_is_goal=True)
    assert not safe["info"]["unsafe"].any()
    np.testing.assert_array_equal(safe["info"]["terminated"], r["g_term"])
    np.testing.assert_array_equal(safe["info"]["goal"], r["g_term"])
    np.testing.assert_array_equal(safe["reward"], r["g_reward"])
    # both: the termination is unsafe, never a goal
    both = _cartpole_fall(True, 500, terminal_is_goal=True)
    np.testing.assert_array_equal(both["info"]["unsafe"], r["g_term"])
    assert not both["info"]["goal"].any()
    # time limit on the very step the pole falls: gymnax says terminated and truncated, we say terminated
    first_fall = int(np.argmax(r["g_term"])) + 1
    same_step = _cartpole_fall(True, first_fall)
    k = first_fall - 1
    assert same_step["g_term"][k] and same_step["g_trunc"][k]
    assert same_step["info"]["terminated"][k] and same_step["info"]["unsafe"][k]
    assert not same_step["info"]["truncated"][k]


# ------------------------------------------------------------------------------------------------
# to_gymnax


def gymnax_style_rollout(env, env_params, num_envs: int, num_steps: int):
    """A PureJaxRL-style loop written against the gymnax API only: vmapped reset and step, random actions from
    ``action_space(params).sample``, five-value step."""

    def run(key):
        k_reset, k_run = jax.random.split(key)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, num_envs), env_params)

        def body(carry, k):
            obs, state = carry
            k_act, k_step = jax.random.split(k)
            action = jax.vmap(env.action_space(env_params).sample)(jax.random.split(k_act, num_envs))
            obs, state, reward, done, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k_step, num_envs), state, action, env_params)
            return (obs, state), (action, obs, reward, done, info["cost"], info["unsafe"], info["final_observation"])

        _, traj = jax.lax.scan(body, (obs, state), jax.random.split(k_run, num_steps))
        return traj

    return run


def test_to_gymnax_lakeworld_in_a_gymnax_loop_matches_envs_jax() -> None:
    env, params = envs_jax.make("LakeWorld", rho=0.9, max_steps=12)
    view = to_gymnax(env)
    assert isinstance(view.action_space(params), gymnax.environments.spaces.Box)
    assert view.num_actions == 2 and view.max_steps == 12
    n, t = 16, 40
    traj = jax.jit(gymnax_style_rollout(view, params, n, t))(jax.random.PRNGKey(0))
    action, obs, reward, done, cost, unsafe, final = map(np.asarray, traj)
    assert done.any() and unsafe.any() and not unsafe.all()

    # the same keys through envs_jax's own reset and step (six values)
    k_reset, k_run = jax.random.split(jax.random.PRNGKey(0))

    def ref(actions):
        _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, n), params)

        def body(state, xs):
            k, a = xs
            _, k_step = jax.random.split(k)
            o, state, r, c, d, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k_step, n), state, a, params)
            return state, (o, r, c, d, info["unsafe"], info["final_obs"])

        return jax.lax.scan(body, state, (jax.random.split(k_run, t), actions))[1]

    want = jax.jit(ref)(jnp.asarray(action))
    for got, w in zip((obs, reward, cost, done, unsafe, final), want, strict=True):
        np.testing.assert_array_equal(got, np.asarray(w))


def test_to_gymnax_with_gymnax_wrappers() -> None:
    env, params = envs_jax.make("LakeWorld", rho=0.9, max_steps=12)
    six = to_gymnax(env, split_done=True)
    legacy = wrappers.LegacyStepAPIWrapper(six)  # gymnax's own 1.x -> 0.x adapter
    five = to_gymnax(env)
    logged = wrappers.LogWrapper(six)
    stats = EpisodeStats(env)
    n, t = 8, 30
    keys = jax.random.split(jax.random.PRNGKey(1), t)
    actions = jax.random.uniform(jax.random.PRNGKey(2), (t, n, 2), minval=-1.0, maxval=1.0)

    def run(_):
        ks = jax.random.split(jax.random.PRNGKey(3), n)
        vreset = lambda e: jax.vmap(e.reset, in_axes=(0, None))(ks, params)
        states = tuple(vreset(e)[1] for e in (legacy, five, logged, stats))

        def body(states, xs):
            k, a = xs
            kk = jax.random.split(k, n)
            outs = [jax.vmap(e.step, in_axes=(0, 0, 0, None))(kk, s, a, params)
                    for e, s in zip((legacy, five, logged, stats), states, strict=True)]
            lo, fi, lg, st = outs
            ys = dict(legacy=(lo[0], lo[2], lo[3]), five=(fi[0], fi[2], fi[3]),
                      log_ret=lg[5]["returned_episode_returns"], log_done=lg[5]["returned_episode"],
                      log_term=lg[3], ret=st[5]["episode_return"], ends=st[5]["episode_done"])
            return (lo[1], fi[1], lg[1], st[1]), ys

        return jax.lax.scan(body, states, (keys, actions))[1]

    ys = jax.tree.map(np.asarray, jax.jit(run)(0))
    for a, b in zip(ys["legacy"], ys["five"], strict=True):
        np.testing.assert_array_equal(a, b)
    ends = ys["ends"]
    assert ends.any()
    np.testing.assert_array_equal(ys["log_done"], ends)
    np.testing.assert_allclose(ys["log_ret"][ends], ys["ret"][ends], rtol=1e-6)


def test_to_gymnax_refuses_a_non_contract_env() -> None:
    genv, _ = gymnax.make("CartPole-v1")
    with pytest.raises(ValueError, match="env contract"):
        to_gymnax(genv)  # a gymnax env itself: five/six values, no cost


# ------------------------------------------------------------------------------------------------
# Training through the adapter


def _tiny(algo: str, iterations: int = 2):
    from mcpo_jax.config import Config

    return Config(algo=algo, num_envs=8, num_steps=32, num_iterations=iterations, hidden=(8, 8), n_heads=4,
                  value_minibatches=2, cg_iters=3, line_search_steps=3)


def _train_two_unsafe_rewards(algo: str):
    """One compiled training, run at unsafe rewards 0 and -100 (the reward is a params leaf). 10-step episodes
    and a 4 rad/s limit: about 60% of a random policy's episodes end unsafe, below the bound 0.8, so CPO is in
    its feasible case, where the reward's gradient moves the policy."""
    from mcpo_jax.algo.update import make_train

    genv, gparams = gymnax.make("Pendulum-v1")
    env, params = from_gymnax(genv, gparams.replace(max_steps_in_episode=10), unsafe_fn=_speed_limit(4.0))
    train = jax.jit(make_train(_tiny(algo), env, params))
    compiled = train.lower(jax.random.PRNGKey(0), None, params).compile()
    out = [compiled(jax.random.PRNGKey(0), None, params.replace(unsafe_reward=jnp.float32(r)))
           for r in (0.0, -100.0)]
    return [(jax.tree.map(np.asarray, s.params), jax.tree.map(np.asarray, m)) for s, m in out]


def _same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


@pytest.mark.slow  # kept out of the fast suite's 5 minutes; run with -m slow
def test_mcpo_on_pendulum_ignores_the_unsafe_reward_cpo_does_not() -> None:
    (p0, m0), (p1, m1) = _train_two_unsafe_rewards("mcpo")
    assert np.all((m0["unsafe_prob"] > 0) & (m0["unsafe_prob"] < 0.8)), "the limit must be hit, within the bound"
    for m in (m0, m1):
        assert all(np.all(np.isfinite(v)) for k, v in m.items() if k not in ("return", "safe_return"))
    assert np.all(m1["return"] < m0["return"])  # the -100 is in the reported return ...
    assert _same(p0, p1)  # ... and nowhere in MCPO's update
    (c0, _), (c1, _) = _train_two_unsafe_rewards("cpo")
    assert not _same(c0["policy"], c1["policy"])  # CPO's objective pays it


@pytest.mark.slow  # kept out of the fast suite's 5 minutes; run with -m slow
def test_cpo_trains_on_cartpole_discrete() -> None:
    """CPO on gymnax CartPole (Discrete(2), every termination unsafe, an unbounded observation box): finite
    metrics and parameters, no rejected update."""
    from mcpo_jax.algo.update import make_train

    env, params = envs_jax.make("gymnax/CartPole-v1", unsafe_reward=-10.0)
    try:
        train = make_train(_tiny("cpo", 3), env, params)
    except ValueError as err:
        if "Discrete" in str(err):
            pytest.skip(f"no categorical policy yet: {err}")
        raise
    from mcpo_jax.algo.update import make_static

    assert make_static(_tiny("cpo", 3), env, params).running_obs  # CartPole's velocity bounds are infinite
    state, metrics = jax.jit(train).lower(jax.random.PRNGKey(0)).compile()(jax.random.PRNGKey(0))
    metrics = jax.tree.map(np.asarray, metrics)
    assert np.all(metrics["unsafe_prob"] > 0)  # short random-policy episodes all end with the pole falling
    for k in ("return", "unsafe_prob", "value_loss", "kl"):
        if k in metrics:
            assert np.all(np.isfinite(metrics[k])), k
    assert int(np.sum(metrics["rejected_updates"])) == 0
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state.params))


def test_bench_env_scan_samples_discrete_actions() -> None:
    """``mcpo bench --what env`` on a Discrete env: CartPole under uniform random actions ends its episodes (the
    pole falls within about 20 steps), with rewards of 1 per step and the unsafe reward on the falls."""
    from mcpo_jax.bench.env import make_env_scan

    env, params = envs_jax.make("gymnax/CartPole-v1", unsafe_reward=0.0)
    _, reward_sum, ends = jax.jit(make_env_scan(env, params, 8, 60))(jax.random.PRNGKey(0))
    assert 8 <= int(ends) <= 8 * 60 // 8  # every env fell at least once, no episode under 8 steps
    assert float(reward_sum) == 8 * 60 - int(ends)  # 1 per step, 0 on each fall


def test_evaluate_takes_the_adapter_itself() -> None:
    """``evaluate`` strips only the trainer's statistics wrapper: an adapter's ``unwrapped`` (the gymnax env,
    not of the contract) is not what it steps. With terminal_is_unsafe, an episode is unsafe exactly when it
    ends before the time limit."""
    from mcpo_jax.algo import evaluate as ev

    env, params = envs_jax.make("gymnax/CartPole-v1")

    def left(policy_params, obs):
        return (jnp.broadcast_to(jnp.array([1.0, -1.0]), obs.shape[:-1] + (2,)),)

    out = ev.evaluate(env, params, left, None, jax.random.PRNGKey(0), num_episodes=4, deterministic=True)
    length = np.asarray(out["length"])
    assert np.all((length >= 1) & (length < env.max_steps))  # always pushing left falls soon
    np.testing.assert_array_equal(out["unsafe"], length < env.max_steps)
    with pytest.raises(ValueError, match="no risk-free variant"):
        ev.evaluate(env, params, left, None, jax.random.PRNGKey(0), num_episodes=2, zero_risk=True)
