"""A small env of the contract for the evaluation and episode-start tests: a 1-D walk whose step costs 1 while the
walker is beyond |x| > 0.5 (a per-step cost, as the velocity tasks') and which ends unsafe with probability
``risk`` on every step beyond |x| > 1.5 (an unsafe end, as the paper's tasks'), truncated at 12 steps."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax.core import Box, Env

MAX_STEPS = 12


@struct.dataclass
class WalkParams:
    drift: jax.Array
    risk: jax.Array


@struct.dataclass
class WalkState:
    x: jax.Array
    time: jax.Array


class Walk(Env):
    max_steps = MAX_STEPS

    @property
    def default_params(self) -> WalkParams:
        return WalkParams(drift=jnp.asarray(0.3, jnp.float32), risk=jnp.asarray(0.2, jnp.float32))

    def observation_space(self, params):
        return Box(low=jnp.full((1,), -3.0), high=jnp.full((1,), 3.0), shape=(1,))

    def action_space(self, params):
        return Box(low=jnp.full((1,), -1.0), high=jnp.full((1,), 1.0), shape=(1,))

    def reset_env(self, key, params):
        x = jax.random.uniform(key, (), minval=-0.5, maxval=0.5)
        return x[None], WalkState(x=x, time=jnp.zeros((), jnp.int32))

    def step_env(self, key, state, action, params):
        k_noise, k_fall = jax.random.split(key)
        a = jnp.clip(action[0], -1.0, 1.0)
        x = jnp.clip(state.x + params.drift + 0.5 * a + 0.2 * jax.random.normal(k_noise), -3.0, 3.0)
        unsafe = (jnp.abs(x) > 1.5) & (jax.random.uniform(k_fall) < params.risk)
        time = state.time + 1
        truncated = (time >= MAX_STEPS) & ~unsafe
        cost = (jnp.abs(x) > 0.5).astype(jnp.float32)
        info = {"terminated": unsafe, "truncated": truncated, "unsafe": unsafe, "goal": jnp.zeros((), bool)}
        return x[None], WalkState(x=x, time=time), -jnp.abs(x), cost, unsafe | truncated, info
