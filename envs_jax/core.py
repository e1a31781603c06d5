"""Environment base class and spaces, in the gymnax style.

An environment is a stateless object holding only static structure (shapes, counts); everything
numeric lives in an ``EnvParams`` pytree (``flax.struct`` dataclass) so it can be vmapped or swept
without recompiling. State is an ``EnvState`` pytree. All methods are pure and jittable.

``step`` auto-resets: when ``done`` the returned ``obs``/``state`` already belong to a fresh episode,
and ``info["final_obs"]`` holds the observation the episode ended in (needed to bootstrap
truncations). ``terminated`` (goal or unsafe) is kept apart from ``truncated`` (time limit).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

Array = jax.Array
PRNGKey = jax.Array


@struct.dataclass
class Box:
    """A box space ``low <= x <= high`` of a fixed shape (``shape`` is static)."""

    low: Array
    high: Array
    shape: tuple[int, ...] = struct.field(pytree_node=False)

    def sample(self, key: PRNGKey) -> Array:
        return jax.random.uniform(key, self.shape, minval=self.low, maxval=self.high)


@struct.dataclass
class Discrete:
    """A discrete space of ``n`` actions ``0, ..., n - 1`` (``n`` is static); actions are int32 scalars."""

    n: int = struct.field(pytree_node=False)

    @property
    def shape(self) -> tuple[int, ...]:
        return ()

    def sample(self, key: PRNGKey) -> Array:
        return jax.random.randint(key, (), 0, self.n, dtype=jnp.int32)


class Env:
    """Base class: subclasses implement ``reset_env``, ``step_env``, the spaces and ``default_params``.

    ``step_env`` must return ``info`` with at least ``terminated``, ``truncated``, ``unsafe`` and
    ``goal`` (bools); ``step`` adds ``final_obs`` and performs the auto-reset by ``jnp.where``
    selection, so it stays branch-free under ``vmap``.
    """

    @property
    def name(self) -> str:
        return type(self).__name__

    @property
    def default_params(self) -> Any:
        raise NotImplementedError

    def reset_env(self, key: PRNGKey, params: Any) -> tuple[Array, Any]:
        raise NotImplementedError

    def step_env(
        self, key: PRNGKey, state: Any, action: Array, params: Any
    ) -> tuple[Array, Any, Array, Array, Array, dict[str, Array]]:
        raise NotImplementedError

    def observation_space(self, params: Any) -> Box:
        raise NotImplementedError

    def action_space(self, params: Any) -> Box | Discrete:
        raise NotImplementedError

    def static_options(self) -> dict[str, Any]:
        """The env's static options (attributes set when it is built, not params) that two runs must share to be
        the same run: the time limit here; subclasses add their own."""
        return {"max_steps": self.max_steps}

    def with_time(self, state: Any, time: Array) -> Any:
        """``state`` as if ``time`` steps of its episode had passed (the time limit comes ``time`` steps sooner;
        nothing else changes): how a trainer staggers the first episodes of its envs
        (``Config.stagger_starts``). The default sets a ``time`` field of the state; an env whose state counts
        time elsewhere overrides it."""
        if not hasattr(state, "time"):
            raise ValueError(f"env {self.name}'s state has no time field: define with_time(state, time) on the "
                             f"env to stagger its episodes (docs/envs.md)")
        return state.replace(time=jnp.asarray(time, jnp.asarray(state.time).dtype))

    def reset(self, key: PRNGKey, params: Any | None = None) -> tuple[Array, Any]:
        """Start an episode: ``obs, state = env.reset(key, params)``."""
        if params is None:
            params = self.default_params
        return self.reset_env(key, params)

    def step(
        self, key: PRNGKey, state: Any, action: Array, params: Any | None = None
    ) -> tuple[Array, Any, Array, Array, Array, dict[str, Array]]:
        """One transition with auto-reset: ``obs, state, reward, cost, done, info``."""
        if params is None:
            params = self.default_params
        key_step, key_reset = jax.random.split(key)
        obs_st, state_st, reward, cost, done, info = self.step_env(key_step, state, action, params)
        obs_re, state_re = self.reset_env(key_reset, params)
        state = jax.tree_util.tree_map(lambda r, s: jnp.where(done, r, s), state_re, state_st)
        obs = jnp.where(done, obs_re, obs_st)
        info = dict(info, final_obs=obs_st)
        return obs, state, reward, cost, done, info


def planar_path(env: Env, act: Any, params: Any, start: Array | None = None) -> tuple[Array, Array]:
    """The path of the action ``act(obs)`` in an env whose state has a position ``pos`` [2] and whose observation
    starts with it (the navigation and foraging tasks), from ``start`` (default the env's start): positions
    ``[max_steps + 1, 2]`` and a mask of those reached before the episode ended (no auto-reset; fixed keys)."""
    obs, state = env.reset_env(jax.random.PRNGKey(0), params)
    if start is not None:
        start = jnp.asarray(start, jnp.float32)
        if start.shape != (2,):
            raise ValueError(f"start must be a position of shape (2,), got shape {start.shape}")
        state = state.replace(pos=start)
        obs = obs.at[:2].set(start)

    def step(carry, k):
        obs, state, alive = carry
        obs2, state2, _, _, done, _ = env.step_env(k, state, act(obs), params)
        return (obs2, state2, alive & ~done), (state2.pos, alive)

    _, (pos, alive) = jax.lax.scan(step, (obs, state, jnp.array(True)),
                                   jax.random.split(jax.random.PRNGKey(1), env.max_steps))
    return jnp.concatenate([state.pos[None], pos]), jnp.concatenate([jnp.array([True]), alive])


def finite_array(field: str, value: Any) -> np.ndarray:
    """``value`` as a float64 array, checked numeric (not a string) and finite also in float32, the dtype
    the envs compute in; a bad value raises ``ValueError`` naming ``field``."""
    try:
        if isinstance(value, (str, bytes)) or np.asarray(value).dtype.kind not in "biuf":
            raise TypeError
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{field} must be numeric, got {value!r}") from None
    with np.errstate(over="ignore"):
        finite = np.all(np.isfinite(arr)) and np.all(np.isfinite(arr.astype(np.float32)))
    if not finite:
        raise ValueError(f"{field} must be finite (and within float32 range), got {value!r}")
    return arr


def episode_end(unsafe: Array, goal: Array, time: Array, max_steps: int) -> dict[str, Array]:
    """How a step of an env with an unsafe terminal state ends (the contract's ``info`` keys and ``done``):
    cost 1 exactly on the unsafe transition; ``terminated`` by an unsafe end or the goal; ``truncated`` at the
    time limit when not terminated. ``time`` is the step count after this step."""
    terminated = unsafe | goal
    truncated = (time >= max_steps) & ~terminated
    return {"cost": unsafe.astype(jnp.float32), "terminated": terminated, "truncated": truncated,
            "done": terminated | truncated, "unsafe": unsafe, "goal": goal}


def did_you_mean(name: Any, choices: Any, template: str = "{!r}") -> str:
    """`` (did you mean 'x'?)`` for the choice closest to ``name`` (``template`` formats it), or ``""`` when
    none is close: the hint of every "unknown name" error in both packages. ``choices`` is a sequence of
    names, or a mapping of the name to match against -> the name to show."""
    import difflib
    from collections.abc import Mapping

    shown = dict(choices) if isinstance(choices, Mapping) else {str(c): c for c in choices}
    hint = difflib.get_close_matches(str(name), list(shown), n=1)
    return f" (did you mean {template.format(shown[hint[0]])}?)" if hint else ""
