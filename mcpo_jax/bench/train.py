"""Section ``train``: training throughput, and each phase of one update timed and counted.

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
(``devices.map_rows``, as the runner runs them) on its own, as ``mcpo_jax.algo.update``'s functions, on the
inputs the previous phase produced (computed once, from the same initial state): ``collect``;
``estimate``; ``surrogate_gradients`` (``policy_batch`` included);
``conjugate_gradient`` (H^-1 g and H^-1 b: two ``conjugate_gradient`` solves on one ``fisher_product``);
``line_search`` (``update.step_and_search``: the CPO direction, the non-finite guard and the line search,
the tail of ``update.policy_step``); ``fit_values``. Each phase reports ``s`` (steady time for all seeds),
``flops`` and ``transcendentals`` (corrected as below; the raw XLA counts are ``xla_flops`` and
``xla_transcendentals``), ``gflops = flops / s / 1e9`` and ``peak_share = gflops / peak_gflops``.
The row adds ``update_flops`` (the sum of the phases), ``update_gflops = update_flops / iter_s / 1e9``
(at the fused update's measured time) and ``update_peak_share``.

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

import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from mcpo_jax.algo import trust_region
from mcpo_jax.algo import update as upd
from mcpo_jax.bench import flops, machine
from mcpo_jax.bench.machine import device_description, peak_device_mib, peak_rss_mib, steady
from mcpo_jax.config import Config
from mcpo_jax.runner import devices as devices_lib
from mcpo_jax.runner.spec import run_env, seed_keys

#: Updates per compiled chunk in the train section.
TRAIN_ITERATIONS = 2
PHASES = ("collect", "estimate", "surrogate_gradients", "conjugate_gradient", "line_search", "fit_values")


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
    """The phases of one update (``update.update``), one seed each, as ``mcpo_jax.algo.update``'s functions."""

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
        return upd.step_and_search(static, hp, policy_params, pb, (g, b, hinv_g, hinv_b), surr_k, c)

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
        compiled = traced.lower().compile(machine.COMPILER_OPTIONS)
        compile_s = time.perf_counter() - t0
        out = jax.block_until_ready(compiled(*args))
        _, s = steady(lambda: compiled(*args), repeats)
        cost = flops.corrected_cost(fn, *args, conds=conds, compiled=compiled, traced=traced, cache=cache,
                                    options=machine.COMPILER_OPTIONS)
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
                              options=machine.COMPILER_OPTIONS)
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
    config = Config(algo=algo, num_envs=num_envs, num_steps=num_steps)
    _, env_params, static = run_env(config, env_name, {})
    hp = config.hyperparams()
    devs = devices_lib.select_devices(devices, seeds)
    lay = devices_lib.layout(devs, seeds)
    keys = devices_lib.put(lay, np.asarray(seed_keys(seeds)))
    state = devices_lib.compile_rows(lay, lambda k: upd.init(static, k, hp, env_params), keys)(keys)
    t0 = time.perf_counter()
    compiled = devices_lib.compile_rows(lay, lambda s: upd.run_updates(static, hp, env_params, s, iterations), state,
                                        options=machine.COMPILER_OPTIONS)
    compile_s = time.perf_counter() - t0
    _, metrics = zip(*jax.block_until_ready(compiled(state)), strict=True)
    metrics = devices_lib.to_host(lay, metrics)
    _, chunk_s = steady(lambda: compiled(state), repeats)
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
