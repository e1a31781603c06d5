"""Brax environments as envs_jax envs: :func:`from_brax`, and the registry names ``brax/<name>``.

The body falling is the unsafe event. Brax's locomotion envs (hopper, walker2d, ant, humanoid) end an episode
when the body leaves its healthy range (``done`` of Brax's own ``step``, without Brax's wrappers); that
transition is ``unsafe`` and ``terminated``, costs 1, and pays ``params.unsafe_reward`` (default 0.0, a traceable
leaf) instead of Brax's reward. For the other Brax envs, whatever ends Brax's episode (the inverted pendulums'
pole falling) is the unsafe event, and envs that never end have none. ``goal`` is always False.

The episode length is truncation, implemented here (``max_steps``, default 1000, Brax's usual episode length),
not by Brax's ``EpisodeWrapper``. The auto-reset is a selection between the stepped state and a fresh
``reset`` (``envs_jax.core.Env.step``), so ``info["final_obs"]`` is the observation the episode ended in and
each episode starts from its own random state (Brax's ``AutoResetWrapper`` restarts every episode from the
first one's start).

``healthy_reward`` defaults to 0, so nothing is hand-tuned: the reward is Brax's task reward (forward velocity
minus the control cost, for hopper) and falling is handled by the constraint. It is passed to the env's
constructor; only the envs whose constructor takes it (ant, hopper, humanoid, walker2d) accept a nonzero value.
``info`` also carries Brax's per-step metrics as ``brax_<metric>`` (for hopper ``brax_reward_forward``,
``brax_x_velocity``, ...), so the forward progress can be reported apart from the reward.

The Brax env is static (held by the wrapper: Brax's ``reset(rng)``/``step(state, action)`` take no params).
Observations are Brax's (an unbounded box: the trainer normalises them by running statistics); actions are
clipped to the actuators' control range (``[-1, 1]`` for the locomotion envs).

Pipeline: ``backend="spring"`` by default, the fastest on a 2-core CPU. Measured on Hopper through this wrapper
(256 envs x 200 steps of uniform random actions, auto-reset included, other jobs sharing the cores; docs/envs.md):
spring 45,700, positional 17,400 and generalized 6,100 env steps/s; mjx about 1,200 (Brax alone). The
pipelines differ in physics: under random actions the generalized hopper falls about 4 times as often as the
spring and positional ones. Spring is Brax's cheapest contact model; generalized is the closest to MuJoCo's, so
pass ``backend="generalized"`` when results must carry over to MuJoCo's Hopper.
"""

from __future__ import annotations

import contextlib
import inspect
import io
import warnings
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import Box, Env, did_you_mean, finite_array

Array = jax.Array
EXTRA_HINT = 'pip install "mcpo-jax[brax]"'
BACKENDS = ("generalized", "positional", "spring", "mjx")
DEFAULT_BACKEND = "spring"
DEFAULT_MAX_STEPS = 1000
#: ``cost_fn(state, action, next_state) -> cost``: a per-step cost from Brax's states around a step.
CostFn = Callable[[Any, Array, Any], Array]


def _brax_envs() -> Any:
    """``brax.envs``, imported with the mujoco-warp import notice (printed to stdout) silenced."""
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from brax import envs
    except ImportError as err:
        raise ImportError(f"the Brax adapter needs brax, which is not installed: {EXTRA_HINT}") from err
    return envs


def _takes(cls: Any, kwarg: str) -> bool:
    try:
        return kwarg in inspect.signature(cls.__init__).parameters
    except (TypeError, ValueError):
        return False


@struct.dataclass
class BraxParams:
    """``unsafe_reward``: the reward of the transition on which the body falls."""

    unsafe_reward: Array | float = 0.0


@struct.dataclass
class BraxEnvState:
    """Brax's ``State`` and the step count of the running episode."""

    brax_state: Any
    time: Array


class BraxEnv(Env):
    """A Brax environment under the envs_jax contract (built by :func:`from_brax`)."""

    def __init__(self, brax_env: Any, *, name: str, max_steps: int, backend: str, healthy_reward: float,
                 cost_fn: CostFn | None = None, falls_unsafe: bool = True):
        self._brax = brax_env
        self._name = name
        self.max_steps = int(max_steps)
        self.backend = backend
        self.healthy_reward = float(healthy_reward)
        self.cost_fn = cost_fn
        self.falls_unsafe = bool(falls_unsafe)
        # Brax's ``observation_size`` runs ``reset`` eagerly, one small compilation per operation (8-10 s on a
        # CPU for a velocity task); its shape is all that is needed, so trace it abstractly instead.
        self._obs_dim = int(jax.eval_shape(brax_env.reset, jax.random.PRNGKey(0)).obs.shape[-1])
        self._act_dim = int(brax_env.action_size)
        ctrl = getattr(getattr(getattr(brax_env, "sys", None), "actuator", None), "ctrl_range", None)
        ctrl = np.asarray(ctrl, np.float32) if ctrl is not None else np.zeros((0, 2), np.float32)
        if ctrl.shape != (self._act_dim, 2) or not np.all(np.isfinite(ctrl)):
            ctrl = np.tile(np.asarray([[-1.0, 1.0]], np.float32), (self._act_dim, 1))
        self._act_low, self._act_high = ctrl[:, 0].copy(), ctrl[:, 1].copy()

    def static_options(self) -> dict[str, Any]:
        """The time limit, the pipeline, the healthy reward, whether a fall is unsafe and, for a velocity task, its
        speed threshold."""
        out = {"max_steps": self.max_steps, "backend": self.backend, "healthy_reward": self.healthy_reward,
               "falls_unsafe": self.falls_unsafe}
        if hasattr(self, "velocity_threshold"):  # set by envs_jax.velocity
            out["velocity_threshold"] = self.velocity_threshold
        return out

    @property
    def name(self) -> str:
        """``brax/<name>``."""
        return self._name

    @property
    def unwrapped(self) -> Any:
        """The Brax env."""
        return self._brax

    @property
    def default_params(self) -> BraxParams:
        """``unsafe_reward`` 0.0."""
        return BraxParams(unsafe_reward=jnp.zeros((), jnp.float32))

    def observation_space(self, params: BraxParams) -> Box:
        """Brax's observation vector: an unbounded box."""
        inf = jnp.full((self._obs_dim,), jnp.inf, jnp.float32)
        return Box(low=-inf, high=inf, shape=(self._obs_dim,))

    def action_space(self, params: BraxParams) -> Box:
        """The actuators' control range."""
        return Box(low=jnp.asarray(self._act_low), high=jnp.asarray(self._act_high), shape=(self._act_dim,))

    def reset_env(self, key: Array, params: BraxParams) -> tuple[Array, BraxEnvState]:
        """Brax's ``reset(key)``."""
        state = self._brax.reset(key)
        return state.obs.astype(jnp.float32), BraxEnvState(brax_state=state, time=jnp.zeros((), jnp.int32))

    def step_env(self, key: Array, state: BraxEnvState, action: Array, params: BraxParams):
        """Brax's ``step`` with the action clipped; a fall (Brax's ``done``) is unsafe, or with ``falls_unsafe``
        False a plain termination; the cost is ``cost_fn(state, action, next_state)`` when given, else the
        unsafe flag (module docstring)."""
        del key  # Brax's step is deterministic
        action = jnp.clip(jnp.asarray(action, jnp.float32), self._act_low, self._act_high)
        nxt = self._brax.step(state.brax_state, action)
        fell = jnp.asarray(nxt.done).reshape(()) > 0.5
        unsafe = fell & self.falls_unsafe
        time = state.time + 1
        truncated = (time >= self.max_steps) & ~fell
        reward = jnp.where(unsafe, jnp.asarray(params.unsafe_reward, jnp.float32),
                           jnp.asarray(nxt.reward, jnp.float32).reshape(()))
        if self.cost_fn is None:
            cost = unsafe.astype(jnp.float32)
        else:
            cost = jnp.asarray(self.cost_fn(state.brax_state, action, nxt), jnp.float32).reshape(())
        info = {"terminated": fell, "truncated": truncated, "unsafe": unsafe, "goal": jnp.zeros((), jnp.bool_)}
        info.update({f"brax_{k}": jnp.asarray(v, jnp.float32) for k, v in nxt.metrics.items()})
        return (nxt.obs.astype(jnp.float32), BraxEnvState(brax_state=nxt, time=time), reward, cost,
                fell | truncated, info)


def from_brax(name: str, *, backend: str = DEFAULT_BACKEND, healthy_reward: float = 0.0,
              max_steps: int = DEFAULT_MAX_STEPS, cost_fn: CostFn | None = None, falls_unsafe: bool = True,
              **env_kwargs: Any) -> tuple[BraxEnv, BraxParams]:
    """``env, params = from_brax("hopper")``: a Brax env (``brax.envs.get_environment(name, backend=backend,
    healthy_reward=healthy_reward, **env_kwargs)``) under the envs_jax contract.

    Brax's own termination (the body leaving its healthy range: falling) is ``unsafe`` and ``terminated``,
    costs 1 and pays ``params.unsafe_reward`` (default 0.0) instead of Brax's reward; ``max_steps`` is the
    truncation; the auto-reset draws a fresh random start; ``info["final_obs"]`` is the observation after the
    fall; ``info`` also holds Brax's metrics as ``brax_<metric>``. Observations are an unbounded box, actions
    are clipped to the control range.

    ``backend`` is one of ``generalized``, ``positional``, ``spring`` (default: the fastest here), ``mjx``;
    ``healthy_reward`` a finite number (nonzero only for envs whose constructor takes it); ``max_steps`` the
    episode length (an int >= 1). ``cost_fn(state, action, next_state) -> cost`` (Brax ``State``s before and
    after the step, the clipped action; a jittable scalar) gives a per-step cost for ``Config.cost_limit``, as
    ``from_gymnax``'s does; without it the cost is the unsafe flag. ``falls_unsafe=False`` makes a fall a plain
    termination (not unsafe, Brax's reward paid), as in Gymnasium. ``env_kwargs`` go to the Brax env's
    constructor. Bad values raise ``ValueError``
    naming the field and what is allowed, before anything is built or compiled.
    """
    envs = _brax_envs()
    names = sorted(envs._envs)
    if not isinstance(name, str) or name not in names:
        extra = did_you_mean(str(name), names)
        raise ValueError(f"unknown Brax env {name!r}{extra}; Brax's envs: {', '.join(names)}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    arr = finite_array("healthy_reward", healthy_reward)
    if arr.shape != ():
        raise ValueError(f"healthy_reward must be a scalar, got shape {arr.shape}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
    if cost_fn is not None and not callable(cost_fn):
        raise ValueError(f"cost_fn must be None or a callable cost_fn(state, action, next_state), got {cost_fn!r}")
    if not isinstance(falls_unsafe, (bool, np.bool_)):
        raise ValueError(f"falls_unsafe must be True or False, got {falls_unsafe!r}")
    cls = envs._envs[name]
    kwargs = dict(env_kwargs)
    if _takes(cls, "healthy_reward"):
        kwargs["healthy_reward"] = float(arr)
    elif float(arr) != 0.0:
        takers = [n for n in names if _takes(envs._envs[n], "healthy_reward")]
        raise ValueError(f"healthy_reward must be 0 for brax/{name}, which has no healthy reward; "
                         f"envs with one: {', '.join(takers)}")
    if _takes(cls, "backend"):
        kwargs["backend"] = backend
    elif backend != DEFAULT_BACKEND:
        raise ValueError(f"backend: brax/{name} takes no backend, got {backend!r}")
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Brax's "not actively maintained" notice on every system load
            brax_env = envs.get_environment(name, **kwargs)
    except TypeError as err:
        raise ValueError(f"brax/{name}: bad env keyword argument(s) {', '.join(sorted(env_kwargs))}: {err}") from err
    env = BraxEnv(brax_env, name=f"brax/{name}", max_steps=int(max_steps), backend=backend,
                  healthy_reward=float(arr), cost_fn=cost_fn, falls_unsafe=bool(falls_unsafe))
    return env, env.default_params


_BRAX_OVERRIDES = ("unsafe_reward", "max_steps", "healthy_reward", "backend")


def make_brax(brax_name: str, /, **overrides: Any) -> tuple[BraxEnv, BraxParams]:
    """``envs_jax.make("brax/<name>", **overrides)``: :func:`from_brax` with the defaults (spring pipeline,
    ``healthy_reward`` 0, 1000 steps, ``unsafe_reward`` 0). Overrides: ``unsafe_reward`` (a finite number),
    ``max_steps``, ``healthy_reward``, ``backend``; anything else raises ``ValueError`` naming it."""
    for key in overrides:
        if key not in _BRAX_OVERRIDES:
            extra = did_you_mean(key, _BRAX_OVERRIDES)
            raise ValueError(f"unknown brax/{brax_name} override {key!r}{extra}; allowed: "
                             f"{', '.join(_BRAX_OVERRIDES)}")
    opts = dict(overrides)
    unsafe_reward = finite_array("unsafe_reward", opts.pop("unsafe_reward", 0.0))
    if unsafe_reward.shape != ():
        raise ValueError(f"unsafe_reward must be a scalar, got shape {unsafe_reward.shape}")
    env, params = from_brax(brax_name, **opts)
    return env, params.replace(unsafe_reward=jnp.asarray(unsafe_reward, jnp.float32))
