"""Section ``matmul``: this machine's float32 matrix-product speed.

This machine's float32 matrix-product speed, the yardstick of the FLOP/s figures: for each shape
``[m, k] @ [k, n]`` of :data:`MATMUL_SHAPES` (2048^3; 50000x64 @ 64x32, a layer of the policy on a
paper-size batch; 3125x64 @ 64x32, one value-fit minibatch) one jitted program runs ``inner`` products
in a ``lax.fori_loop``, each on a right-hand side shifted by the loop index (so XLA cannot hoist it) and
summed into an accumulator; ``inner`` is chosen so that one call does about 4 GFLOP, which makes the call
overhead negligible for the small shapes. ``gflops = 2 m n k * inner / steady_s / 1e9`` (the hand count;
the shift and the sum add ``(k + m) n`` per product, under 1 % here). The 2048^3 figure is the peak
(``peak_gflops``) the train section compares with; when ``train`` is asked without ``matmul`` that shape
alone is measured for it (reported with the train rows). ``matmul`` runs before ``train`` when both are
asked; the other sections run in the order given.
"""

from __future__ import annotations

import math
import time
from typing import Any

import jax
import jax.numpy as jnp

from mcpo_jax.bench import machine
from mcpo_jax.bench.machine import device_description, steady

#: ``(m, k, n)`` of the matmul section; the first is the peak the train section compares with.
MATMUL_SHAPES: tuple[tuple[int, int, int], ...] = ((2048, 2048, 2048), (50000, 64, 32), (3125, 64, 32))
PEAK_SHAPE = MATMUL_SHAPES[0]
#: FLOPs one timed matmul call aims at (``inner`` products per call).
MATMUL_TARGET_FLOPS = 4e9


def bench_matmul(m: int, k: int, n: int, *, repeats: int = 3, seed: int = 0,
                 target_flops: float = MATMUL_TARGET_FLOPS) -> dict[str, Any]:
    """Float32 ``[m, k] @ [k, n]`` speed (module docstring): ``inner`` products per jitted call."""
    inner = max(1, math.ceil(target_flops / (2.0 * m * n * k)))
    kx, kw = jax.random.split(jax.random.PRNGKey(seed))
    x = jax.random.normal(kx, (m, k), jnp.float32)
    w = jax.random.normal(kw, (k, n), jnp.float32)

    def products(x: jax.Array, w: jax.Array) -> jax.Array:
        def body(i: jax.Array, acc: jax.Array) -> jax.Array:
            return acc + x @ (w + i.astype(jnp.float32))

        return jax.lax.fori_loop(0, inner, body, jnp.zeros((m, n), jnp.float32))

    t0 = time.perf_counter()
    compiled = jax.jit(products).lower(x, w).compile(machine.COMPILER_OPTIONS)
    compile_s = time.perf_counter() - t0
    first, steady_s = steady(lambda: compiled(x, w), repeats)
    flops = 2.0 * m * n * k * inner
    return {"shape": f"{m}x{k} @ {k}x{n}", "m": m, "k": k, "n": n, "inner": inner, "flops_per_call": flops,
            "compile_s": compile_s, "first_call_s": first, "steady_s": steady_s, "gflops": flops / steady_s / 1e9,
            "device": device_description()}
