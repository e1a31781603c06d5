"""Benchmarks: :func:`run_benchmarks` runs the sections named in ``what`` (:data:`SECTIONS`).

``mcpo bench`` (``mcpo_jax.cli``) and ``scripts/benchmark.py`` parse the command line and call
:func:`run_benchmarks`; this module has no argument parser. Every argument is validated first (a bad one
raises ``ValueError`` naming it and the allowed values, before anything compiles). Each section's Markdown
table goes to stdout and everything to the JSON file ``out``, written atomically
(``checkpoint.atomic_write_text``), with the machine (platform, device, jax/jaxlib/flax/optax versions and
the git commit of the package's folder, or ``None``).

Common fields
-------------
* ``compile_s``: ``jit(...).lower(...)`` plus ``.compile()``, timed apart from any execution.
* Steady times: the median over ``repeats`` executions after a first, warm-up one, each waited for with
  ``block_until_ready``.
* ``peak_rss_mib``: ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` (KiB on Linux) after the row, the
  process's high-water mark so far (it never goes down, so it bounds the row's peak from above);
  ``peak_device_mib``: ``device.memory_stats()["peak_bytes_in_use"]`` where the backend reports it (GPU),
  else ``None``.

Sections
--------
``env``
    Raw environment throughput. For each env and each number of vmapped envs ``N``, one jitted function
    runs ``jax.lax.scan`` over ``T`` steps of ``jax.vmap(env.step)`` (auto-reset included) with actions drawn
    uniformly from the action box inside the scan; the per-step key splitting and action sampling are part of
    the measured work, as they are in a real rollout. Reported: ``compile_s``, ``first_call_s`` (the first
    execution, with its one-off warm-up), ``steady_s`` and ``steps_per_s = N * T / steady_s``, the memory
    fields. ``T`` is ``num_steps``, capped so that ``N * T <= max_env_steps`` (at least ``min_steps``), which
    keeps the 65,536-env row short on a CPU; the table reports the ``T`` used.

``matmul``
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

``train``
    Training throughput per algorithm x seed count x host-device count at paper settings (``train_envs`` x
    ``train_steps`` env steps per seed and iteration, everything else the ``Config`` defaults) on
    ``envs[0]``. A chunk of ``iterations`` updates (``update.run_updates`` from a fresh ``update.init``) is
    compiled with ``devices.compile_rows`` over the seeds, as the runner does: ``compile_s``; ``iter_s`` is the
    median over ``repeats`` executions of the chunk (all from the same initial state) divided by
    ``iterations``; ``steps_per_s = seeds * batch / iter_s``; ``ls_candidates``: the line-search candidates
    evaluated per iteration and seed (mean over the chunk, :func:`line_search_evaluations`). A row with
    ``n > 1`` host devices runs in a subprocess whose ``XLA_FLAGS`` has ``devices.host_device_flags(..., n)``
    and ``JAX_PLATFORMS=cpu`` (XLA reads the flag when it starts); rows whose seed count ``n`` does not divide
    are skipped.

    With ``phases`` (one device only), each phase of Algorithm 1 is jitted and mapped over the seeds
    (``devices.map_rows``, as the runner runs them) on its own, as ``mcpo_jax.update``'s functions, on the
    inputs the previous phase produced (computed once, from the same initial state): ``collect``;
    ``estimate``; ``surrogate_gradients`` (``policy_batch`` included);
    ``conjugate_gradient`` (H^-1 g and H^-1 b: two ``conjugate_gradient`` solves on one ``fisher_product``);
    ``line_search`` (``trust_region.cpo_direction``, the finiteness guard and ``update.line_search``, as
    ``update.policy_step`` does); ``fit_values``. Each phase reports ``s`` (steady time for all seeds),
    ``flops`` and ``transcendentals`` (corrected as below; the raw XLA counts are ``xla_flops`` and
    ``xla_transcendentals``), ``gflops = flops / s / 1e9`` and ``peak_share = gflops / peak_gflops``.
    The row adds ``update_flops`` (the sum of the phases), ``update_gflops = update_flops / iter_s / 1e9``
    (at the fused update's measured time) and ``update_peak_share``.

``sweep``
    Throughput of one sharded sweep program: ``runner.run`` over the grid of :data:`SWEEP_BENCH` (the paper's
    unsafe rewards, 6 points x 2 seeds, reduced sizes) on ``envs[0]``, in a subprocess with 1 and with 2
    forced host devices (plus the default devices where the default backend is not the CPU): the first run
    compiles; ``run_s`` is the median of ``repeats`` further runs' ``timing["run_s"]`` (training chunks
    only: init, compilation and evaluation excluded), ``steps_per_s = env_steps / run_s`` counting every
    point and seed.

``distributed``
    One process with 2 host devices against 2 processes (``jax.distributed`` on 127.0.0.1, gloo) with 1 device
    each: the same 2 devices in all (and a row's bits do not depend on the layout). Per algorithm of ``algos``,
    in the order 1, 2, 2, 1 processes (:data:`DISTRIBUTED_ORDER`, so that a load that drifts weighs on both
    setups alike), at ``train_envs`` x ``train_steps`` env steps per seed and iteration (paper: 500 x 100) and
    the largest seed count of ``seeds`` (default 10), one ``runner.run`` of ``2 + repeats`` iterations with
    ``chunk=1`` in fresh subprocesses (``JAX_PLATFORMS=cpu``, no compilation cache): ``compile_s`` (the
    slowest process's), ``iter_s`` (the slowest process's median of the chunks after the first: the update
    plus the gather of the chunk's metrics to every process, which is what a multi-process run adds),
    ``steps_per_s = seeds * batch / iter_s``, and ``vs_one_process`` (this row's ``steps_per_s`` over the mean
    of the one-process rows'). Every process's final parameters are compared with the first row's
    (``same_bits``); ``distributed_summary`` averages each setup's rows. The 2048^3 matmul (``peak_gflops``)
    is measured in this process before and after the section (``matmul_before_gflops``,
    ``matmul_after_gflops``): a drop means the machine was busy with something else.

FLOP counts
-----------
XLA's ``compiled.cost_analysis()`` (a dict, or a list of one dict per program in some jax versions: the
entries are summed) counts the body of a ``while`` loop once, whatever its trip count, and a ``conditional``
as its most expensive branch (both checked on this jax). Every ``lax.scan`` (``fori_loop`` with static
bounds is a scan) lowers to such a loop, so :func:`corrected_cost` walks the phase's jaxpr and, for a loop
of ``L`` trips whose body XLA counts ``c`` times (``c = 1``; with ``unroll = u < L``, ``u + L mod u``; fully
unrolled, ``L``), adds ``(L - c) * X(body) + L * E(body)``, where ``X(body)`` is XLA's count of the body
compiled alone (the body's jaxpr, lowered on its own) and ``E(body)`` the same correction applied inside
the body (nested loops). For a ``cond`` it replaces XLA's ``max_i X(branch_i)`` by ``max_i T(branch_i)``
(every optional branch taken) or ``min_i T(branch_i)`` (none taken), ``T = X + E``; calls (``jit``,
``custom_jvp``, ``custom_vmap``, ...) are recursed into. ``while`` loops of unknown trip count are counted
once and listed in ``uncorrected``. The body compiled alone keeps all it returns, so work XLA would drop or
hoist out of the loop in context is counted at every trip (a small overcount, if any).
``tests/run/test_bench.py`` checks the correction against hand counts (a scan of ``L`` matrix products
counts ``2 m n k L``; nested, unrolled and vmapped loops; the value fit's Adam steps) and the phases'
sum against the corrected count of the whole ``update.update`` compiled as one program (within 5 %).

Per phase, what the correction multiplies (``S`` seeds, mapped: the outermost loop, ``S`` trips, everywhere):

* ``collect``: the rollout scan, ``num_steps`` trips of one step of all envs (policy forward pass, sampling,
  env step with auto-reset).
* ``estimate``: the reverse scans of GAE (reward, masked, cost) and of the n-step head targets, ``num_steps``
  trips each; the forward passes of the value models are outside loops. The bootstrap's overflow fallback
  (``run_if``, a full second pass of the value models) is counted as not taken (``min``): its buffer holds
  every truncation when the env's time limit is static, as here.
* ``surrogate_gradients``: no loop (one forward pass, the shared backward pass, the weighted sums), XLA's
  count as it is.
* ``conjugate_gradient``: the linearisation of the policy on the Fisher samples once, then two
  ``fori_loop`` scans of ``cg_iters`` trips of one Fisher-vector product (linear forward, transposed pass)
  plus the CG vector updates.
* ``line_search``: the candidates are vmapped and each candidate's ``blocked_sum`` is a scan of
  ``ceil(batch / eval_block)`` blocks of forward passes; the stages after the first are ``run_if`` conds.
  The phase is counted twice: with no optional stage taken (``flops_min``, the first stage's candidates)
  and with all taken (``flops_all_candidates``, ``line_search_steps`` candidates); since a stage costs in
  proportion to its candidates, ``flops = flops_min + (flops_all_candidates - flops_min) * (cand - first) /
  (line_search_steps - first)`` with ``cand`` the candidates this phase evaluated per seed (``candidates``, the
  mean over the seeds) and ``first`` the first stage's size; transcendentals alike.
* ``fit_values``: the permutations (sorts) once, then the epoch scan (``value_epochs`` trips) of the
  minibatch scan (``value_minibatches`` trips) of one gather and one Adam step of both value models:
  ``epochs x minibatches`` Adam steps.
"""

from __future__ import annotations

import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import envs_jax
from mcpo_jax import devices as devices_lib
from mcpo_jax import flops, trust_region
from mcpo_jax import update as upd
from mcpo_jax.checkpoint import atomic_write_text
from mcpo_jax.config import ALGOS, Config
from mcpo_jax.runner import run as runner_run
from mcpo_jax.runner import seed_keys

SECTIONS = ("env", "train", "sweep", "matmul", "distributed")
DEFAULT_NUM_ENVS = (1, 16, 256, 4096, 65536)
#: ``(m, k, n)`` of the matmul section; the first is the peak the train section compares with.
MATMUL_SHAPES: tuple[tuple[int, int, int], ...] = ((2048, 2048, 2048), (50000, 64, 32), (3125, 64, 32))
PEAK_SHAPE = MATMUL_SHAPES[0]
#: FLOPs one timed matmul call aims at (``inner`` products per call).
MATMUL_TARGET_FLOPS = 4e9
#: Updates per compiled chunk in the train section.
TRAIN_ITERATIONS = 2
#: XLA compiler options of every program this module compiles in its own process (``None``: XLA's defaults).
#: The tests turn the backend optimisation off (``{"xla_backend_optimization_level": 0}``) to compile faster;
#: that changes run times, not the FLOP counts.
COMPILER_OPTIONS: dict[str, Any] | None = None
PHASES = ("collect", "estimate", "surrogate_gradients", "conjugate_gradient", "line_search", "fit_values")


# ----------------------------------------------------------------------------------------------
# Helpers


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far, in MiB (``ru_maxrss``: KiB on Linux, bytes on macOS)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0


def peak_device_mib(device: jax.Device | None = None) -> float | None:
    """Peak bytes in use on ``device`` (default: the first device) in MiB, or ``None`` if not reported."""
    device = device or jax.devices()[0]
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - backends without memory stats raise various errors
        return None
    if not stats or "peak_bytes_in_use" not in stats:
        return None
    return stats["peak_bytes_in_use"] / 2**20


def device_description() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', d.platform)} x{jax.device_count()}"


def git_commit() -> str | None:
    """``git rev-parse HEAD`` in the package's folder, or ``None`` (no git, not a checkout)."""
    try:
        proc = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                              capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    commit = proc.stdout.strip()
    return commit if proc.returncode == 0 and commit else None


def _version(module: str) -> str | None:
    try:
        return __import__(module).__version__
    except (ImportError, AttributeError):
        return None


def machine_info() -> dict[str, Any]:
    """Where the numbers were measured: platform, device, library versions, git commit."""
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor() or None,
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "host": platform.node(),
        "backend": jax.default_backend(),
        "device": device_description(),
        "jax": jax.__version__,
        "jaxlib": _version("jaxlib"),
        "flax": _version("flax"),
        "optax": _version("optax"),
        "git_commit": git_commit(),
    }


def write_json_atomic(path: str | os.PathLike, payload: Any) -> None:
    """Write ``payload`` as JSON to ``path`` atomically (``checkpoint.atomic_write_text``)."""
    atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=False) + "\n")


def markdown_table(rows: Sequence[dict[str, Any]], columns: Sequence[tuple[str, str, str]]) -> str:
    """``columns``: (key, header, format spec). ``None`` values print as ``-``."""
    head = "| " + " | ".join(h for _, h, _ in columns) + " |"
    sep = "|" + "|".join("---:" if spec else "---" for _, _, spec in columns) + "|"
    lines = [head, sep]
    for row in rows:
        cells = []
        for key, _, spec in columns:
            v = row.get(key)
            cells.append("-" if v is None else format(v, spec) if spec else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _steady(fn: Callable[[], Any], repeats: int) -> tuple[float, float]:
    """(first call, median of ``repeats`` further calls) of ``fn()``, each blocked until ready."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times)


def _log(msg: str) -> None:
    print(f"[bench] {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------
# Section: env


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
        compiled = lowered.compile(COMPILER_OPTIONS)
        t2 = time.perf_counter()
        call_keys = iter([jax.random.fold_in(key, i) for i in range(repeats + 1)])
        first, steady = _steady(lambda c=compiled, ks=call_keys: c(next(ks)), repeats)
        rows.append({
            "env": env_name, "num_envs": n, "num_steps": steps, "env_steps": n * steps, "lower_s": t1 - t0,
            "compile_s": t2 - t0, "first_call_s": first, "steady_s": steady, "steps_per_s": n * steps / steady,
            "peak_rss_mib": peak_rss_mib(), "peak_device_mib": peak_device_mib(), "device": device_description(),
        })
        del compiled, lowered
        if progress:
            r = rows[-1]
            _log(f"env {env_name} envs={n} steps={steps} compile={r['compile_s']:.2f}s "
                 f"steady={r['steady_s']:.4f}s {r['steps_per_s']:,.0f} steps/s")
    return rows


ENV_COLUMNS = (
    ("env", "env", ""),
    ("num_envs", "envs", "d"),
    ("num_steps", "steps", "d"),
    ("compile_s", "compile s", ".2f"),
    ("first_call_s", "first call s", ".3f"),
    ("steady_s", "steady s", ".4f"),
    ("steps_per_s", "env steps/s", ",.0f"),
    ("peak_rss_mib", "peak RSS MiB", ".0f"),
    ("peak_device_mib", "peak device MiB", ".0f"),
)


# ----------------------------------------------------------------------------------------------
# Section: matmul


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
    compiled = jax.jit(products).lower(x, w).compile(COMPILER_OPTIONS)
    compile_s = time.perf_counter() - t0
    first, steady = _steady(lambda: compiled(x, w), repeats)
    flops = 2.0 * m * n * k * inner
    return {"shape": f"{m}x{k} @ {k}x{n}", "m": m, "k": k, "n": n, "inner": inner, "flops_per_call": flops,
            "compile_s": compile_s, "first_call_s": first, "steady_s": steady, "gflops": flops / steady / 1e9,
            "device": device_description()}


MATMUL_COLUMNS = (
    ("shape", "shape", ""),
    ("inner", "products / call", "d"),
    ("steady_s", "steady s", ".4f"),
    ("gflops", "GFLOP/s", ".1f"),
)


# ----------------------------------------------------------------------------------------------
# Section: train


def line_search_evaluations(step_frac: Any, accepted: Any, num_steps: int,
                            first: int = trust_region.FIRST_STAGE, decay: float = 0.8) -> float:
    """Candidates the staged line search evaluated per iteration and seed (mean), from the metrics
    ``[seeds, iters]`` (or ``[seeds]``): a seed evaluates the stages up to the one holding its accepted candidate
    (all of them when none passed). Each seed runs its own line search (the runner maps over the seeds), so
    every seed evaluates only what it needs."""
    frac = np.asarray(step_frac, np.float64)
    ok = np.asarray(accepted) > 0
    j = np.where(ok, np.rint(np.log(np.where(ok, frac, 1.0)) / np.log(decay)), num_steps - 1).astype(int)
    bounds = np.asarray(trust_region.line_search_stages(num_steps, first))
    evaluated = bounds[np.searchsorted(bounds, np.clip(j, 0, num_steps - 1), side="right")]
    return float(evaluated.mean())


def phase_functions(static: upd.Static, hp: Any, env_params: Any) -> dict[str, Callable[..., Any]]:
    """The phases of one update (``update.update``), one seed each, as ``mcpo_jax.update``'s functions."""

    def collect(policy_params: Any, carry: Any, key: jax.Array) -> Any:
        return upd.collect(static, policy_params, carry, env_params, key)

    def estimate(state: upd.TrainState, batch: Any, stats: Any) -> upd.Estimates:
        return upd.estimate(static, hp, state, batch, stats)

    def surrogate_gradients(policy_params: Any, est: upd.Estimates) -> Any:
        pb = upd.policy_batch(static, policy_params, est)
        g, b, surr_k = upd.surrogate_gradients(static, policy_params, pb)
        return pb, g, b, surr_k

    def conjugate_gradient(policy_params: Any, pb: upd.PolicyBatch, g: jax.Array, b: jax.Array) -> Any:
        fvp = upd.fisher_product(static, policy_params, pb, hp.cg_damping)
        return upd.conjugate_gradient(static, fvp, g), upd.conjugate_gradient(static, fvp, b)

    def line_search(policy_params: Any, pb: upd.PolicyBatch, g: jax.Array, b: jax.Array, hinv_g: jax.Array,
                    hinv_b: jax.Array, surr_k: jax.Array, c: jax.Array) -> Any:
        x, info = trust_region.cpo_direction(hinv_g, hinv_b, g @ hinv_g, g @ hinv_b, b @ hinv_b, c, hp.kl_step)
        finite = upd.all_finite((g, b, hinv_g, hinv_b, x, c, info["lam"], info["nu"]))
        return upd.line_search(static, hp, policy_params, pb, jnp.where(finite, x, 0.0),
                               dict(info, finite=finite), surr_k, c)

    def fit_values(state: upd.TrainState, est: upd.Estimates, key: jax.Array) -> Any:
        return upd.fit_values(static, hp, state, est, key)

    return {"collect": collect, "estimate": estimate, "surrogate_gradients": surrogate_gradients,
            "conjugate_gradient": conjugate_gradient, "line_search": line_search, "fit_values": fit_values}


def bench_phases(static: upd.Static, hp: Any, env_params: Any, state: upd.TrainState, repeats: int,
                 peak_gflops: float | None, cache: dict[str, flops.Cost] | None = None) -> list[dict[str, Any]]:
    """Time and count each phase of one update (module docstring), mapped over the seeds of ``state``, one
    row per phase (:data:`PHASES`). ``cache``: loop-body counts shared with other calls
    (:func:`jaxpr_xla_cost`)."""
    config = static.config
    fns = phase_functions(static, hp, env_params)
    rows: list[dict[str, Any]] = []
    programs: dict[str, Any] = {}

    def phase(name: str, *args: Any, conds: str = "max") -> Any:
        fn = devices_lib.map_rows(fns[name])  # one seed after another, as the runner runs them
        t0 = time.perf_counter()
        traced = jax.jit(fn).trace(*args)
        compiled = traced.lower().compile(COMPILER_OPTIONS)
        compile_s = time.perf_counter() - t0
        out = jax.block_until_ready(compiled(*args))
        _, s = _steady(lambda: compiled(*args), repeats)
        cost = flops.corrected_cost(fn, *args, conds=conds, compiled=compiled, traced=traced, cache=cache,
                                    options=COMPILER_OPTIONS)
        programs[name] = (traced, compiled)
        rows.append({"phase": name, "compile_s": compile_s, "s": s, **cost})
        return out

    keys = jax.vmap(lambda k: jax.random.split(k, 3))(state.key)  # the keys update.update draws
    k_roll, k_fit = keys[:, 1], keys[:, 2]
    policy_params = state.params["policy"]
    _, batch, stats = phase("collect", policy_params, state.env, k_roll)
    est = phase("estimate", state, batch, stats, conds="min")
    pb, g, b, surr_k = phase("surrogate_gradients", policy_params, est)
    hinv_g, hinv_b = phase("conjugate_gradient", policy_params, pb, g, b)
    ls_args = (policy_params, pb, g, b, hinv_g, hinv_b, surr_k, est.c)
    _, info = phase("line_search", *ls_args, conds="max")
    phase("fit_values", state, est, k_fit)

    # The line search: interpolate between no optional stage and all of them by the candidates evaluated.
    ls = rows[PHASES.index("line_search")]
    traced, compiled = programs["line_search"]
    low = flops.corrected_cost(fns["line_search"], conds="min", compiled=compiled, traced=traced, cache=cache,
                              options=COMPILER_OPTIONS)
    steps = config.line_search_steps
    first = min(trust_region.FIRST_STAGE, steps)
    cand = line_search_evaluations(info["step_frac"], info["accepted"], steps)
    frac = (cand - first) / (steps - first) if steps > first else 1.0
    ls.update(candidates=cand, flops_all_candidates=ls["flops"], flops_min=low["flops"],
              transcendentals_all_candidates=ls["transcendentals"], transcendentals_min=low["transcendentals"],
              flops=low["flops"] + frac * (ls["flops"] - low["flops"]),
              transcendentals=low["transcendentals"] + frac * (ls["transcendentals"] - low["transcendentals"]))
    for row in rows:
        row["gflops"] = row["flops"] / row["s"] / 1e9
        row["peak_share"] = row["gflops"] / peak_gflops if peak_gflops else None
    return rows


def bench_train(algo: str, env_name: str, seeds: int, *, num_envs: int = 500, num_steps: int = 100,
                iterations: int = TRAIN_ITERATIONS, repeats: int = 2, phases: bool = True, devices: int = 1,
                peak_gflops: float | None = None) -> dict[str, Any]:
    """Training throughput of ``seeds`` seeds split over ``devices`` of ``jax.devices()`` (module docstring);
    with ``phases`` and one device, the phases' times and FLOPs too (``peak_gflops``: the matmul peak)."""
    env, env_params = envs_jax.make(env_name)
    config = Config(algo=algo, num_envs=num_envs, num_steps=num_steps)
    static = upd.make_static(config, env, env_params)
    hp = config.hyperparams()
    devs = devices_lib.select_devices(devices, seeds)
    lay = devices_lib.layout(devs, seeds)
    keys = devices_lib.put(lay, np.asarray(seed_keys(seeds)))
    state = devices_lib.compile_rows(lay, lambda k: upd.init(static, k, hp, env_params), keys)(keys)
    t0 = time.perf_counter()
    compiled = devices_lib.compile_rows(lay, lambda s: upd.run_updates(static, hp, env_params, s, iterations), state,
                                        options=COMPILER_OPTIONS)
    compile_s = time.perf_counter() - t0
    _, metrics = zip(*jax.block_until_ready(compiled(state)), strict=True)
    metrics = devices_lib.to_host(lay, metrics)
    _, chunk_s = _steady(lambda: compiled(state), repeats)
    iter_s = chunk_s / iterations
    row: dict[str, Any] = {
        "algo": algo, "env": env_name, "seeds": seeds, "devices": len(devs), "num_envs": num_envs,
        "num_steps": num_steps, "batch": config.batch_size, "iterations": iterations,
        "value_fit": f"{config.value_epochs}x{config.value_minibatches}", "cg_iters": config.cg_iters,
        "line_search_steps": config.line_search_steps, "eval_block": config.eval_block, "compile_s": compile_s,
        "iter_s": iter_s, "steps_per_s": seeds * config.batch_size / iter_s,
        "ls_candidates": line_search_evaluations(metrics["step_frac"], metrics["accepted"],
                                                 config.line_search_steps),
        "peak_rss_mib": peak_rss_mib(), "peak_device_mib": peak_device_mib(), "device": device_description(),
        "peak_gflops": peak_gflops, "phases": None, "phases_s": None, "update_flops": None,
        "update_transcendentals": None, "update_gflops": None, "update_peak_share": None,
    }
    if phases and len(devs) == 1:
        rows = bench_phases(static, hp, env_params, state[0], repeats, peak_gflops)
        total = sum((flops.Cost(r["flops"], r["transcendentals"]) for r in rows), flops.ZERO)
        row.update(phases=rows, phases_s=sum(r["s"] for r in rows), update_flops=total.flops,
                   update_transcendentals=total.transcendentals, update_gflops=total.flops / iter_s / 1e9,
                   update_peak_share=total.flops / iter_s / 1e9 / peak_gflops if peak_gflops else None,
                   **{f"{r['phase']}_s": r["s"] for r in rows})
        row["peak_rss_mib"] = peak_rss_mib()
    return row


TRAIN_COLUMNS = (
    ("algo", "algo", ""),
    ("env", "env", ""),
    ("seeds", "seeds", "d"),
    ("devices", "devices", "d"),
    ("value_fit", "value fit", ""),
    ("compile_s", "compile s", ".1f"),
    ("iter_s", "s / iteration", ".3f"),
    ("steps_per_s", "env steps/s", ",.0f"),
    ("ls_candidates", "LS candidates", ".1f"),
    ("collect_s", "collect s", ".3f"),
    ("estimate_s", "estimate s", ".3f"),
    ("surrogate_gradients_s", "g, b s", ".3f"),
    ("conjugate_gradient_s", "H^-1 g, H^-1 b s", ".3f"),
    ("line_search_s", "direction, line search s", ".3f"),
    ("fit_values_s", "value fits s", ".3f"),
    ("update_flops", "update GFLOP", ".3g"),
    ("update_gflops", "update GFLOP/s", ".1f"),
    ("update_peak_share", "share of peak", ".1%"),
    ("peak_rss_mib", "peak RSS MiB", ".0f"),
)

PHASE_COLUMNS = (
    ("algo", "algo", ""),
    ("seeds", "seeds", "d"),
    ("phase", "phase", ""),
    ("s", "s", ".4f"),
    ("gflop", "GFLOP", ".4g"),
    ("xla_gflop", "XLA GFLOP (loops once)", ".4g"),
    ("gtrans", "G transcendentals", ".4g"),
    ("gflops", "GFLOP/s", ".2f"),
    ("peak_share", "share of peak", ".1%"),
    ("loops", "loops corrected", ""),
)


def phase_table_rows(train_rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One table row per train row with phases and phase (GFLOP for the table)."""
    out = []
    for row in train_rows:
        for p in row.get("phases") or ():
            out.append({"algo": row["algo"], "seeds": row["seeds"], **p, "gflop": p["flops"] / 1e9,
                        "xla_gflop": p["xla_flops"] / 1e9, "gtrans": p["transcendentals"] / 1e9,
                        "loops": ", ".join(p["loops"]) or "-"})
    return out


# ----------------------------------------------------------------------------------------------
# Subprocesses with forced host devices


def _subprocess_row(func: str, kwargs: dict[str, Any], host_devices: int | None) -> dict[str, Any]:
    """``func(**kwargs)`` of this module in a fresh interpreter: with ``host_devices`` the CPU platform is
    forced to that many devices (XLA reads the flag when jax starts, hence the subprocess); ``None`` keeps
    the default platform and all its devices."""
    env = dict(os.environ)
    if host_devices is not None:
        env["XLA_FLAGS"] = devices_lib.host_device_flags(env.get("XLA_FLAGS", ""), host_devices)
        env["JAX_PLATFORMS"] = "cpu"
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
    code = ("import json, sys; from mcpo_jax import bench; "
            f"print('BENCH_ROW ' + json.dumps(bench.{func}(**json.loads(sys.argv[1]))))")
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(kwargs)], env=env, capture_output=True,
                          text=True, check=False)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("BENCH_ROW ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"{func} benchmark subprocess failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][len("BENCH_ROW "):])


# ----------------------------------------------------------------------------------------------
# Section: sweep

#: A small sweep of the paper's unsafe rewards (6 points x 2 seeds = 12 rows: no padding on 1, 2, 3, 4 or 6
#: devices) at reduced sizes, so that each subprocess compiles and runs in about a minute on a CPU.
SWEEP_BENCH: dict[str, Any] = dict(algo="mcpo", unsafe_rewards=(0.0, -10.0, -100.0, -500.0, -1000.0, -5000.0),
                                   seeds=2, num_envs=64, num_steps=50, iterations=3, eval_episodes=16,
                                   host_devices=(1, 2),
                                   config=dict(n_heads=8, value_epochs=2, value_minibatches=4, cg_iters=5,
                                               line_search_steps=5))


def sweep_throughput(spec: dict[str, Any]) -> dict[str, Any]:
    """In this process: one ``runner.run`` over ``spec``'s grid on all devices (it compiles), then
    ``spec["repeats"]`` more of the same; ``steps_per_s`` counts the env steps of every point and seed of the
    training chunks (init, compilation and evaluation excluded), median over the repeats.

    Each ``runner.run`` builds its programs anew; so that the repeats load them instead of compiling again,
    JAX's persistent compilation cache is turned on in a temporary folder unless one is configured already
    (run this in a fresh process: JAX reads the setting at its first compile). ``spec["fast_compile"]``
    goes to ``runner.run`` (the tests use it)."""
    config = Config(algo=spec["algo"], num_envs=spec["num_envs"], num_steps=spec["num_steps"],
                    num_iterations=spec["iterations"], **spec["config"])

    def call() -> dict[str, Any]:
        return runner_run(config, spec["env"], {}, grid={"unsafe_reward": list(spec["unsafe_rewards"])},
                          seeds=spec["seeds"], chunk=spec["iterations"], devices=None,
                          eval_episodes=spec.get("eval_episodes", 0), progress=False,
                          fast_compile=bool(spec.get("fast_compile", False)))

    with tempfile.TemporaryDirectory(prefix="mcpo-bench-cache-") as folder:
        if not jax.config.jax_compilation_cache_dir:
            jax.config.update("jax_compilation_cache_dir", folder)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        first = call()
        runs = [call()["timing"] for _ in range(spec["repeats"])]
    run_s = statistics.median(t["run_s"] for t in runs)
    steps = first["timing"]["env_steps"]
    return {"env": spec["env"], "algo": spec["algo"], "device": device_description(),
            "devices": first["num_devices"], "points": len(spec["unsafe_rewards"]), "seeds": spec["seeds"],
            "rows": first["rows"], "env_steps": steps, "compile_s": first["timing"]["compile_s"],
            "repeat_compile_s": statistics.median(t["compile_s"] for t in runs),
            "first_run_s": first["timing"]["run_s"], "run_s": run_s, "steps_per_s": steps / run_s,
            "eval_s": first["timing"]["eval_s"], "peak_rss_mib": peak_rss_mib(),
            "peak_device_mib": peak_device_mib()}


SWEEP_COLUMNS = (
    ("device", "device", ""),
    ("devices", "devices", "d"),
    ("rows", "points x seeds", "d"),
    ("env_steps", "env steps", ",d"),
    ("compile_s", "compile s", ".1f"),
    ("first_run_s", "first run s", ".2f"),
    ("run_s", "steady run s", ".2f"),
    ("steps_per_s", "env steps/s (all points)", ",.0f"),
    ("peak_rss_mib", "peak RSS MiB", ".0f"),
)


# ----------------------------------------------------------------------------------------------
# Section: distributed


def distributed_throughput(spec: dict[str, Any]) -> dict[str, Any]:
    """In this process (one of the section's subprocesses; with ``spec["coordinator"]`` it has joined the
    multi-process run already): one ``runner.run`` of ``spec["algo"]`` over ``spec["seeds"]`` seeds with
    ``chunk=1``, timed per chunk (module docstring). Also returns a digest of the final parameters."""
    import hashlib

    from mcpo_jax import distributed

    config = Config(algo=spec["algo"], num_envs=spec["num_envs"], num_steps=spec["num_steps"],
                    num_iterations=spec["iterations"])
    chunks: list[float] = []
    res = runner_run(config, spec["env"], {}, seeds=spec["seeds"], chunk=1, devices=None, progress=False,
                     callback=lambda c: chunks.append(c.run_s), fast_compile=bool(spec.get("fast_compile")))
    iter_s = statistics.median(chunks[1:] or chunks)
    digest = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(res["params"]):
        digest.update(np.ascontiguousarray(leaf).tobytes())
    row = {"algo": spec["algo"], "env": spec["env"], "processes": jax.process_count(),
           "process": jax.process_index(), "local_devices": jax.local_device_count(), "devices": res["num_devices"],
           "seeds": spec["seeds"], "num_envs": spec["num_envs"], "num_steps": spec["num_steps"],
           "batch": config.batch_size, "iterations": spec["iterations"],
           "compile_s": res["timing"]["compile_s"], "chunk_s": chunks, "iter_s": iter_s,
           "steps_per_s": spec["seeds"] * config.batch_size / iter_s, "params_sha256": digest.hexdigest(),
           "peak_rss_mib": peak_rss_mib(), "device": device_description()}
    distributed.finish()
    return row


#: Seconds any subprocess of the distributed section may take.
DISTRIBUTED_TIMEOUT_S = 1800


def _distributed_rows(spec: dict[str, Any], processes: int) -> list[dict[str, Any]]:
    """:func:`distributed_throughput` in ``processes`` fresh interpreters (one with 2 host devices when
    ``processes`` is 1; else a ``jax.distributed`` run on 127.0.0.1 with 1 device each); their rows."""
    import socket

    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = devices_lib.host_device_flags(env.get("XLA_FLAGS", ""), 2 // processes)
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    # jax.distributed starts before anything creates an array (importing envs_jax does).
    code = ("import json, sys; spec = json.loads(sys.argv[1]); from mcpo_jax import distributed\n"
            "if 'coordinator' in spec: distributed.initialize(spec['coordinator'], spec['num_processes'], "
            "spec['process_id'])\n"
            "from mcpo_jax import bench; print('BENCH_ROW ' + json.dumps(bench.distributed_throughput(spec)))")
    procs = []
    with tempfile.TemporaryDirectory(prefix="mcpo-bench-distributed-") as logs:
        for i in range(processes):
            extra = (dict(coordinator=f"127.0.0.1:{port}", num_processes=processes, process_id=i)
                     if processes > 1 else {})
            log = open(Path(logs) / f"{i}.log", "w+")  # closed below
            procs.append((subprocess.Popen([sys.executable, "-c", code, json.dumps(dict(spec, **extra))], env=env,
                                           stdout=subprocess.PIPE, stderr=log, text=True), log))
        rows = []
        try:
            for proc, log in procs:
                stdout, _ = proc.communicate(timeout=DISTRIBUTED_TIMEOUT_S)
                lines = [ln for ln in stdout.splitlines() if ln.startswith("BENCH_ROW ")]
                log.seek(0)
                if proc.returncode != 0 or not lines:
                    raise RuntimeError(f"distributed benchmark subprocess failed ({proc.returncode}):\n"
                                       f"{log.read()[-3000:]}")
                rows.append(json.loads(lines[-1][len("BENCH_ROW "):]))
        finally:
            for proc, log in procs:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
                log.close()
    return rows


#: The setups of the distributed section in the order they run (processes; 2 devices in all): A B B A, so
#: that a load that drifts during the section weighs on both setups alike.
DISTRIBUTED_ORDER = (1, 2, 2, 1)


def section_distributed(a: dict[str, Any]) -> list[dict[str, Any]]:
    """1 process x 2 host devices and 2 processes x 1 device, in the order :data:`DISTRIBUTED_ORDER`, per
    algorithm (module docstring)."""
    seeds = max(a["seeds"])
    spec = dict(env=a["envs"][0], seeds=seeds, num_envs=a["train_envs"], num_steps=a["train_steps"],
                iterations=2 + a["repeats"], fast_compile=COMPILER_OPTIONS is not None)
    before = bench_matmul(*PEAK_SHAPE, repeats=a["repeats"], seed=a["seed"])["gflops"]
    rows = []
    for algo in a["algos"]:
        mine = []
        for order, processes in enumerate(DISTRIBUTED_ORDER, 1):
            _log(f"distributed: {algo} {spec['env']} seeds={seeds}, {processes} process(es) x "
                 f"{2 // processes} device(s)")
            per_process = _distributed_rows(dict(spec, algo=algo), processes)
            row = dict(per_process[0], compile_s=max(r["compile_s"] for r in per_process),
                       iter_s=max(r["iter_s"] for r in per_process),
                       processes_iter_s=[r["iter_s"] for r in per_process],
                       processes_compile_s=[r["compile_s"] for r in per_process],
                       processes_sha256=[r["params_sha256"] for r in per_process],
                       peak_rss_mib=max(r["peak_rss_mib"] for r in per_process), order=order,
                       setup=f"{processes} x {2 // processes}")
            row["steps_per_s"] = seeds * row["batch"] / row["iter_s"]
            mine.append(row)
        one = statistics.mean(r["steps_per_s"] for r in mine if r["processes"] == 1)
        for row in mine:
            row["vs_one_process"] = row["steps_per_s"] / one
            row["same_bits"] = all(h == mine[0]["params_sha256"] for h in row["processes_sha256"])
        rows += mine
    after = bench_matmul(*PEAK_SHAPE, repeats=a["repeats"], seed=a["seed"])["gflops"]
    for row in rows:
        row.update(matmul_before_gflops=before, matmul_after_gflops=after)
    _log(f"distributed: matmul {PEAK_SHAPE[0]}^3 {before:.1f} GFLOP/s before, {after:.1f} after")
    return rows


def distributed_summary(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per algorithm and setup of the distributed section: the mean env steps/s over its rows and the ratio to
    the one-process setup's."""
    out = []
    for algo in dict.fromkeys(r["algo"] for r in rows):
        mine = [r for r in rows if r["algo"] == algo]
        for setup in dict.fromkeys(r["setup"] for r in mine):
            these = [r for r in mine if r["setup"] == setup]
            out.append({"algo": algo, "setup": setup, "rows": len(these),
                        "steps_per_s": statistics.mean(r["steps_per_s"] for r in these),
                        "vs_one_process": statistics.mean(r["vs_one_process"] for r in these),
                        "same_bits": all(r["same_bits"] for r in these)})
    return out


DISTRIBUTED_SUMMARY_COLUMNS = (
    ("algo", "algo", ""),
    ("setup", "processes x devices", ""),
    ("rows", "runs", "d"),
    ("steps_per_s", "mean env steps/s", ",.0f"),
    ("vs_one_process", "vs 1 process", ".3f"),
    ("same_bits", "same bits", ""),
)


DISTRIBUTED_COLUMNS = (
    ("algo", "algo", ""),
    ("order", "order", "d"),
    ("setup", "processes x devices", ""),
    ("seeds", "seeds", "d"),
    ("batch", "env steps per seed and iteration", ",d"),
    ("compile_s", "compile s (slowest process)", ".1f"),
    ("iter_s", "s / iteration", ".3f"),
    ("steps_per_s", "env steps/s", ",.0f"),
    ("vs_one_process", "vs 1 process", ".3f"),
    ("same_bits", "same bits", ""),
    ("peak_rss_mib", "peak RSS MiB (per process)", ".0f"),
)


# ----------------------------------------------------------------------------------------------
# Validation and the entry point


def _names(name: str, value: Any, allowed: Sequence[str]) -> list[str]:
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)):
        raise ValueError(f"{name} must be a list of names from {', '.join(allowed)}; got {value!r}")
    values = list(value)
    if not values:
        raise ValueError(f"{name} must not be empty; allowed: {', '.join(allowed)}")
    bad = [v for v in values if not isinstance(v, str) or v not in allowed]
    if bad:
        raise ValueError(f"{name} has unknown value(s) {', '.join(map(repr, bad))}; allowed: {', '.join(allowed)}")
    return list(dict.fromkeys(values))


def _env_names(value: Any) -> list[str]:
    """``_names`` over the registered envs, plus ``gymnax/<id>`` and ``brax/<name>``, each checked by building it
    (``envs_jax.make`` raises the ``ValueError`` naming the id, or the ``ImportError`` naming the extra)."""
    adapters = [v for v in value if isinstance(v, str) and v.startswith(envs_jax.ADAPTER_PREFIXES)] \
        if isinstance(value, (list, tuple)) else []
    for name in adapters:
        envs_jax.make(name)
    return _names("envs", value, [*envs_jax.registered(), *adapters])


def _is_int(value: Any) -> bool:
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, np.integer))


def _int(name: str, value: Any, lo: int) -> int:
    if not _is_int(value) or value < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {value!r}")
    return int(value)


def _ints(name: str, value: Any, lo: int = 1) -> list[int]:
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)):
        raise ValueError(f"{name} must be a non-empty list of integers >= {lo}, got {value!r}")
    values = list(value)
    if not values or any(not _is_int(v) or v < lo for v in values):
        raise ValueError(f"{name} must be a non-empty list of integers >= {lo}, got {value!r}")
    return list(dict.fromkeys(int(v) for v in values))


def validate(what: Any, envs: Any, num_envs: Any, num_steps: Any, max_env_steps: Any, repeats: Any, seed: Any,
             algos: Any, seeds: Any, train_envs: Any, train_steps: Any, host_devices: Any, phases: Any,
             out: Any) -> dict[str, Any]:
    """Every argument of :func:`run_benchmarks` checked and normalised; ``ValueError`` names a bad one."""
    args = {
        "what": _names("what", what, SECTIONS),
        "envs": _env_names(envs),
        "num_envs": _ints("num_envs", num_envs),
        "num_steps": _int("num_steps", num_steps, 1),
        "max_env_steps": _int("max_env_steps", max_env_steps, 1),
        "repeats": _int("repeats", repeats, 1),
        "seed": _int("seed", seed, 0),
        "algos": _names("algos", algos, ALGOS),
        "seeds": _ints("seeds", seeds),
        "train_envs": _int("train_envs", train_envs, 1),
        "train_steps": _int("train_steps", train_steps, 1),
        "host_devices": _ints("host_devices", host_devices),
    }
    if not isinstance(phases, (bool, np.bool_)):
        raise ValueError(f"phases must be True or False, got {phases!r}")
    args["phases"] = bool(phases)
    for algo in args["algos"]:
        try:
            Config(algo=algo, num_envs=args["train_envs"], num_steps=args["train_steps"])
        except ValueError as err:
            raise ValueError(f"train_envs x train_steps ({args['train_envs']} x {args['train_steps']}): "
                             f"{err}") from None
    if out is not None:
        if not isinstance(out, (str, os.PathLike)) or not str(out):
            raise ValueError(f"out must be a file path or None, got {out!r}")
        if Path(out).is_dir():
            raise ValueError(f"out must be a file path, but {out} is a directory")
        out = str(out)
    args["out"] = out
    return args


def section_env(a: dict[str, Any]) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for name in a["envs"]:
        rows.extend(bench_env(name, a["num_envs"], a["num_steps"], max_env_steps=a["max_env_steps"],
                              repeats=a["repeats"], seed=a["seed"], progress=True))
    return rows


def section_matmul(a: dict[str, Any], shapes: Sequence[tuple[int, int, int]] = MATMUL_SHAPES
                   ) -> list[dict[str, Any]]:
    rows = []
    for m, k, n in shapes:
        rows.append(bench_matmul(m, k, n, repeats=a["repeats"], seed=a["seed"]))
        _log(f"matmul {rows[-1]['shape']}: {rows[-1]['gflops']:.1f} GFLOP/s")
    return rows


def section_train(a: dict[str, Any], peak_gflops: float | None) -> list[dict[str, Any]]:
    rows = []
    env_name = a["envs"][0]
    for algo in a["algos"]:
        for seeds in a["seeds"]:
            for n in a["host_devices"]:
                if seeds % n:
                    _log(f"train: skipped {algo} seeds={seeds} on {n} host devices ({n} does not divide {seeds})")
                    continue
                _log(f"train: {algo} {env_name} seeds={seeds} host devices={n}")
                kwargs = dict(algo=algo, env_name=env_name, seeds=seeds, num_envs=a["train_envs"],
                              num_steps=a["train_steps"], repeats=a["repeats"], peak_gflops=peak_gflops)
                if n == 1:
                    rows.append(bench_train(**kwargs, phases=a["phases"], devices=1))
                else:
                    rows.append(_subprocess_row("bench_train", dict(kwargs, phases=False, devices=n), n))
    return rows


def section_sweep(a: dict[str, Any]) -> list[dict[str, Any]]:
    spec = {k: v for k, v in SWEEP_BENCH.items() if k != "host_devices"}
    spec.update(env=a["envs"][0], repeats=a["repeats"])
    targets: list[int | None] = list(SWEEP_BENCH["host_devices"])
    if jax.default_backend() != "cpu":
        targets.append(None)
    rows = []
    for n in targets:
        _log(f"sweep: {spec['algo']} {spec['env']} on {n or 'the default'} device(s)")
        rows.append(_subprocess_row("sweep_throughput", {"spec": spec}, n))
    return rows


def run_benchmarks(what: Sequence[str], *, envs: Sequence[str] = ("LakeWorld", "CoastWorld"),
                   num_envs: Sequence[int] = DEFAULT_NUM_ENVS, num_steps: int = 1000, max_env_steps: int = 2**24,
                   repeats: int = 3, seed: int = 0, algos: Sequence[str] = ("cpo", "mcpo"),
                   seeds: Sequence[int] = (1, 10), train_envs: int = 500, train_steps: int = 100,
                   host_devices: Sequence[int] = (1,), phases: bool = True, out: str | None = "bench.json") -> dict:
    """Run the sections ``what`` (of :data:`SECTIONS`; see the module docstring), print their Markdown tables,
    write everything to ``out`` (JSON, atomically; ``None``: not written) and return it.

    ``envs``: the env section's envs (the train and sweep sections use the first); ``num_envs``,
    ``num_steps``, ``max_env_steps``: the env section's sizes; ``repeats``: steady executions per row (the
    median is reported); ``seed``: the env and matmul sections' key; ``algos``, ``seeds`` (vmapped seed
    counts), ``train_envs``, ``train_steps``, ``host_devices``, ``phases``: the train section.

    The result: ``meta`` (machine, arguments, time), one list of rows per section run (``env``, ``matmul``,
    ``train``, ``sweep``), ``peak_gflops`` (the 2048^3 matmul figure, when ``train`` or ``matmul`` ran) and
    ``tables`` (section -> Markdown; ``train_phases`` too with phases). Raises ``ValueError`` naming a bad
    argument before anything is compiled.
    """
    a = validate(what, envs, num_envs, num_steps, max_env_steps, repeats, seed, algos, seeds, train_envs,
                 train_steps, host_devices, phases, out)
    order = list(a["what"])
    if "matmul" in order and "train" in order and order.index("matmul") > order.index("train"):
        order.remove("matmul")
        order.insert(order.index("train"), "matmul")
    meta = machine_info()
    meta.update(time=time.strftime("%Y-%m-%dT%H:%M:%S%z"), arguments={k: v for k, v in a.items()},
                peak_rss_note="ru_maxrss high-water mark of the whole process after each row")
    result: dict[str, Any] = {"meta": meta}
    tables: dict[str, str] = {}
    header = f"({meta['device']}, jax {jax.__version__})"
    for section in order:
        if section == "env":
            rows = section_env(a)
            tables["env"] = markdown_table(rows, ENV_COLUMNS)
        elif section == "matmul":
            rows = section_matmul(a)
            result["peak_gflops"] = rows[0]["gflops"]
            tables["matmul"] = markdown_table(rows, MATMUL_COLUMNS)
        elif section == "train":
            if "peak_gflops" not in result:
                peak_row = section_matmul(a, (PEAK_SHAPE,))[0]
                result["peak_gflops"] = peak_row["gflops"]
                result["train_peak"] = peak_row
            rows = section_train(a, result["peak_gflops"])
            tables["train"] = markdown_table(rows, TRAIN_COLUMNS)
            phase_rows = phase_table_rows(rows)
            if phase_rows:
                tables["train_phases"] = markdown_table(phase_rows, PHASE_COLUMNS)
        elif section == "distributed":
            rows = section_distributed(a)
            tables["distributed"] = markdown_table(rows, DISTRIBUTED_COLUMNS)
            result["distributed_summary"] = distributed_summary(rows)
            tables["distributed_summary"] = markdown_table(result["distributed_summary"],
                                                           DISTRIBUTED_SUMMARY_COLUMNS)
            print(f"\nmatmul {PEAK_SHAPE[0]}^3 float32 in this process: {rows[0]['matmul_before_gflops']:.1f} "
                  f"GFLOP/s before the section, {rows[0]['matmul_after_gflops']:.1f} after", flush=True)
        else:
            rows = section_sweep(a)
            tables["sweep"] = markdown_table(rows, SWEEP_COLUMNS)
        result[section] = rows
        for name in (section, f"{section}_phases", f"{section}_summary"):
            if name in tables:
                print(f"\n## {name} {header}\n")
                print(tables[name], flush=True)
        if section == "train" and "peak_gflops" in result:
            print(f"\nmatmul peak ({PEAK_SHAPE[0]}^3 float32): {result['peak_gflops']:.1f} GFLOP/s", flush=True)
    result["tables"] = tables
    if a["out"] is not None:
        write_json_atomic(a["out"], result)
        print(f"\nwrote {a['out']}", flush=True)
    return result
