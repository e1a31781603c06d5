"""Benchmarks: :func:`run_benchmarks` runs the sections named in ``what`` (:data:`SECTIONS`).

``mcpo bench`` (``mcpo_jax.cli``) and ``scripts/benchmark.py`` parse the command line and call
:func:`run_benchmarks`; this module has no argument parser. Every argument is validated first (a bad one
raises ``ValueError`` naming it and the allowed values, before anything compiles). Each section's Markdown
table goes to stdout and everything to the JSON file ``out``, written atomically
(:mod:`mcpo_jax.atomic`), with the machine (platform, device, jax/jaxlib/flax/optax versions and
the git commit of the package's folder, or ``None``).

Sections (one module each; their docstrings say what is measured)
------------------------------------------------------------------
* ``env`` (:mod:`mcpo_jax.bench.env`): raw environment throughput, vmapped envs in one scan.
* ``matmul`` (:mod:`mcpo_jax.bench.matmul`): this machine's float32 matmul speed, the yardstick of FLOP/s.
* ``train`` (:mod:`mcpo_jax.bench.train`): training throughput at paper settings, and each phase of one
  update (``mcpo_jax.algo.update``'s own functions) timed and counted.
* ``sweep`` (:mod:`mcpo_jax.bench.sweep`): one sweep program through the runner.
* ``distributed`` (:mod:`mcpo_jax.bench.distributed`): one process with 2 host devices against 2 processes.

Common fields (``compile_s``, steady times, memory) are described in :mod:`mcpo_jax.bench.machine`; FLOP
counts are XLA's, corrected for loop trip counts (:mod:`mcpo_jax.bench.flops`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

import envs_jax
from mcpo_jax.bench import tables
from mcpo_jax.bench.distributed import distributed_summary, section_distributed
from mcpo_jax.bench.env import DEFAULT_NUM_ENVS, bench_env
from mcpo_jax.bench.machine import log, machine_info, subprocess_row, write_json_atomic
from mcpo_jax.bench.matmul import MATMUL_SHAPES, PEAK_SHAPE, bench_matmul
from mcpo_jax.bench.sweep import SWEEP_BENCH, sweep_throughput
from mcpo_jax.bench.train import bench_train
from mcpo_jax.config import ALGOS, Config, check_int, is_int

SECTIONS = ("env", "train", "sweep", "matmul", "distributed")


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


def _ints(name: str, value: Any, lo: int = 1) -> list[int]:
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)):
        raise ValueError(f"{name} must be a non-empty list of integers >= {lo}, got {value!r}")
    values = list(value)
    if not values or any(not is_int(v) or v < lo for v in values):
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
        "num_steps": check_int("num_steps", num_steps, 1),
        "max_env_steps": check_int("max_env_steps", max_env_steps, 1),
        "repeats": check_int("repeats", repeats, 1),
        "seed": check_int("seed", seed, 0),
        "algos": _names("algos", algos, ALGOS),
        "seeds": _ints("seeds", seeds),
        "train_envs": check_int("train_envs", train_envs, 1),
        "train_steps": check_int("train_steps", train_steps, 1),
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
        log(f"matmul {rows[-1]['shape']}: {rows[-1]['gflops']:.1f} GFLOP/s")
    return rows


def section_train(a: dict[str, Any], peak_gflops: float | None) -> list[dict[str, Any]]:
    rows = []
    env_name = a["envs"][0]
    for algo in a["algos"]:
        for seeds in a["seeds"]:
            for n in a["host_devices"]:
                if seeds % n:
                    log(f"train: skipped {algo} seeds={seeds} on {n} host devices ({n} does not divide {seeds})")
                    continue
                log(f"train: {algo} {env_name} seeds={seeds} host devices={n}")
                kwargs = dict(algo=algo, env_name=env_name, seeds=seeds, num_envs=a["train_envs"],
                              num_steps=a["train_steps"], repeats=a["repeats"], peak_gflops=peak_gflops)
                if n == 1:
                    rows.append(bench_train(**kwargs, phases=a["phases"], devices=1))
                else:
                    rows.append(subprocess_row(bench_train,
                                               dict(kwargs, phases=False, devices=n), n))
    return rows


def section_sweep(a: dict[str, Any]) -> list[dict[str, Any]]:
    spec = {k: v for k, v in SWEEP_BENCH.items() if k != "host_devices"}
    spec.update(env=a["envs"][0], repeats=a["repeats"])
    targets: list[int | None] = list(SWEEP_BENCH["host_devices"])
    if jax.default_backend() != "cpu":
        targets.append(None)
    rows = []
    for n in targets:
        log(f"sweep: {spec['algo']} {spec['env']} on {n or 'the default'} device(s)")
        rows.append(subprocess_row(sweep_throughput, {"spec": spec}, n))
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
    md: dict[str, str] = {}
    header = f"({meta['device']}, jax {jax.__version__})"
    for section in order:
        if section == "env":
            rows = section_env(a)
            md["env"] = tables.markdown_table(rows, tables.ENV_COLUMNS)
        elif section == "matmul":
            rows = section_matmul(a)
            result["peak_gflops"] = rows[0]["gflops"]
            md["matmul"] = tables.markdown_table(rows, tables.MATMUL_COLUMNS)
        elif section == "train":
            if "peak_gflops" not in result:
                peak_row = section_matmul(a, (PEAK_SHAPE,))[0]
                result["peak_gflops"] = peak_row["gflops"]
                result["train_peak"] = peak_row
            rows = section_train(a, result["peak_gflops"])
            md["train"] = tables.markdown_table(rows, tables.TRAIN_COLUMNS)
            phase_rows = tables.phase_table_rows(rows)
            if phase_rows:
                md["train_phases"] = tables.markdown_table(phase_rows, tables.PHASE_COLUMNS)
        elif section == "distributed":
            rows = section_distributed(a)
            md["distributed"] = tables.markdown_table(rows, tables.DISTRIBUTED_COLUMNS)
            result["distributed_summary"] = distributed_summary(rows)
            md["distributed_summary"] = tables.markdown_table(result["distributed_summary"],
                                                           tables.DISTRIBUTED_SUMMARY_COLUMNS)
            print(f"\nmatmul {PEAK_SHAPE[0]}^3 float32 in this process: {rows[0]['matmul_before_gflops']:.1f} "
                  f"GFLOP/s before the section, {rows[0]['matmul_after_gflops']:.1f} after", flush=True)
        else:
            rows = section_sweep(a)
            md["sweep"] = tables.markdown_table(rows, tables.SWEEP_COLUMNS)
        result[section] = rows
        for name in (section, f"{section}_phases", f"{section}_summary"):
            if name in md:
                print(f"\n## {name} {header}\n")
                print(md[name], flush=True)
        if section == "train" and "peak_gflops" in result:
            print(f"\nmatmul peak ({PEAK_SHAPE[0]}^3 float32): {result['peak_gflops']:.1f} GFLOP/s", flush=True)
    result["tables"] = md
    if a["out"] is not None:
        write_json_atomic(a["out"], result)
        print(f"\nwrote {a['out']}", flush=True)
    return result
