"""Section ``distributed``: one process with 2 host devices against 2 processes.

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
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from mcpo_jax.bench import machine
from mcpo_jax.bench.machine import device_description, log, peak_rss_mib
from mcpo_jax.bench.matmul import PEAK_SHAPE, bench_matmul
from mcpo_jax.config import Config
from mcpo_jax.runner import devices as devices_lib
from mcpo_jax.runner.loop import run


def distributed_throughput(spec: dict[str, Any]) -> dict[str, Any]:
    """In this process (one of the section's subprocesses; with ``spec["coordinator"]`` it has joined the
    multi-process run already): one ``runner.run`` of ``spec["algo"]`` over ``spec["seeds"]`` seeds with
    ``chunk=1``, timed per chunk (module docstring). Also returns a digest of the final parameters."""

    from mcpo_jax.runner import distributed

    config = Config(algo=spec["algo"], num_envs=spec["num_envs"], num_steps=spec["num_steps"],
                    num_iterations=spec["iterations"])
    chunks: list[float] = []
    res = run(config, spec["env"], {}, seeds=spec["seeds"], chunk=1, devices=None, progress=False,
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

    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = devices_lib.host_device_flags(env.get("XLA_FLAGS", ""), 2 // processes)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    # jax.distributed starts before anything creates an array (importing envs_jax does).
    code = ("import json, sys; spec = json.loads(sys.argv[1]); from mcpo_jax.runner import distributed\n"
            "if 'coordinator' in spec: distributed.initialize(spec['coordinator'], spec['num_processes'], "
            "spec['process_id'])\n"
            f"from {distributed_throughput.__module__} import {distributed_throughput.__name__}\n"
            f"print('BENCH_ROW ' + json.dumps({distributed_throughput.__name__}(spec)))")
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
                iterations=2 + a["repeats"], fast_compile=machine.COMPILER_OPTIONS is not None)
    before = bench_matmul(*PEAK_SHAPE, repeats=a["repeats"], seed=a["seed"])["gflops"]
    rows = []
    for algo in a["algos"]:
        mine = []
        for order, processes in enumerate(DISTRIBUTED_ORDER, 1):
            log(f"distributed: {algo} {spec['env']} seeds={seeds}, {processes} process(es) x "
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
    log(f"distributed: matmul {PEAK_SHAPE[0]}^3 {before:.1f} GFLOP/s before, {after:.1f} after")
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
