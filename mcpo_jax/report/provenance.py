"""What made a result: the commit of the code, whether it had uncommitted changes, the versions of Python and
the numerical packages, and the CPU. Recorded in every ``result.json``, ``sweep.json`` and benchmark JSON (the
one capture of this package) and printed in the reports.

The CPU is recorded because XLA's CPU backend compiles for the host's instruction set: the same code, config
and seed give other bits on a CPU with other vector instructions (a different summation order in the fused
reductions), and after many iterations other trajectories. Within one instruction set the bits are the same.
"""

from __future__ import annotations

import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

#: The packages whose versions a result records (in this order; those not installed are left out).
PACKAGES = ("jax", "jaxlib", "flax", "optax", "chex", "numpy", "scipy", "gymnax", "brax", "mujoco", "mujoco-mjx")
#: Where the code lives: the checkout whose commit is recorded.
ROOT = Path(__file__).resolve().parents[2]


def _git(*cmd: str) -> str | None:
    try:
        proc = subprocess.run(["git", "-C", str(ROOT), *cmd], capture_output=True, text=True, timeout=10,
                              check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return proc.stdout.strip() if proc.returncode == 0 else None


def versions() -> dict[str, str]:
    """Python's version and every installed package of :data:`PACKAGES`."""
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


#: x86 vector extensions that change XLA's CPU code, widest first (the first one the CPU has is recorded).
SIMD = ("avx512f", "avx2", "avx", "sse4_2")


def machine(cpuinfo: str | None = None) -> dict[str, str]:
    """``{"arch", "cpu", "simd"}``: ``platform.machine()``, the CPU's model name and its widest extension of
    :data:`SIMD`, read from ``cpuinfo`` (default: ``/proc/cpuinfo``; keys whose line is missing are left out,
    as on systems without that file)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    out = {"arch": platform.machine()}
    flags: set[str] = set()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and "cpu" not in out:
            out["cpu"] = value.strip()
        elif key == "flags" and not flags:
            flags = set(value.split())
    simd = [f for f in SIMD if f in flags]
    if simd:
        out["simd"] = simd[0]
    return out


def provenance() -> dict[str, Any]:
    """``{"commit", "dirty", "versions", "machine"}``: the commit (``None`` outside a git checkout), whether the
    package folders had uncommitted changes (``None`` when unknown), :func:`versions` and :func:`machine`."""
    commit = _git("rev-parse", "HEAD") or None
    status = _git("status", "--porcelain", "--untracked-files=no", "--", "mcpo_jax", "envs_jax")
    return {"commit": commit, "dirty": bool(status) if status is not None else None, "versions": versions(),
            "machine": machine()}


def provenance_text(prov: Any) -> str:
    """One line for a report: ``commit ...; jax 0.10.2, ...; CPU ... (avx2)``; ``"not recorded"`` without a
    provenance; results made before the CPU was recorded have no CPU part."""
    if not isinstance(prov, dict):
        return "not recorded"
    dirty = prov.get("dirty")
    head = f"commit {prov.get('commit') or 'unknown'}" + (
        " with uncommitted changes" if dirty else "" if dirty is False else " (uncommitted changes not recorded)")
    recorded = prov.get("versions")
    if not isinstance(recorded, dict) or not recorded:
        return f"{head}; package versions not recorded"
    order = ["python", *PACKAGES]
    names = [k for k in order if k in recorded] + sorted(set(recorded) - set(order))
    text = f"{head}; " + ", ".join(f"{k} {recorded[k]}" for k in names)
    host = prov.get("machine")
    if isinstance(host, dict) and host:
        cpu = host.get("cpu") or host.get("arch") or "unknown"
        text += f"; CPU {cpu}" + (f" ({host['simd']})" if host.get("simd") else "")
    return text
