"""gymnax environments as envs_jax envs (:func:`from_gymnax`), and envs_jax envs as gymnax ones (:func:`to_gymnax`).

``from_gymnax`` steps gymnax's ``step_env`` (gymnax >= 1.0: no auto-reset, and the time limit is not folded into
its ``terminated``) and does the auto-reset itself by selection, as ``envs_jax.core.Env.step`` does, so
``info["final_obs"]`` is the observation the episode really ended in. The time limit is gymnax's own
``is_truncated(next_state, env_params)`` (``state.time >= max_steps_in_episode`` for every built-in env); it is
``truncated`` only when the transition did not also terminate (a termination on the last step is a termination,
as in the built-in envs). What is unsafe is the user's to say, since gymnax has no such notion:

* ``unsafe_fn(state, action, next_state) -> bool``: the transition is unsafe, and the episode ends there
  (``terminated``), whatever gymnax says;
* ``terminal_is_unsafe=True``: every termination gymnax reports is unsafe (CartPole: the pole fell or the cart
  left the track). A time limit never is.

On an unsafe transition the reward is ``params.unsafe_reward`` (default 0.0, a traceable leaf that can be swept)
instead of gymnax's reward, as in the paper's envs. ``cost`` is ``cost_fn(state, action, next_state)`` when given
(any per-step cost) and else the unsafe flag as float32 (the paper's convention: J_C is P(unsafe)). ``goal`` is
False, since gymnax does not say why an episode terminated, unless ``terminal_is_goal=True`` (every termination
that is not unsafe is a goal: MountainCar reaching the flag, Acrobot swinging up).

Spaces: a gymnax ``Box`` becomes an ``envs_jax.core.Box`` of the flattened shape (observations are flattened and
cast to float32); bounds at float32's largest magnitude, which gymnax uses for "unbounded" (CartPole's
velocities), become infinite, so that the trainer normalises those dimensions by running statistics instead of an
affine map of a 1e38-wide box. A gymnax ``Discrete(n)`` action space becomes ``envs_jax.core.Discrete(n)``. Box
actions are clipped to the action box before gymnax sees them (the policies sample unclipped actions).

``to_gymnax(env)`` goes the other way: any envs_jax env (anything meeting ``envs_jax.contract``) as a gymnax-style
environment for gymnax-style code (PureJaxRL loops, gymnax's wrappers), with ``cost``, ``unsafe`` and ``goal`` in
``info``. Needs gymnax only for gymnax's space classes (without it the envs_jax spaces, which have the same
``sample``/``contains``/``shape``/``n`` members, are returned).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import Box, Discrete, Env, did_you_mean, finite_array

Array = jax.Array
EXTRA_HINT = 'pip install "mcpo-jax[gymnax]"'
#: Defaults the registry names ``gymnax/<id>`` give ``from_gymnax`` (see :func:`make_gymnax`).
PENDULUM_UNSAFE_SPEED = 6.0


def _gymnax() -> Any:
    try:
        import gymnax
    except ImportError as err:
        raise ImportError(f"the gymnax adapter needs gymnax, which is not installed: {EXTRA_HINT}") from err
    return gymnax


@struct.dataclass
class GymnaxParams:
    """``env_params``: the gymnax env's params (a pytree); ``unsafe_reward``: the reward of an unsafe transition."""

    env_params: Any
    unsafe_reward: Array | float = 0.0


def _strong(tree: Any) -> Any:
    """Every leaf a strongly typed array (gymnax's resets hold Python ints such as ``time=0``), so that scan
    carries keep one dtype."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), tree)


def _bound(value: Any, shape: tuple[int, ...], sign: float) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, np.float64), shape).reshape(-1).copy()
    big = float(np.finfo(np.float32).max)
    arr[np.abs(arr) >= big] = sign * np.inf
    return arr.astype(np.float32)


class GymnaxEnv(Env):
    """A gymnax environment under the envs_jax contract (built by :func:`from_gymnax`)."""

    def __init__(self, env: Any, env_params: Any, *, unsafe_fn: Callable[..., Array] | None,
                 cost_fn: Callable[..., Array] | None, terminal_is_unsafe: bool, terminal_is_goal: bool,
                 name: str | None = None):
        self._env = env
        self._env_params = env_params
        self._unsafe_fn = unsafe_fn
        self._cost_fn = cost_fn
        self.terminal_is_unsafe = bool(terminal_is_unsafe)
        self.terminal_is_goal = bool(terminal_is_goal)
        self.max_steps = int(env_params.max_steps_in_episode)
        self._name = name or f"gymnax/{env.name}"
        obs_space = env.observation_space(env_params)
        self._obs_shape = tuple(int(d) for d in obs_space.shape)
        dim = int(np.prod(self._obs_shape, dtype=np.int64))
        self._obs_low = _bound(obs_space.low, self._obs_shape, -1.0)
        self._obs_high = _bound(obs_space.high, self._obs_shape, 1.0)
        self._obs_dim = dim
        act_space = env.action_space(env_params)
        if hasattr(act_space, "n"):
            self._act_n: int | None = int(act_space.n)
            self._act_shape: tuple[int, ...] = ()
        else:
            self._act_n = None
            self._act_shape = tuple(int(d) for d in act_space.shape)
            self._act_low = np.broadcast_to(np.asarray(act_space.low, np.float32), self._act_shape).copy()
            self._act_high = np.broadcast_to(np.asarray(act_space.high, np.float32), self._act_shape).copy()

    @property
    def name(self) -> str:
        """``gymnax/<id>``."""
        return self._name

    @property
    def unwrapped(self) -> Any:
        """The gymnax environment."""
        return self._env

    @property
    def default_params(self) -> GymnaxParams:
        """The gymnax params given to :func:`from_gymnax` and ``unsafe_reward`` 0.0."""
        return GymnaxParams(env_params=self._env_params, unsafe_reward=jnp.zeros((), jnp.float32))

    def observation_space(self, params: GymnaxParams) -> Box:
        """gymnax's observation box, flattened; float32-max bounds become infinite (module docstring)."""
        return Box(low=jnp.asarray(self._obs_low), high=jnp.asarray(self._obs_high), shape=(self._obs_dim,))

    def action_space(self, params: GymnaxParams) -> Box | Discrete:
        """``Discrete(n)`` for gymnax's ``Discrete(n)``, else gymnax's action box (its shape kept)."""
        if self._act_n is not None:
            return Discrete(self._act_n)
        return Box(low=jnp.asarray(self._act_low), high=jnp.asarray(self._act_high), shape=self._act_shape)

    def _obs(self, obs: Any) -> Array:
        return jnp.asarray(obs, jnp.float32).reshape(self._obs_dim)

    def reset_env(self, key: Array, params: GymnaxParams) -> tuple[Array, Any]:
        """gymnax's ``reset_env``; the state is gymnax's, its leaves strongly typed."""
        obs, state = self._env.reset_env(key, params.env_params)
        return self._obs(obs), _strong(state)

    def _flag(self, what: str, value: Any) -> Array:
        value = jnp.asarray(value)
        if value.shape != ():
            raise ValueError(f"{what} must return a bool scalar per transition, got shape {value.shape}")
        return value.astype(jnp.bool_)

    def step_env(self, key: Array, state: Any, action: Array, params: GymnaxParams):
        """One gymnax ``step_env`` (no auto-reset) with the unsafe marking, reward and cost of the module
        docstring: ``obs, state, reward, cost, done, info``."""
        if self._act_n is None:
            action = jnp.clip(jnp.asarray(action, jnp.float32).reshape(self._act_shape), self._act_low,
                              self._act_high)
        else:
            action = jnp.asarray(action, jnp.int32).reshape(())
        obs, next_state, reward, term, _ = self._env.step_env(key, state, action, params.env_params)
        next_state = _strong(next_state)
        term = self._flag("gymnax's step_env (terminated)", term)
        unsafe = jnp.zeros((), jnp.bool_)
        if self._unsafe_fn is not None:
            unsafe = self._flag("unsafe_fn", self._unsafe_fn(state, action, next_state))
        if self.terminal_is_unsafe:
            unsafe = unsafe | term
        terminated = term | unsafe
        goal = terminated & ~unsafe if self.terminal_is_goal else jnp.zeros((), jnp.bool_)
        truncated = self._flag("gymnax's is_truncated", self._env.is_truncated(next_state, params.env_params))
        truncated = truncated & ~terminated
        reward = jnp.asarray(reward, jnp.float32).reshape(())
        reward = jnp.where(unsafe, jnp.asarray(params.unsafe_reward, jnp.float32), reward)
        if self._cost_fn is not None:
            cost = jnp.asarray(self._cost_fn(state, action, next_state), jnp.float32)
            if cost.shape != ():
                raise ValueError(f"cost_fn must return a float scalar per transition, got shape {cost.shape}")
        else:
            cost = unsafe.astype(jnp.float32)
        done = terminated | truncated
        info = {"terminated": terminated, "truncated": truncated, "unsafe": unsafe, "goal": goal}
        return self._obs(obs), next_state, reward, cost, done, info


def _check_bool(field: str, value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{field} must be True or False, got {value!r}")
    return bool(value)


def _check_fn(field: str, value: Any) -> Callable[..., Array] | None:
    if value is not None and not callable(value):
        raise ValueError(f"{field} must be None or a function (state, action, next_state) -> scalar, got {value!r}")
    return value


def gymnax_ids() -> list[str]:
    """The ids of gymnax's registry (needs gymnax)."""
    return list(_gymnax().registered_envs)


def from_gymnax(env: Any, env_params: Any = None, *, unsafe_fn: Callable[..., Array] | None = None,
                cost_fn: Callable[..., Array] | None = None, terminal_is_unsafe: bool = False,
                terminal_is_goal: bool = False, name: str | None = None) -> tuple[GymnaxEnv, GymnaxParams]:
    """Wrap a gymnax environment (an instance, or a gymnax id such as ``"CartPole-v1"``) under the envs_jax
    contract: ``env, params = from_gymnax(...)``.

    gymnax's ``step_env`` is stepped and the auto-reset done here, so ``info["final_obs"]`` is gymnax's final
    observation. ``truncated`` is gymnax's time limit (``is_truncated``) unless the transition also terminated.
    A transition is ``unsafe`` (and ends the episode) when ``unsafe_fn`` says so or, with ``terminal_is_unsafe``,
    whenever gymnax terminates; it pays ``params.unsafe_reward`` (default 0.0) instead of gymnax's reward.
    ``cost`` is ``cost_fn``'s value, else the unsafe flag. ``goal`` is False unless ``terminal_is_goal`` (then
    every safe termination is a goal). gymnax's float32-max bounds become infinite; Box actions are clipped.

    ``env_params`` defaults to the env's ``default_params``; its ``max_steps_in_episode`` is the wrapper's static
    ``max_steps``. ``unsafe_fn`` and ``cost_fn`` are called as ``f(state, action, next_state)`` on gymnax states
    (the action clipped to the action box, or an int32 for a discrete one) and must return scalars. Bad options
    raise ``ValueError`` naming them, and the result is checked against ``envs_jax.contract.check_env`` (by
    tracing, nothing compiles) before it is returned.
    """
    if isinstance(env, str):
        ids = gymnax_ids()
        if env not in ids:
            extra = did_you_mean(env, ids)
            raise ValueError(f"unknown gymnax id {env!r}{extra}; gymnax's ids: {', '.join(ids)}")
        env, default = _gymnax().make(env)
        env_params = default if env_params is None else env_params
    missing = [m for m in ("reset_env", "step_env", "is_truncated", "observation_space", "action_space")
               if not callable(getattr(env, m, None))]
    if missing:
        raise ValueError(f"from_gymnax needs a gymnax (>= 1.0) Environment; {type(env).__name__} lacks "
                         f"{', '.join(missing)} ({EXTRA_HINT})")
    env_params = env.default_params if env_params is None else env_params
    if not hasattr(env_params, "max_steps_in_episode"):
        raise ValueError(f"env_params must be the gymnax env's params (with max_steps_in_episode), got "
                         f"{type(env_params).__name__}")
    max_steps = env_params.max_steps_in_episode
    if isinstance(max_steps, bool) or float(np.asarray(max_steps)) < 1 or float(np.asarray(max_steps)) % 1:
        raise ValueError(f"env_params.max_steps_in_episode must be an integer >= 1, got {max_steps!r}")
    obs_space, act_space = env.observation_space(env_params), env.action_space(env_params)
    if hasattr(obs_space, "n") or not hasattr(obs_space, "low"):
        raise ValueError(f"from_gymnax supports Box observation spaces only; {env.name} has {obs_space!r}")
    if not (hasattr(act_space, "n") or hasattr(act_space, "low")):
        raise ValueError(f"from_gymnax supports Box and Discrete action spaces only; {env.name} has {act_space!r}")
    if hasattr(act_space, "n") and int(act_space.n) < 2:
        raise ValueError(f"a Discrete action space needs n >= 2, {env.name} has {act_space!r}")
    wrapped = GymnaxEnv(env, env_params, unsafe_fn=_check_fn("unsafe_fn", unsafe_fn),
                        cost_fn=_check_fn("cost_fn", cost_fn),
                        terminal_is_unsafe=_check_bool("terminal_is_unsafe", terminal_is_unsafe),
                        terminal_is_goal=_check_bool("terminal_is_goal", terminal_is_goal), name=name)
    from envs_jax.contract import check_env

    check_env(wrapped)
    return wrapped, wrapped.default_params


# ----------------------------------------------------------------------------------------------
# Registry names gymnax/<id>


def pendulum_overspeed(limit: float = PENDULUM_UNSAFE_SPEED) -> Callable[[Any, Array, Any], Array]:
    """``unsafe_fn`` for gymnax's Pendulum-v1: the transition is unsafe when ``|theta_dot|`` after it exceeds
    ``limit`` rad/s (gymnax clips it at 8). Why this event: Pendulum has no termination, and "the pole below the
    horizontal" would make half of its uniformly random starts unsafe at once. A swing-up from rest at the bottom
    without torque needs sqrt(60) = 7.7 rad/s at the bottom; with the full torque of 2 along the half turn it
    needs about 4.7, so 6 rad/s leaves the swing-up feasible but makes the fast, passive swings unsafe."""
    limit = float(limit)
    return lambda state, action, next_state: jnp.abs(next_state.theta_dot) > limit


#: Per-id defaults of ``gymnax/<id>`` (module docstring of :func:`make_gymnax`).
_GYMNAX_DEFAULTS: dict[str, dict[str, Any]] = {
    "CartPole-v1": {"terminal_is_unsafe": True},
    "Acrobot-v1": {"terminal_is_goal": True},
    "MountainCar-v0": {"terminal_is_goal": True},
    "MountainCarContinuous-v0": {"terminal_is_goal": True},
}
_GYMNAX_OVERRIDES = ("unsafe_reward", "max_steps", "terminal_is_unsafe", "terminal_is_goal", "unsafe_speed")


def make_gymnax(gymnax_id: str, /, **overrides: Any) -> tuple[GymnaxEnv, GymnaxParams]:
    """``envs_jax.make("gymnax/<id>", **overrides)``: :func:`from_gymnax` with sensible per-id defaults.

    Defaults: CartPole-v1 ``terminal_is_unsafe=True`` (every termination is the pole falling or the cart leaving
    the track: the failure MCPO is for); Pendulum-v1 ``unsafe_fn=pendulum_overspeed(6.0)`` (it has no
    termination; see :func:`pendulum_overspeed`); Acrobot-v1 and the MountainCars ``terminal_is_goal=True``
    (their termination is success; nothing is unsafe); any other id: nothing unsafe, no goal. ``unsafe_reward``
    is 0.0 unless overridden.

    Overrides: ``unsafe_reward`` (a finite number), ``max_steps`` (an int >= 1: gymnax's
    ``max_steps_in_episode``), ``terminal_is_unsafe``, ``terminal_is_goal`` (bools) and, for Pendulum-v1,
    ``unsafe_speed`` (the overspeed limit, > 0). Anything else raises ``ValueError`` naming it.
    """
    ids = gymnax_ids()
    if gymnax_id not in ids:
        extra = did_you_mean(gymnax_id, ids, "'gymnax/{}'")
        raise ValueError(f"unknown gymnax id {gymnax_id!r}{extra}; gymnax's ids: {', '.join(ids)}")
    allowed = [k for k in _GYMNAX_OVERRIDES if k != "unsafe_speed" or gymnax_id == "Pendulum-v1"]
    for key in overrides:
        if key not in allowed:
            extra = did_you_mean(key, allowed)
            raise ValueError(f"unknown gymnax/{gymnax_id} override {key!r}{extra}; allowed: {', '.join(allowed)}")
    opts = dict(_GYMNAX_DEFAULTS.get(gymnax_id, {}))
    for key in ("terminal_is_unsafe", "terminal_is_goal"):
        if key in overrides:
            opts[key] = _check_bool(key, overrides[key])
    unsafe_reward = finite_array("unsafe_reward", overrides.get("unsafe_reward", 0.0))
    if unsafe_reward.shape != ():
        raise ValueError(f"unsafe_reward must be a scalar, got shape {unsafe_reward.shape}")
    env, default = _gymnax().make(gymnax_id)
    if "max_steps" in overrides:
        max_steps = overrides["max_steps"]
        if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        default = default.replace(max_steps_in_episode=int(max_steps))
    if gymnax_id == "Pendulum-v1":
        speed = finite_array("unsafe_speed", overrides.get("unsafe_speed", PENDULUM_UNSAFE_SPEED))
        if speed.shape != () or float(speed) <= 0:
            raise ValueError(f"unsafe_speed must be a number > 0, got {overrides.get('unsafe_speed')!r}")
        opts["unsafe_fn"] = pendulum_overspeed(float(speed))
    wrapped, params = from_gymnax(env, default, name=f"gymnax/{gymnax_id}", **opts)
    return wrapped, params.replace(unsafe_reward=jnp.asarray(unsafe_reward, jnp.float32))


# ----------------------------------------------------------------------------------------------
# to_gymnax


def _gymnax_space(space: Box | Discrete) -> Any:
    try:
        from gymnax.environments import spaces
    except ImportError:
        return space
    if isinstance(space, Discrete):
        return spaces.Discrete(space.n)
    return spaces.Box(space.low, space.high, space.shape, jnp.float32)


class GymnaxView:
    """An envs_jax env seen as a gymnax environment (built by :func:`to_gymnax`).

    ``reset(key, params) -> (obs, state)``; ``step(key, state, action, params)`` auto-resets and returns
    ``(obs, state, reward, done, info)`` (gymnax 0.x's five values; ``done = terminated | truncated``), or with
    ``split_done=True`` gymnax 1.x's ``(obs, state, reward, terminated, truncated, info)``. ``info`` holds
    ``cost``, ``unsafe``, ``goal``, ``terminated``, ``truncated``, ``final_observation`` (gymnax's name) and every
    key of the env's own info. ``step_env``/``reset_env`` are the transition without auto-reset, for code that
    builds on gymnax's ``Environment`` internals. ``params`` default to the env's ``default_params``.
    """

    def __init__(self, env: Any, *, split_done: bool = False):
        self._env = env
        self.split_done = bool(split_done)

    @property
    def name(self) -> str:
        """The env's name."""
        return str(getattr(self._env, "name", type(self._env).__name__))

    @property
    def unwrapped(self) -> Any:
        """The envs_jax env."""
        return self._env

    @property
    def default_params(self) -> Any:
        """The env's default params."""
        return self._env.default_params

    @property
    def max_steps(self) -> int:
        """The env's episode length limit."""
        return self._env.max_steps

    @property
    def num_actions(self) -> int:
        """Number of discrete actions, or the action dimension (gymnax's meaning)."""
        space = self._env.action_space(self._env.default_params)
        return space.n if isinstance(space, Discrete) else int(np.prod(space.shape))

    def observation_space(self, params: Any = None) -> Any:
        """The observation space, as a gymnax space when gymnax is installed."""
        return _gymnax_space(self._env.observation_space(self.default_params if params is None else params))

    def action_space(self, params: Any = None) -> Any:
        """The action space, as a gymnax space when gymnax is installed."""
        return _gymnax_space(self._env.action_space(self.default_params if params is None else params))

    def reset(self, key: Array, params: Any = None) -> tuple[Array, Any]:
        """``obs, state``."""
        return self._env.reset(key, self.default_params if params is None else params)

    def reset_env(self, key: Array, params: Any) -> tuple[Array, Any]:
        """``reset`` (the envs_jax envs' reset does nothing more)."""
        return self.reset(key, params)

    def _info(self, reward_cost_info: tuple[Array, dict[str, Array]]) -> dict[str, Array]:
        cost, info = reward_cost_info
        out = dict(info, cost=cost)
        if "final_obs" in info:
            out["final_observation"] = info["final_obs"]
        return out

    def step(self, key: Array, state: Any, action: Array, params: Any = None) -> tuple:
        """One auto-resetting transition (class docstring)."""
        params = self.default_params if params is None else params
        obs, state, reward, cost, done, info = self._env.step(key, state, action, params)
        info = self._info((cost, info))
        if self.split_done:
            return obs, state, reward, info["terminated"], info["truncated"], info
        return obs, state, reward, done, info

    def step_env(self, key: Array, state: Any, action: Array, params: Any) -> tuple:
        """The transition without auto-reset: ``(obs, state, reward, terminated, info)`` (gymnax 1.x's
        ``step_env``; ``info["truncated"]`` holds the time limit). Needs an ``envs_jax.core.Env`` (with
        ``step_env``)."""
        if not callable(getattr(self._env, "step_env", None)):
            raise ValueError(f"step_env needs an env with step_env (an envs_jax.core.Env); {self.name} has none")
        obs, state, reward, cost, _, info = self._env.step_env(key, state, action, params)
        info = dict(info, cost=cost)
        return obs, state, reward, info["terminated"], info


def to_gymnax(env: Any, *, split_done: bool = False) -> GymnaxView:
    """``env`` (any object meeting ``envs_jax.contract``) as a gymnax-style environment; see :class:`GymnaxView`.
    The env is checked against the contract first (by tracing; ``ValueError`` names what is missing)."""
    from envs_jax.contract import check_env

    check_env(env)
    return GymnaxView(env, split_done=_check_bool("split_done", split_done))
