"""Episode statistics, reported on the step an episode ends (usable under ``vmap``).

``EpisodeStats(env)`` behaves as ``env`` with auto-reset, and adds to ``info``:
``episode_done`` (this step ended an episode), ``episode_return`` (undiscounted, including the unsafe
reward), ``episode_safe_return`` (the same return where the episode did not end unsafe, else 0; divide
the sum by the count of safe ends to get J-nabla), ``episode_unsafe``, ``episode_goal``,
``episode_length`` and ``episode_cost`` (the undiscounted sum of the per-step ``cost`` output). The
values are those of the episode that just ended, and are only meaningful where ``episode_done`` is true.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax.core import Env


@struct.dataclass
class EpisodeStatsState:
    env_state: Any
    episode_return: jax.Array
    episode_length: jax.Array
    episode_cost: jax.Array


class EpisodeStats(Env):
    """Wraps any env of the contract (``envs_jax.contract``) and tracks the running episode's return and
    length."""

    def __init__(self, env: Any):
        self._env = env

    def __getattr__(self, name: str) -> Any:
        # Only reached for names not found normally. ``_env`` itself and dunder lookups must not be
        # forwarded: before ``__init__`` has run (copy, deepcopy, pickle build the object without it)
        # ``self._env`` would call ``__getattr__`` again and recurse forever.
        if name == "_env" or (name.startswith("__") and name.endswith("__")):
            raise AttributeError(name)
        return getattr(self._env, name)

    @property
    def name(self) -> str:
        return self._env.name

    @property
    def unwrapped(self) -> Env:
        return self._env

    @property
    def default_params(self) -> Any:
        return self._env.default_params

    def observation_space(self, params):
        return self._env.observation_space(params)

    def action_space(self, params):
        return self._env.action_space(params)

    def reset_env(self, key, params):
        obs, env_state = self._env.reset(key, params)
        zero = jnp.zeros((), jnp.float32)
        return obs, EpisodeStatsState(env_state, zero, jnp.zeros((), jnp.int32), zero)

    def step(self, key, state: EpisodeStatsState, action, params=None):
        if params is None:
            params = self.default_params
        obs, env_state, reward, cost, done, info = self._env.step(key, state.env_state, action, params)
        ep_return = state.episode_return + reward
        ep_length = state.episode_length + 1
        ep_cost = state.episode_cost + cost
        unsafe = info["unsafe"]
        info = dict(
            info,
            episode_done=done,
            episode_return=ep_return,
            episode_safe_return=jnp.where(unsafe, 0.0, ep_return),
            episode_unsafe=unsafe & done,
            episode_goal=info["goal"] & done,
            episode_length=ep_length,
            episode_cost=ep_cost,
        )
        new_state = EpisodeStatsState(
            env_state,
            jnp.where(done, 0.0, ep_return),
            jnp.where(done, 0, ep_length),
            jnp.where(done, 0.0, ep_cost),
        )
        return obs, new_state, reward, cost, done, info

    def static_options(self) -> dict[str, Any]:
        """The wrapped env's (:func:`envs_jax.contract.static_options`)."""
        from envs_jax.contract import static_options

        return static_options(self._env)

    def with_time(self, state: EpisodeStatsState, time: Any) -> EpisodeStatsState:
        """The wrapped env's ``with_time`` (:meth:`envs_jax.core.Env.with_time`) on the episode's state."""
        inner = getattr(self._env, "with_time", None)
        if not callable(inner):
            raise ValueError(f"env {self.name} has no with_time(state, time): define it to stagger its episodes "
                             f"(docs/envs.md)")
        return state.replace(env_state=inner(state.env_state, time))

    def step_env(self, key, state, action, params):  # pragma: no cover - use step()
        raise NotImplementedError("EpisodeStats only supports the auto-resetting step()")


def without_stats(env: Any) -> Any:
    """The env inside an ``EpisodeStats`` wrapper, or ``env`` itself. (Not ``env.unwrapped``: an adapter's
    ``unwrapped`` is the foreign env it wraps, e.g. the gymnax or Brax env, which is not of the contract.)"""
    return env._env if isinstance(env, EpisodeStats) else env
