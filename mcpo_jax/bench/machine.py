"""Where and how the benchmark measures: the machine (platform, device, the provenance of the code), memory
high-water marks, steady timings, the compiler options of its programs, and rows measured in a subprocess
with forced host devices.

* ``compile_s``: ``jit(...).lower(...)`` plus ``.compile()``, timed apart from any execution.
* Steady times: the median over ``repeats`` executions after a first, warm-up one, each waited for with
  ``block_until_ready``.
* ``peak_rss_mib``: ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` (KiB on Linux) after the row, the
  process's high-water mark so far (it never goes down, so it bounds the row's peak from above);
  ``peak_device_mib``: ``device.memory_stats()["peak_bytes_in_use"]`` where the backend reports it (GPU),
  else ``None``.

"""

from __future__ import annotations

import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax

from mcpo_jax.atomic import atomic_write_text
from mcpo_jax.report.provenance import provenance
from mcpo_jax.runner import devices as devices_lib

#: XLA compiler options of every program the benchmark compiles in its own process (``None``: XLA's defaults).
#: The tests turn the backend optimisation off (``{"xla_backend_optimization_level": 0}``) to compile faster;
#: that changes run times, not the FLOP counts.
COMPILER_OPTIONS: dict[str, Any] | None = None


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


def machine_info() -> dict[str, Any]:
    """Where the numbers were measured (platform, device, backend) and by what code: ``provenance`` (the commit
    and package versions, :func:`mcpo_jax.report.provenance.provenance`)."""
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor() or None,
        "cpu_count": os.cpu_count(),
        "host": platform.node(),
        "backend": jax.default_backend(),
        "device": device_description(),
        "provenance": provenance(),
    }


def write_json_atomic(path: str | os.PathLike, payload: Any) -> None:
    """Write ``payload`` as JSON to ``path`` atomically (:mod:`mcpo_jax.atomic`)."""
    atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=False) + "\n")


def steady(fn: Callable[[], Any], repeats: int) -> tuple[float, float]:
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


def log(msg: str) -> None:
    print(f"[bench] {msg}", file=sys.stderr, flush=True)


def subprocess_row(func: Callable[..., dict[str, Any]], kwargs: dict[str, Any], host_devices: int | None
                   ) -> dict[str, Any]:
    """``func(**kwargs)`` (a module-level function, imported there by its module and name, so that a rename is
    an error here and not a failing subprocess) in a fresh interpreter: with ``host_devices`` the
    CPU platform is forced to that many devices (XLA reads the flag when jax starts, hence the subprocess);
    ``None`` keeps the default platform and all its devices."""
    env = dict(os.environ)
    if host_devices is not None:
        env["XLA_FLAGS"] = devices_lib.host_device_flags(env.get("XLA_FLAGS", ""), host_devices)
        env["JAX_PLATFORMS"] = "cpu"
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
    module, name = func.__module__, func.__name__
    code = (f"import json, sys; from {module} import {name}; "
            f"print('BENCH_ROW ' + json.dumps({name}(**json.loads(sys.argv[1]))))")
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(kwargs)], env=env, capture_output=True,
                          text=True, check=False)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("BENCH_ROW ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"{module}.{name} benchmark subprocess failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][len("BENCH_ROW "):])
