"""Section ``env``: raw environment throughput.

Raw environment throughput. For each env and each number of vmapped envs ``N``, one jitted function
runs ``jax.lax.scan`` over ``T`` steps of ``jax.vmap(env.step)`` (auto-reset included) with actions drawn
uniformly from the action box inside the scan; the per-step key splitting and action sampling are part of
the measured work, as they are in a real rollout. Reported: ``compile_s``, ``first_call_s`` (the first
execution, with its one-off warm-up), ``steady_s`` and ``steps_per_s = N * T / steady_s``, the memory
fields. ``T`` is ``num_steps``, capped so that ``N * T <= max_env_steps`` (at least ``min_steps``), which
keeps the 65,536-env row short on a CPU; the table reports the ``T`` used.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp

import envs_jax
from mcpo_jax.bench import machine
from mcpo_jax.bench.machine import device_description, log, peak_device_mib, peak_rss_mib, steady

DEFAULT_NUM_ENVS = (1, 16, 256, 4096, 65536)


def make_env_scan(env: envs_jax.Env, params: Any, num_envs: int, num_steps: int) -> Callable[[jax.Array], Any]:
    """``run(key)``: reset ``num_envs`` envs, then scan ``num_steps`` vmapped auto-resetting steps under
    uniform random actions (over the box, or the ``n`` actions of a ``Discrete`` space). Returns the final
    states, the sum of rewards and the number of episode ends, so that the work of every step is live (the
    cost is a function of ``done``, the observation is the state)."""
    space = env.action_space(params)
    v_reset = jax.vmap(env.reset, in_axes=(0, None))
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def run(key: jax.Array) -> Any:
        k_reset, k_run = jax.random.split(key)
        _, state = v_reset(jax.random.split(k_reset, num_envs), params)

        def body(carry: Any, k: jax.Array) -> tuple[Any, None]:
            state, reward_sum, ends = carry
            k_act, k_step = jax.random.split(k)
            if isinstance(space, envs_jax.Discrete):
                action = jax.random.randint(k_act, (num_envs,), 0, space.n, dtype=jnp.int32)
            else:
                action = jax.random.uniform(k_act, (num_envs, *space.shape), minval=space.low, maxval=space.high)
            _, state, reward, _, done, _ = v_step(jax.random.split(k_step, num_envs), state, action, params)
            return (state, reward_sum + jnp.sum(reward), ends + jnp.sum(done)), None

        init = (state, jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32))
        (state, reward_sum, ends), _ = jax.lax.scan(body, init, jax.random.split(k_run, num_steps))
        return state, reward_sum, ends

    return run


def steps_for(num_envs: int, num_steps: int, max_env_steps: int, min_steps: int) -> int:
    """Scan length for ``num_envs``: ``num_steps`` capped so ``num_envs * T <= max_env_steps``, but at
    least ``min(min_steps, num_steps)`` (and at least 1)."""
    capped = min(int(num_steps), int(max_env_steps) // int(num_envs))
    return max(capped, min(int(min_steps), int(num_steps)), 1)


def bench_env(env_name: str, num_envs_list: Sequence[int] = DEFAULT_NUM_ENVS, num_steps: int = 1000, *,
              max_env_steps: int = 2**24, min_steps: int = 16, repeats: int = 3, seed: int = 0,
              progress: bool = False, **overrides: Any) -> list[dict[str, Any]]:
    """Raw env steps/s for each number of vmapped envs; one row (dict) per entry of ``num_envs_list``.

    ``overrides`` go to ``envs_jax.make``. See the module docstring for what each field measures.
    ``progress`` prints one line per finished row to stderr.
    """
    env, params = envs_jax.make(env_name, **overrides)
    rows = []
    for n in num_envs_list:
        n = int(n)
        if n < 1:
            raise ValueError(f"num_envs must be >= 1, got {n}")
        steps = steps_for(n, num_steps, max_env_steps, min_steps)
        key = jax.random.key(seed)
        t0 = time.perf_counter()
        lowered = jax.jit(make_env_scan(env, params, n, steps)).lower(key)
        t1 = time.perf_counter()
        compiled = lowered.compile(machine.COMPILER_OPTIONS)
        t2 = time.perf_counter()
        call_keys = iter([jax.random.fold_in(key, i) for i in range(repeats + 1)])
        first, steady_s = steady(lambda c=compiled, ks=call_keys: c(next(ks)), repeats)
        rows.append({
            "env": env_name, "num_envs": n, "num_steps": steps, "env_steps": n * steps, "lower_s": t1 - t0,
            "compile_s": t2 - t0, "first_call_s": first, "steady_s": steady_s, "steps_per_s": n * steps / steady_s,
            "peak_rss_mib": peak_rss_mib(), "peak_device_mib": peak_device_mib(), "device": device_description(),
        })
        del compiled, lowered
        if progress:
            r = rows[-1]
            log(f"env {env_name} envs={n} steps={steps} compile={r['compile_s']:.2f}s "
                 f"steady={r['steady_s']:.4f}s {r['steps_per_s']:,.0f} steps/s")
    return rows





# ----------------------------------------------------------------------------------------------
# Section: matmul
