"""What made a result: the commit of the code, whether it had uncommitted changes, and the versions of Python
and the numerical packages. Recorded in every ``result.json``, ``sweep.json`` and benchmark JSON (the one
capture of this package) and printed in the reports."""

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


def provenance() -> dict[str, Any]:
    """``{"commit", "dirty", "versions"}``: the commit (``None`` outside a git checkout), whether the package
    folders had uncommitted changes (``None`` when unknown), and :func:`versions`."""
    commit = _git("rev-parse", "HEAD") or None
    status = _git("status", "--porcelain", "--untracked-files=no", "--", "mcpo_jax", "envs_jax")
    return {"commit": commit, "dirty": bool(status) if status is not None else None, "versions": versions()}


def provenance_text(prov: Any) -> str:
    """One line for a report: ``commit ...; jax 0.10.2, ...``; ``"not recorded"`` without a provenance."""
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
    return f"{head}; " + ", ".join(f"{k} {recorded[k]}" for k in names)
