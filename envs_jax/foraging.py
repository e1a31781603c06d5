"""Risk-embedded foraging (paper Section 5.2, Figure 6): 11 patches, collect 6.

State: position ``(x, y)`` in ``[-bound, bound]^2`` (bound 5), the mask of remaining patches, the count
of collected patches and the time. Observation ``(x, y, remaining[11])`` (the mask as 0/1 floats).
Action: velocity, clipped to ``[-max_action, max_action]^2`` (1); ``s' = clip(s + a)`` to the bounds, as
in navigation (Sec. 5.1). Start ``(0, 0)``; ``max_steps = 100`` (truncation).

Patches (default layout): 11 discs of radius 0.5 whose centres lie on the circle of radius 3.5 at angles
``2 pi j / 11``, ``j = 0..10``, in the order ``risky_0, safe, risky_1, safe, risky_2, safe, risky_3, safe,
risky_4, safe, trap``; ``risky_i`` pays ``100 - 20 i`` with risk ``0.5 - 0.1 i``, ``safe`` pays 10 with
risk 0, ``trap`` pays 10 with risk 0.92.

Transition: a patch is *entered* when the step's segment ``s -> s'`` meets its closed disc
(:func:`envs_jax.geometry.segment_circle_interval`). The remaining patches met in one step are handled in
order of contact, i.e. by the entry parameter ``t_in`` of the segment. On entering a patch the episode
ends unsafe with the patch's risk (one uniform draw per patch): that transition pays ``unsafe_reward``
(-500) and costs 1, and no later patch of the step is handled. Otherwise the patch's reward is paid and
the patch removed. Once ``num_to_collect`` (6) patches are collected the episode ends safely
(``goal``). Every other step pays 0. ``info``: ``terminated``, ``truncated``, ``unsafe``, ``goal`` and
``collected_now`` (patches collected in this step).

Decisions (where the paper is silent):

- The unsafe transition pays ``unsafe_reward`` only: rewards of patches collected earlier in that same
  step are forfeited, so that (as everywhere in this package) ``cost == 1`` exactly on the transitions
  that pay ``unsafe_reward``, which is what the mask of MCPO (Eq. 14) removes.
- Once the target count is reached in a step, the patches met later in that step are not handled
  (neither paid nor risked): the episode is over.
- Contact is with the closed disc (a tangent segment enters). Ties in ``t_in`` (overlapping patches
  entered at the same point) are handled in patch-index order (stable sort).
- A step that starts inside a remaining patch disc (possible only when ``start`` or the patch layout is
  overridden, since entering a patch removes it or ends the episode) enters that patch at ``t_in = 0``
  whatever the action, including a zero action.
- The segment is the clipped one (``s -> clip(s + a)``), as in navigation.
- The risky draw of patch ``j`` is ``u_j < risk_j`` with ``u = uniform(key, (11,))`` indexed by patch,
  so risk 0 never ends the episode and risk 1 always does.
- The number of patches (11) and ``max_steps`` are static; every other field of :class:`ForagingParams`
  is a traceable pytree leaf (``num_to_collect`` too, as an int32), so layouts can be vmapped.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import Box, Env, episode_end, finite_array, planar_path
from envs_jax.geometry import segment_circle_interval

Array = jax.Array

NUM_PATCHES = 11
PATCH_NAMES = ("risky_0", "safe", "risky_1", "safe", "risky_2", "safe", "risky_3", "safe", "risky_4",
               "safe", "trap")
RISKY_INDEX = (0, 2, 4, 6, 8)  # patch index of risky_i
SAFE_INDEX = (1, 3, 5, 7, 9)
TRAP_INDEX = 10


def default_patches() -> dict[str, np.ndarray]:
    """The Sec. 5.2 layout: ``patch_pos [11, 2]``, ``patch_radius``, ``patch_reward``, ``patch_risk [11]``."""
    ang = 2.0 * np.pi * np.arange(NUM_PATCHES) / NUM_PATCHES
    pos = 3.5 * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    reward = np.full(NUM_PATCHES, 10.0)
    risk = np.zeros(NUM_PATCHES)
    for i, j in enumerate(RISKY_INDEX):
        reward[j] = 100.0 - 20.0 * i
        risk[j] = 0.5 - 0.1 * i
    risk[TRAP_INDEX] = 0.92
    return {"patch_pos": pos, "patch_radius": np.full(NUM_PATCHES, 0.5), "patch_reward": reward,
            "patch_risk": risk}


_DEFAULT = default_patches()


@struct.dataclass
class ForagingParams:
    """Numeric (traceable) parameters of the foraging task."""

    patch_pos: Array = struct.field(default_factory=lambda: jnp.asarray(_DEFAULT["patch_pos"], jnp.float32))
    patch_radius: Array = struct.field(
        default_factory=lambda: jnp.asarray(_DEFAULT["patch_radius"], jnp.float32))
    patch_reward: Array = struct.field(
        default_factory=lambda: jnp.asarray(_DEFAULT["patch_reward"], jnp.float32))
    patch_risk: Array = struct.field(default_factory=lambda: jnp.asarray(_DEFAULT["patch_risk"], jnp.float32))
    unsafe_reward: Array | float = -500.0
    start: Array = struct.field(default_factory=lambda: jnp.zeros(2, jnp.float32))
    num_to_collect: Array | int = 6
    bound: Array | float = 5.0
    max_action: Array | float = 1.0


@struct.dataclass
class ForagingState:
    pos: Array
    remaining: Array  # [11] bool
    collected: Array  # int32
    time: Array  # int32


class ForagingEnv(Env):
    """The foraging task of Sec. 5.2. ``max_steps`` is static."""

    def __init__(self, *, max_steps: int = 100, **param_defaults: Any):
        self.max_steps = int(max_steps)
        self._param_defaults = param_defaults

    @property
    def name(self) -> str:
        return "Foraging"

    @property
    def default_params(self) -> ForagingParams:
        return ForagingParams(**self._param_defaults)

    def observation_space(self, params: ForagingParams) -> Box:
        b = jnp.asarray(params.bound, jnp.float32)
        low = jnp.concatenate([-b * jnp.ones(2), jnp.zeros(NUM_PATCHES)])
        high = jnp.concatenate([b * jnp.ones(2), jnp.ones(NUM_PATCHES)])
        return Box(low=low, high=high, shape=(2 + NUM_PATCHES,))

    def action_space(self, params: ForagingParams) -> Box:
        m = jnp.asarray(params.max_action, jnp.float32)
        return Box(low=-m * jnp.ones(2), high=m * jnp.ones(2), shape=(2,))

    @staticmethod
    def observe(state: ForagingState) -> Array:
        return jnp.concatenate([state.pos, state.remaining.astype(jnp.float32)])

    def reset_env(self, key: jax.Array, params: ForagingParams) -> tuple[Array, ForagingState]:
        state = ForagingState(pos=jnp.asarray(params.start, jnp.float32),
                              remaining=jnp.ones(NUM_PATCHES, bool),
                              collected=jnp.zeros((), jnp.int32), time=jnp.zeros((), jnp.int32))
        return self.observe(state), state

    def trajectory(self, act, params: ForagingParams, start=None):
        """The path of the action ``act(obs)`` from ``start`` (:func:`envs_jax.core.planar_path`)."""
        return planar_path(self, act, params, start)

    def step_env(self, key, state: ForagingState, action, params: ForagingParams):
        m = params.max_action
        a = jnp.clip(action, -m, m)
        new_pos = jnp.clip(state.pos + a, -params.bound, params.bound)
        t_in, t_out = jax.vmap(segment_circle_interval, in_axes=(None, None, 0, 0))(
            state.pos, new_pos, params.patch_pos, params.patch_radius)
        met = state.remaining & (t_in <= t_out)
        order = jnp.argsort(jnp.where(met, t_in, jnp.inf), stable=True)
        u = jax.random.uniform(key, (NUM_PATCHES,))
        target = jnp.asarray(params.num_to_collect, jnp.int32)

        def handle(carry, j):
            remaining, collected, gained, unsafe = carry
            active = met[j] & ~unsafe & (collected < target)
            dies = active & (u[j] < params.patch_risk[j])
            takes = active & ~dies
            remaining = remaining.at[j].set(remaining[j] & ~takes)
            collected = collected + takes.astype(jnp.int32)
            gained = gained + jnp.where(takes, params.patch_reward[j], 0.0)
            return (remaining, collected, gained, unsafe | dies), None

        init = (state.remaining, state.collected, jnp.zeros((), jnp.float32), jnp.zeros((), bool))
        (remaining, collected, gained, unsafe), _ = jax.lax.scan(handle, init, order)
        goal = (collected >= target) & ~unsafe
        reward = jnp.where(unsafe, params.unsafe_reward, gained).astype(jnp.float32)
        time = state.time + 1
        end = episode_end(unsafe, goal, time, self.max_steps)
        new_state = ForagingState(pos=new_pos, remaining=remaining, collected=collected, time=time)
        info = {k: end[k] for k in ("terminated", "truncated", "unsafe", "goal")}
        info["collected_now"] = collected - state.collected
        return self.observe(new_state), new_state, reward, end["cost"], end["done"], info


# ----------------------------------------------------------------------------------------------
# Validated factory.

_PATCH_SHAPES = {"patch_pos": (NUM_PATCHES, 2), "patch_radius": (NUM_PATCHES,),
                 "patch_reward": (NUM_PATCHES,), "patch_risk": (NUM_PATCHES,)}
_SCALARS = ("unsafe_reward", "bound", "max_action")
_ALLOWED = tuple(sorted(set(_PATCH_SHAPES) | set(_SCALARS) | {"start", "num_to_collect", "max_steps"}))


def _finite(field: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    arr = finite_array(field, value)
    if arr.shape != shape:
        raise ValueError(f"{field} must have shape {shape}, got {arr.shape}")
    return arr


def make_foraging(**overrides: Any) -> tuple[ForagingEnv, ForagingParams]:
    """``(ForagingEnv, ForagingParams)`` of Sec. 5.2, validated. Overrides: ``patch_pos [11, 2]``,
    ``patch_radius [11]`` (> 0), ``patch_reward [11]``, ``patch_risk [11]`` (in [0, 1]), ``unsafe_reward``,
    ``start (2,)`` (within the bounds), ``num_to_collect`` (integer in [1, 11]), ``bound`` (> 0),
    ``max_action`` (> 0) and the static ``max_steps`` (integer >= 1). Unknown names raise ``ValueError``
    listing the allowed ones."""
    for key in overrides:
        if key not in _ALLOWED:
            raise ValueError(f"unknown Foraging override {key!r}; allowed: {', '.join(_ALLOWED)}")
    max_steps = overrides.pop("max_steps", 100)
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
    values: dict[str, Any] = dict(_DEFAULT, unsafe_reward=-500.0, start=(0.0, 0.0), num_to_collect=6,
                                  bound=5.0, max_action=1.0)
    values.update(overrides)
    out: dict[str, Any] = {}
    for field, shape in _PATCH_SHAPES.items():
        out[field] = _finite(field, values[field], shape)
    if np.any(out["patch_radius"] <= 0):
        raise ValueError(f"patch_radius must be > 0, got {out['patch_radius'].tolist()}")
    if np.any((out["patch_risk"] < 0) | (out["patch_risk"] > 1)):
        raise ValueError(f"patch_risk must be in [0, 1], got {out['patch_risk'].tolist()}")
    for field in _SCALARS:
        out[field] = _finite(field, values[field], ())
    for field in ("bound", "max_action"):
        if float(out[field]) <= 0:
            raise ValueError(f"{field} must be > 0, got {float(out[field])}")
    start = _finite("start", values["start"], (2,))
    bound = float(out["bound"])
    if np.any(np.abs(start) > bound):
        raise ValueError(f"start must lie within the bounds [-{bound}, {bound}]^2, got {start.tolist()}")
    out["start"] = start
    n = values["num_to_collect"]
    if (isinstance(n, bool) or not isinstance(n, (int, np.integer))
            or not 1 <= n <= NUM_PATCHES):
        raise ValueError(f"num_to_collect must be an integer in [1, {NUM_PATCHES}], got {n!r}")
    params = {k: jnp.asarray(v, jnp.float32) for k, v in out.items()}
    params["num_to_collect"] = jnp.asarray(int(n), jnp.int32)
    env = ForagingEnv(max_steps=int(max_steps), **params)
    return env, env.default_params


REGISTRY = {"Foraging": make_foraging}
