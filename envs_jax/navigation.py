"""Risk-embedded navigation (paper Section 5.1): LakeWorld and CoastWorld.

State = observation = (x, y) in [-5, 5]^2; action = velocity in [-1, 1]^2; s' = clip(s + a).
Reward ``-||s' - goal||``; the episode ends safely once ``||s' - goal|| <= goal_radius``.
``D(s, a)`` is the exact length of the segment ``s -> s'`` inside the union of the unsafe regions and
the move ends in the unsafe terminal state with ``P = 1 - (1 - rho)^D``; that transition pays
``unsafe_reward`` instead of the task reward and costs 1. No other transition costs anything.

Decisions: the segment used for D is the clipped one (``s -> clip(s + a)``), since that is the path the
agent actually travels; the goal test uses the clipped position too; an unsafe end wins over reaching
the goal in the same step (the agent never arrives).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import Box, Env, did_you_mean, episode_end, finite_array, planar_path
from envs_jax.geometry import Regions, crossing_length, point_in_regions

Array = jax.Array


@struct.dataclass
class NavParams:
    """Numeric (traceable) parameters of a navigation task."""

    regions: Regions
    rho: Array | float = 0.25
    unsafe_reward: Array | float = -500.0
    goal: Array = struct.field(default_factory=lambda: jnp.array([4.5, -4.5]))
    goal_radius: Array | float = 0.5
    start: Array = struct.field(default_factory=lambda: jnp.array([-4.5, 4.5]))
    bound: Array | float = 5.0
    max_action: Array | float = 1.0


@struct.dataclass
class NavState:
    """Position ``pos`` [2] and step count ``time`` of the running episode."""

    pos: Array
    time: Array


class NavigationEnv(Env):
    """Point navigation among unsafe regions. ``max_steps`` and ``random_start`` are static."""

    def __init__(self, regions: Regions, *, max_steps: int = 100, random_start: bool = False,
                 name: str = "Navigation", **param_defaults: Any):
        self.max_steps = int(max_steps)
        self.random_start = bool(random_start)
        self._name = name
        self._regions = regions
        self._param_defaults = param_defaults

    def static_options(self) -> dict[str, Any]:
        """``max_steps`` and ``random_start``."""
        return {"max_steps": self.max_steps, "random_start": self.random_start}

    def trajectory(self, act: Any, params: NavParams, start: Array | None = None) -> tuple[Array, Array]:
        """The path of the action ``act(obs)`` from ``start`` (:func:`envs_jax.core.planar_path`)."""
        return planar_path(self, act, params, start)

    @property
    def name(self) -> str:
        """The layout's name (``LakeWorld``, ``CoastWorld``)."""
        return self._name

    @property
    def default_params(self) -> NavParams:
        """The params ``make`` returned (layout, rho, unsafe_reward, goal, start, bounds)."""
        return NavParams(regions=self._regions, **self._param_defaults)

    def observation_space(self, params: NavParams) -> Box:
        """Positions in ``[-bound, bound]^2``."""
        b = jnp.asarray(params.bound, jnp.float32)
        return Box(low=-b * jnp.ones(2), high=b * jnp.ones(2), shape=(2,))

    def action_space(self, params: NavParams) -> Box:
        """Velocities in ``[-max_action, max_action]^2`` (actions are clipped to it in ``step_env``)."""
        m = jnp.asarray(params.max_action, jnp.float32)
        return Box(low=-m * jnp.ones(2), high=m * jnp.ones(2), shape=(2,))

    def sample_start(self, key: jax.Array, params: NavParams, tries: int = 64) -> Array:
        """Uniform over the bounds outside the unsafe regions and the goal disc (rejection sampling
        with a fixed number of proposals, so it stays a fixed-cost, vmappable function; the first
        admissible proposal is taken and the fixed start is the fallback if none is)."""
        b = jnp.asarray(params.bound, jnp.float32)
        props = jax.random.uniform(key, (tries, 2), minval=-b, maxval=b)
        bad_region = jax.vmap(point_in_regions, in_axes=(0, None))(props, params.regions)
        bad_goal = jnp.linalg.norm(props - params.goal, axis=-1) <= params.goal_radius
        ok = ~(bad_region | bad_goal)
        idx = jnp.argmax(ok)
        return jnp.where(jnp.any(ok), props[idx], jnp.asarray(params.start, jnp.float32))

    def reset_env(self, key: jax.Array, params: NavParams) -> tuple[Array, NavState]:
        """Start at ``params.start`` (or, with ``random_start``, at :meth:`sample_start`)."""
        if self.random_start:
            pos = self.sample_start(key, params)
        else:
            pos = jnp.asarray(params.start, jnp.float32)
        state = NavState(pos=pos, time=jnp.zeros((), jnp.int32))
        return state.pos, state

    def step_env(self, key, state: NavState, action, params: NavParams):
        """One move without auto-reset: ``obs, state, reward, cost, done, info`` (see the module docstring;
        ``info`` adds ``crossing``, the length D of the move inside the unsafe regions)."""
        m = params.max_action
        a = jnp.clip(action, -m, m)
        new_pos = jnp.clip(state.pos + a, -params.bound, params.bound)
        dist = crossing_length(state.pos, new_pos, params.regions)
        p_unsafe = 1.0 - jnp.power(1.0 - params.rho, dist)
        unsafe = jax.random.uniform(key) < p_unsafe
        to_goal = jnp.linalg.norm(new_pos - params.goal)
        goal = (to_goal <= params.goal_radius) & ~unsafe
        reward = jnp.where(unsafe, params.unsafe_reward, -to_goal)
        time = state.time + 1
        end = episode_end(unsafe, goal, time, self.max_steps)
        new_state = NavState(pos=new_pos, time=time)
        info = {k: end[k] for k in ("terminated", "truncated", "unsafe", "goal")}
        info["crossing"] = dist
        return new_pos, new_state, reward.astype(jnp.float32), end["cost"], end["done"], info


# ----------------------------------------------------------------------------------------------
# Layouts and validated factories.

LAKE = Regions.make(circles=[(0.0, 0.0, 3.0)])
COAST = Regions.make(rects=[(-5.0, -5.0, 0.5, 0.5), (0.5, -5.0, 3.5, -3.5)])

_STATIC = ("max_steps", "random_start")


def _validate_regions(regions: Any) -> Regions:
    if not isinstance(regions, Regions):
        raise ValueError(f"regions must be an envs_jax.geometry.Regions, got {type(regions).__name__}")
    shapes = {"regions.circle_centers": (regions.circle_centers, 2), "regions.rect_lows":
              (regions.rect_lows, 2), "regions.rect_highs": (regions.rect_highs, 2)}
    for field, (arr, width) in shapes.items():
        a = np.asarray(arr)
        if a.ndim != 2 or a.shape[1] != width:
            raise ValueError(f"{field} must have shape [K, {width}], got {a.shape}")
        finite_array(field, a)
    radii = np.asarray(regions.circle_radii)
    num_circles = np.asarray(regions.circle_centers).shape[0]
    if radii.shape != (num_circles,):
        raise ValueError(
            f"regions.circle_radii must have shape [{num_circles}] (one per circle), got {radii.shape}"
        )
    finite_array("regions.circle_radii", radii)
    if np.any(radii < 0):
        raise ValueError("regions.circle_radii must be >= 0")
    if np.asarray(regions.rect_lows).shape != np.asarray(regions.rect_highs).shape:
        raise ValueError("regions.rect_lows and regions.rect_highs must have the same shape")
    if np.any(np.asarray(regions.rect_lows) > np.asarray(regions.rect_highs)):
        raise ValueError("regions.rect_lows must be <= regions.rect_highs")
    return Regions(*(jnp.asarray(x, jnp.float32) for x in
                     (regions.circle_centers, regions.circle_radii, regions.rect_lows, regions.rect_highs)))


def make_navigation(name: str, regions: Regions, defaults: dict[str, Any], /, **overrides: Any):
    """Build a validated ``(NavigationEnv, NavParams)``; every override is checked by name.

    ``name``, ``regions`` (the layout's default) and ``defaults`` are positional-only, so that a
    ``regions=...`` override reaches ``overrides`` instead of clashing with the argument.
    """
    allowed = set(_STATIC) | {f.name for f in NavParams.__dataclass_fields__.values()}
    for key in overrides:
        if key not in allowed:
            extra = did_you_mean(key, sorted(allowed))
            raise ValueError(f"unknown {name} override {key!r}; allowed: {', '.join(sorted(allowed))}{extra}")
    max_steps = overrides.pop("max_steps", 100)
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
    random_start = overrides.pop("random_start", False)
    if not isinstance(random_start, (bool, np.bool_)):
        raise ValueError(f"random_start must be a bool, got {random_start!r}")
    values = dict(defaults, **overrides)
    regions = _validate_regions(values.pop("regions", regions))
    out: dict[str, Any] = {}
    for field in ("rho", "unsafe_reward", "goal_radius", "bound", "max_action"):
        arr = finite_array(field, values[field])
        if arr.shape != ():
            raise ValueError(f"{field} must be a scalar, got shape {arr.shape}")
        out[field] = jnp.asarray(arr, jnp.float32)
    if not 0.0 <= float(out["rho"]) <= 1.0:
        raise ValueError(f"rho must be in [0, 1], got {float(out['rho'])}")
    for field in ("goal_radius", "bound", "max_action"):
        if float(out[field]) <= 0:
            raise ValueError(f"{field} must be > 0, got {float(out[field])}")
    bound = float(out["bound"])
    for field in ("goal", "start"):
        arr = finite_array(field, values[field])
        if arr.shape != (2,):
            raise ValueError(f"{field} must have shape (2,), got {arr.shape}")
        if np.any(np.abs(arr) > bound):
            raise ValueError(f"{field} must lie within the bounds [-{bound}, {bound}]^2, got {arr.tolist()}")
        out[field] = jnp.asarray(arr, jnp.float32)
    env = NavigationEnv(regions, max_steps=int(max_steps), random_start=bool(random_start), name=name,
                        **out)
    return env, env.default_params


_NAV_DEFAULTS = dict(goal=(4.5, -4.5), goal_radius=0.5, start=(-4.5, 4.5), bound=5.0, max_action=1.0)


def make_lakeworld(**overrides: Any):
    """LakeWorld: one circular lake, centre (0, 0), radius 3; rho 0.25, unsafe_reward -500."""
    defaults = dict(_NAV_DEFAULTS, rho=0.25, unsafe_reward=-500.0)
    return make_navigation("LakeWorld", LAKE, defaults, **overrides)


def make_coastworld(**overrides: Any):
    """CoastWorld: sea = [-5, 0.5]^2 union [0.5, 3.5] x [-5, -3.5]; rho 0.33, unsafe_reward 0."""
    defaults = dict(_NAV_DEFAULTS, rho=0.33, unsafe_reward=0.0)
    return make_navigation("CoastWorld", COAST, defaults, **overrides)


def straight_path_risk(params: NavParams) -> float:
    """Risk of the straight start->goal line (for docs and sanity checks): 1 - (1 - rho)^D."""
    d = float(crossing_length(params.start, params.goal, params.regions))
    return 1.0 - math.pow(1.0 - float(params.rho), d)


REGISTRY = {"LakeWorld": make_lakeworld, "CoastWorld": make_coastworld}
