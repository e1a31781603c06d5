"""Benchmarks: one function per section, dispatched by ``--what``.

Sections
--------
``env``
    Raw environment throughput. For each env and each number of vmapped envs ``N``, one jitted
    function runs ``jax.lax.scan`` over ``T`` steps of ``jax.vmap(env.step)`` (auto-reset included)
    with actions drawn uniformly from the action box inside the scan; the per-step key splitting and
    action sampling are part of the measured work, as they are in a real rollout. Reported:

    * ``compile_s``: ``jit(...).lower(...)`` plus ``.compile()``, timed apart from any execution;
    * ``first_call_s``: the first execution of the compiled function (includes one-off warm-up);
    * ``steady_s``: the median over ``repeats`` further executions (``block_until_ready``), and
      ``steps_per_s = N * T / steady_s``;
    * ``peak_rss_mib``: ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` (KiB on Linux) after the row,
      i.e. the process's high-water mark so far (it never goes down, so it bounds the row's peak from
      above); ``peak_device_mib``: ``device.memory_stats()["peak_bytes_in_use"]`` where the backend
      reports it (GPU), else ``None``.

    ``T`` is ``num_steps``, capped so that ``N * T <= max_env_steps`` (at least ``min_steps``), which
    keeps the 65,536-env row short on a CPU; the table reports the ``T`` actually used.

Usage: ``python scripts/benchmark.py --what env --envs LakeWorld,CoastWorld --num-steps 1000
--out bench.json`` (also ``mcpo bench``). The Markdown table goes to stdout; the JSON is written
atomically (temporary file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import envs_jax
from mcpo_jax.config import LEGACY_NUMERICS, RESULTS_VALUE_FIT, Config

DEFAULT_NUM_ENVS = (1, 16, 256, 4096, 65536)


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


def write_json_atomic(path: str, payload: Any) -> None:
    """Write ``payload`` as JSON to ``path`` atomically (``checkpoint.atomic_write_text``)."""
    from mcpo_jax.checkpoint import atomic_write_text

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


def _time_compiled(fn: Callable[[jax.Array], Any], key: jax.Array, repeats: int) -> tuple[float, float]:
    """(first call, median of ``repeats`` steady calls), each blocked until ready."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(key))
    first = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        k = jax.random.fold_in(key, i + 1)
        t0 = time.perf_counter()
        jax.block_until_ready(fn(k))
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times)


# ----------------------------------------------------------------------------------------------
# Section: env


def make_env_scan(
    env: envs_jax.Env, params: Any, num_envs: int, num_steps: int
) -> Callable[[jax.Array], Any]:
    """``run(key)``: reset ``num_envs`` envs, then scan ``num_steps`` vmapped auto-resetting steps under
    uniform random actions. Returns the final states, the sum of rewards and the number of episode
    ends, so that the work of every step is live (the cost is a function of ``done``, the observation
    is the state)."""
    space = env.action_space(params)
    v_reset = jax.vmap(env.reset, in_axes=(0, None))
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def run(key: jax.Array):
        k_reset, k_run = jax.random.split(key)
        _, state = v_reset(jax.random.split(k_reset, num_envs), params)

        def body(carry, k):
            state, reward_sum, ends = carry
            k_act, k_step = jax.random.split(k)
            action = jax.random.uniform(
                k_act, (num_envs, *space.shape), minval=space.low, maxval=space.high
            )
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


def bench_env(
    env_name: str,
    num_envs_list: Sequence[int] = DEFAULT_NUM_ENVS,
    num_steps: int = 1000,
    *,
    max_env_steps: int = 2**24,
    min_steps: int = 16,
    repeats: int = 3,
    seed: int = 0,
    progress: bool = False,
    **overrides: Any,
) -> list[dict[str, Any]]:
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
        compiled = lowered.compile()
        t2 = time.perf_counter()
        first, steady = _time_compiled(compiled, key, repeats)
        rows.append(
            {
                "env": env_name,
                "num_envs": n,
                "num_steps": steps,
                "env_steps": n * steps,
                "lower_s": t1 - t0,
                "compile_s": t2 - t0,
                "first_call_s": first,
                "steady_s": steady,
                "steps_per_s": n * steps / steady,
                "peak_rss_mib": peak_rss_mib(),
                "peak_device_mib": peak_device_mib(),
                "device": device_description(),
            }
        )
        del compiled, lowered
        if progress:
            r = rows[-1]
            print(f"[bench env] {env_name} envs={n} steps={steps} compile={r['compile_s']:.2f}s "
                  f"steady={r['steady_s']:.4f}s {r['steps_per_s']:,.0f} steps/s", file=sys.stderr, flush=True)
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


def section_env(args: argparse.Namespace) -> dict[str, Any]:
    rows: list[dict[str, Any]] = []
    for name in args.envs:
        rows.extend(
            bench_env(name, args.num_envs, args.num_steps, max_env_steps=args.max_env_steps,
                      repeats=args.repeats, seed=args.seed, progress=True)
        )
    return {"rows": rows, "table": markdown_table(rows, ENV_COLUMNS)}


# ----------------------------------------------------------------------------------------------
# End-to-end training throughput and its phases


def bench_train(algo: str, env_name: str, seeds: int, *, num_envs: int = 500, num_steps: int = 100,
                iterations: int = 2, repeats: int = 2, phases: bool = True, devices: int = 1,
                numerics: str = "default") -> dict[str, Any]:
    """Throughput of ``jit(vmap(run))`` over ``seeds`` at paper settings (500 x 100 steps per iteration).

    ``compile_s`` is lower + compile of a chunk of ``iterations`` updates; ``iter_s`` the steady
    time of one update (median over ``repeats`` chunks / ``iterations``); ``steps_per_s`` counts env
    steps of all seeds. With ``phases`` each phase of the update (rollout, advantages, CG direction,
    line search, value fits) is jitted and vmapped on its own and timed the same way; they add up to
    about ``iter_s`` (the fused update can be a little faster).

    ``devices``: the seeds are split over that many of ``jax.devices()`` (``runs.seed_sharding``; the
    phases are then not timed). ``numerics``: one of :data:`SETUPS` (the Config defaults; the
    committed results' numerics and value fit; the defaults with the committed results' value fit).
    """
    from mcpo_jax.runs import jit_per_device, seed_keys, seed_sharding
    from mcpo_jax.train import make_trainer

    if numerics not in NUMERICS:
        raise ValueError(f"numerics must be one of {', '.join(NUMERICS)}, got {numerics!r}")
    env, env_params = envs_jax.make(env_name)
    config = Config(algo=algo, num_envs=num_envs, num_steps=num_steps, **SETUPS[numerics])
    sharding = seed_sharding(seeds, devices)
    tr = make_trainer(config, env, env_params)
    hp = config.hyperparams()
    state = jit_per_device(tr.init, sharding)(seed_keys(seeds))
    chunk = jit_per_device(lambda s: tr.run(s, None, None, iterations), sharding)
    t0 = time.perf_counter()
    compiled = chunk.lower(state).compile()
    compile_s = time.perf_counter() - t0
    _, chunk_metrics = jax.block_until_ready(compiled(state))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(state))
        times.append(time.perf_counter() - t0)
    iter_s = statistics.median(times) / iterations
    row: dict[str, Any] = {
        "algo": algo, "env": env_name, "seeds": seeds, "devices": devices, "numerics": numerics,
        "fvp": config.fvp, "eval_block": config.eval_block, "batch": config.batch_size,
        "value_fit": f"{config.value_epochs}x{config.value_minibatches}", "compile_s": compile_s,
        "iter_s": iter_s, "steps_per_s": seeds * config.batch_size / iter_s, "peak_rss_mib": peak_rss_mib(),
        "peak_device_mib": peak_device_mib(),
        "ls_candidates": line_search_evaluations(chunk_metrics["step_frac"], chunk_metrics["accepted"],
                                                 config.line_search_steps, config.line_search_first, devices),
    }
    if phases and sharding is None:
        ph = tr.phases
        keys = jax.random.split(jax.random.PRNGKey(1), seeds)
        fns = {
            "rollout": jax.jit(jax.vmap(lambda s, k: ph["collect"](s, k, env_params))),
            "advantages": jax.jit(jax.vmap(lambda s, b, st: ph["estimate"](s, b, st, hp))),
            "cg": jax.jit(jax.vmap(lambda pp, e: ph["direction"](pp, e, hp))),
            "line_search": jax.jit(jax.vmap(lambda pp, e, d: ph["line_search"](pp, e, hp, d))),
            "value_fits": jax.jit(jax.vmap(lambda s, e, k: ph["fit_values"](s, e, k, hp))),
        }

        def timed(name: str, *args: Any) -> Any:
            out = jax.block_until_ready(fns[name](*args))
            best = math.inf
            for _ in range(repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(fns[name](*args))
                best = min(best, time.perf_counter() - t0)
            row[f"{name}_s"] = best
            return out

        _, batch, stats = timed("rollout", state, keys)
        est = timed("advantages", state, batch, stats)
        d = timed("cg", state.params["policy"], est)
        timed("line_search", state.params["policy"], est, d)
        timed("value_fits", state, est, keys)
    return row


def line_search_evaluations(step_frac: Any, accepted: Any, num_steps: int, first: int, groups: int,
                            decay: float = 0.8) -> float:
    """Candidates the staged line search evaluated per iteration (mean), from the metrics ``[seeds, iters]``.

    A seed needs the stages up to the one holding its accepted candidate (all of them when none passed);
    the seeds on one device are one batch, which evaluates what its neediest seed needs (the seeds are
    split over ``groups`` devices in contiguous blocks, as ``runs.seed_sharding`` does).
    """
    from mcpo_jax.trust_region import line_search_stages

    frac = np.asarray(step_frac, np.float64)
    ok = np.asarray(accepted) > 0
    j = np.where(ok, np.rint(np.log(np.where(ok, frac, 1.0)) / np.log(decay)), num_steps - 1).astype(int)
    bounds = np.asarray(line_search_stages(num_steps, first))
    evaluated = bounds[np.searchsorted(bounds, j, side="right")]  # end of the stage holding j
    neediest = evaluated.reshape(groups, -1, evaluated.shape[-1]).max(axis=1)
    return float(neediest.mean())


TRAIN_COLUMNS = (
    ("algo", "algo", ""),
    ("env", "env", ""),
    ("seeds", "seeds", "d"),
    ("devices", "devices", "d"),
    ("numerics", "numerics", ""),
    ("value_fit", "value fit", ""),
    ("compile_s", "compile s", ".1f"),
    ("iter_s", "s / iteration", ".2f"),
    ("steps_per_s", "env steps/s", ",.0f"),
    ("ls_candidates", "LS candidates", ".1f"),
    ("rollout_s", "rollout s", ".3f"),
    ("advantages_s", "advantages s", ".3f"),
    ("cg_s", "g, b, CG, dual s", ".3f"),
    ("line_search_s", "line search s", ".3f"),
    ("value_fits_s", "value fits s", ".3f"),
    ("peak_rss_mib", "peak RSS MiB", ".0f"),
)


#: ``--numerics`` choices -> Config fields: the defaults; how the committed results/ were made
#: (``LEGACY_NUMERICS`` and their 5 x 10 value fit); the defaults with that value fit (its cost alone).
SETUPS: dict[str, dict[str, Any]] = {"default": {}, "legacy": {**LEGACY_NUMERICS, **RESULTS_VALUE_FIT},
                                     "fit5x10": dict(RESULTS_VALUE_FIT)}
NUMERICS = tuple(SETUPS)


def section_train(args: argparse.Namespace) -> dict[str, Any]:
    """Training throughput per algorithm x numerics x seed count x host-device count; a row with more
    than one host device runs in a subprocess with the CPU platform forced to that many devices."""
    rows = []
    for algo in args.algos:
        for numerics in args.numerics:
            for seeds in args.seeds:
                for n in args.host_devices:
                    if seeds % n:
                        continue
                    print(f"train: {algo} {args.envs[0]} seeds={seeds} host devices={n} numerics={numerics}",
                          file=sys.stderr, flush=True)
                    kwargs = dict(algo=algo, env_name=args.envs[0], seeds=seeds, num_envs=args.train_envs,
                                  num_steps=args.train_steps, repeats=args.repeats, devices=n,
                                  numerics=numerics)
                    rows.append(bench_train(**kwargs) if n == 1 else _subprocess_row("bench_train", kwargs, n))
    return {"rows": rows, "table": markdown_table(rows, TRAIN_COLUMNS)}


# ----------------------------------------------------------------------------------------------
# Section: sweep (issue 7) - throughput of one sharded sweep program on 1 and 4 forced host devices

#: A small sweep of the paper's unsafe rewards (6 points x 2 seeds = 12 rows: no padding on 1, 2, 4
#: devices) at reduced sizes, so that each subprocess compiles and runs in about a minute on a CPU.
SWEEP_BENCH: dict[str, Any] = dict(algo="mcpo", unsafe_rewards=(0.0, -10.0, -100.0, -500.0, -1000.0, -5000.0),
                                   seeds=2, num_envs=64, num_steps=50, iterations=3, host_devices=(1, 4),
                                   config=dict(n_heads=8, value_epochs=2, value_minibatches=4, cg_iters=5,
                                               line_search_steps=5))


def sweep_throughput(spec: dict[str, Any]) -> dict[str, Any]:
    """Run in the current process: one ``mcpo_jax.sweep.sweep`` over ``spec`` (compiles), then
    ``spec["repeats"]`` more of the same (cached programs). ``steps_per_s`` counts the env steps of
    every point and seed of the training chunks (init and evaluation excluded), median over repeats."""
    from mcpo_jax import sweep as sweep_lib

    config = Config(algo=spec["algo"], num_envs=spec["num_envs"], num_steps=spec["num_steps"],
                    num_iterations=spec["iterations"], **spec["config"])
    call = lambda: sweep_lib.sweep(config, spec["env"], {}, {"unsafe_reward": list(spec["unsafe_rewards"])},
                                   spec["seeds"], eval_episodes=16)
    first = call()
    runs = [call()["timing"]["run_s"] for _ in range(spec["repeats"])]
    run_s = statistics.median(runs)
    steps = first["timing"]["env_steps"]
    return {"env": spec["env"], "algo": spec["algo"], "device": device_description(),
            "devices": first["num_devices"], "points": len(spec["unsafe_rewards"]), "seeds": spec["seeds"],
            "rows": first["rows"], "padded_rows": first["padded_rows"], "env_steps": steps,
            "compile_s": first["timing"]["compile_s"], "first_run_s": first["timing"]["run_s"], "run_s": run_s,
            "steps_per_s": steps / run_s, "peak_rss_mib": peak_rss_mib(), "peak_device_mib": peak_device_mib()}


def _subprocess_row(func: str, kwargs: dict[str, Any], host_devices: int | None) -> dict[str, Any]:
    """``func(**kwargs)`` of this module in a fresh interpreter: with ``host_devices`` the CPU platform is
    forced to that many devices (XLA reads the flag when jax starts, hence the subprocess); ``None`` keeps
    the default platform and all its devices."""
    import subprocess

    from mcpo_jax.cli import host_device_flags

    env = dict(os.environ)
    if host_devices is not None:
        env["XLA_FLAGS"] = host_device_flags(env.get("XLA_FLAGS", ""), host_devices)
        env["JAX_PLATFORMS"] = "cpu"
    code = ("import json, sys; from mcpo_jax import bench; "
            f"print('BENCH_ROW ' + json.dumps(bench.{func}(**json.loads(sys.argv[1]))))")
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(kwargs)], env=env, capture_output=True,
                          text=True, check=False)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("BENCH_ROW ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"{func} benchmark subprocess failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][len("BENCH_ROW "):])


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


def section_sweep(args: argparse.Namespace) -> dict[str, Any]:
    """Sweep throughput (``SWEEP_BENCH`` on ``args.envs[0]``, ``args.repeats`` steady repeats) for 1 and 4
    forced host devices, each in its own subprocess, plus the default accelerator devices when the
    default backend is not the CPU."""
    spec = dict(SWEEP_BENCH, env=args.envs[0], repeats=args.repeats)
    spec.pop("host_devices")
    targets: list[int | None] = list(SWEEP_BENCH["host_devices"])
    if jax.default_backend() != "cpu":
        targets.append(None)
    rows = []
    for n in targets:
        print(f"sweep: {spec['algo']} {spec['env']} on {n or 'default'} device(s)", file=sys.stderr, flush=True)
        rows.append(_subprocess_row("sweep_throughput", {"spec": spec}, n))
    return {"rows": rows, "table": markdown_table(rows, SWEEP_COLUMNS)}


# Sections: name -> function(args) -> {"rows", "table"}.
SECTIONS: dict[str, Callable[[argparse.Namespace], dict[str, Any]]] = {"env": section_env, "train": section_train}
SECTIONS["sweep"] = section_sweep


# ----------------------------------------------------------------------------------------------
# Command line


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from err
    if not values or any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def _name_list(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="benchmark", description="mcpo-jax benchmarks (Markdown table to stdout, JSON to --out)"
    )
    p.add_argument("--what", type=_name_list, default=["env"],
                   help=f"comma-separated sections to run; choices: {', '.join(SECTIONS)} (default: env)")
    p.add_argument("--envs", type=_name_list, default=["LakeWorld", "CoastWorld"],
                   help="comma-separated env names (default: LakeWorld,CoastWorld)")
    p.add_argument("--num-envs", type=_int_list, default=list(DEFAULT_NUM_ENVS),
                   help="comma-separated numbers of vmapped envs (default: 1,16,256,4096,65536)")
    p.add_argument("--num-steps", type=int, default=1000, help="scan length per call (default: 1000)")
    p.add_argument("--max-env-steps", type=int, default=2**24,
                   help="cap on num_envs * num_steps per call; longer rows use fewer steps (default: 2^24)")
    p.add_argument("--repeats", type=int, default=3,
                   help="steady-state calls per row; the median is reported (default: 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--algos", type=_name_list, default=["cpo", "mcpo"], help="train section: algorithms")
    p.add_argument("--seeds", type=_int_list, default=[1, 10], help="train section: vmapped seed counts")
    p.add_argument("--train-envs", type=int, default=500, help="train section: envs per seed (paper: 500)")
    p.add_argument("--train-steps", type=int, default=100, help="train section: steps per env and iteration")
    p.add_argument("--host-devices", type=_int_list, default=[1],
                   help="train section: CPU devices the seeds are split over (>1: a subprocess with "
                        "--xla_force_host_platform_device_count; rows whose seeds it does not divide are skipped)")
    p.add_argument("--numerics", type=_name_list, default=["default"],
                   help=f"train section: any of {', '.join(NUMERICS)} (legacy: the committed results' "
                        "numerics and 5 x 10 value fit; fit5x10: the defaults with that value fit)")
    p.add_argument("--out", default="bench.json", help="JSON output path (default: bench.json)")
    return p


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = build_parser()
    args = parser.parse_args(argv)
    unknown = [w for w in args.what if w not in SECTIONS]
    if unknown:
        parser.error(f"unknown --what {', '.join(unknown)}; choices: {', '.join(SECTIONS)}")
    bad_envs = [e for e in args.envs if e not in envs_jax.registered()]
    if bad_envs:
        parser.error(f"unknown env {', '.join(bad_envs)}; valid names: {', '.join(envs_jax.registered())}")
    bad_numerics = [n for n in args.numerics if n not in NUMERICS]
    if bad_numerics:
        parser.error(f"unknown --numerics {', '.join(bad_numerics)}; choices: {', '.join(NUMERICS)}")
    if args.num_steps < 1 or args.max_env_steps < 1 or args.repeats < 1:
        parser.error("--num-steps, --max-env-steps and --repeats must be >= 1")

    result: dict[str, Any] = {
        "meta": {
            "argv": list(sys.argv[1:] if argv is None else argv),
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "jax": jax.__version__,
            "backend": jax.default_backend(),
            "device": device_description(),
            "python": platform.python_version(),
            "host": platform.node(),
            "cpu_count": os.cpu_count(),
            "peak_rss_note": "ru_maxrss high-water mark of the whole process after each row",
        }
    }
    for what in args.what:
        out = SECTIONS[what](args)
        result[what] = out["rows"]
        print(f"\n## {what} ({result['meta']['device']}, jax {jax.__version__})\n")
        print(out["table"], flush=True)
    write_json_atomic(args.out, result)
    print(f"\nwrote {args.out}")
    return result


if __name__ == "__main__":  # pragma: no cover
    main()
