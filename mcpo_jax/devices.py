"""Rows (seeds x grid points) laid out over devices: one sharding helper for every runner.

A run's rows are independent trainings, so they are split over a 1-D mesh of devices and each device
trains its own rows with no communication: ``jax.shard_map`` of ``jax.vmap`` over the one mesh axis
(:func:`jit_per_device`). Host arrays become global arrays with ``jax.make_array_from_callback`` (each
process builds only the shards of its own devices, so this also works across hosts) and come back with
:func:`to_host` (``process_allgather`` when there are several processes). Rows are padded to a multiple of
the device count with copies of the last row; the copies are dropped on the way back.

On the CPU, XLA shows one device unless told otherwise: :func:`use_host_devices` sets
``--xla_force_host_platform_device_count`` before JAX starts its backends.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

ROWS_AXIS = "rows"


def host_device_flags(xla_flags: str, n: int) -> str:
    """``xla_flags`` (an ``XLA_FLAGS`` value) with its host device count, if any, replaced by ``n``."""
    kept = [f for f in xla_flags.split() if "xla_force_host_platform_device_count" not in f]
    return " ".join([*kept, f"--xla_force_host_platform_device_count={n}"])


def use_host_devices(n: int) -> None:
    """Make the CPU platform show ``n`` devices. XLA reads the flag when the first computation starts JAX's
    backends, so this must run before any; raises ``ValueError`` otherwise, and for ``n < 1``."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"host_devices must be an integer >= 1, got {n!r}")
    from jax._src import xla_bridge  # no public API tells whether the backends have started

    if xla_bridge.backends_are_initialized():
        raise ValueError("host_devices must be set before JAX starts its backends")
    os.environ["XLA_FLAGS"] = host_device_flags(os.environ.get("XLA_FLAGS", ""), n)


def select_devices(devices: int | Sequence[jax.Device] | None, rows: int) -> tuple[jax.Device, ...]:
    """The devices a run of ``rows`` rows uses: ``None`` takes the most of ``jax.devices()`` that divide
    ``rows`` (no padding), an integer the first that many, a sequence those devices. Raises ``ValueError``
    naming ``devices`` before anything is compiled.

    In a multi-process run (``jax.distributed``) every process trains some rows: ``None`` takes every device
    of every process (rows padded to a multiple), an integer ``n`` (a multiple of the process count) the first
    ``n / process count`` devices of each process, and a sequence must hold devices of every process."""
    available = jax.devices()
    if jax.process_count() > 1:
        return _select_global(devices, available)
    if devices is None:
        n = max(d for d in range(1, len(available) + 1) if rows % d == 0)
        return tuple(available[:n])
    if isinstance(devices, bool):
        raise ValueError(f"devices must be an integer in [1, {len(available)}] or a list of jax devices, "
                         f"got {devices!r}")
    if isinstance(devices, (int, np.integer)):
        if not 1 <= devices <= len(available):
            raise ValueError(f"devices must be an integer in [1, {len(available)}] (jax.devices() here), "
                             f"got {devices!r}")
        return tuple(available[: int(devices)])
    devices = tuple(devices)
    if not devices or any(not isinstance(d, jax.Device) for d in devices) or len(set(devices)) != len(devices):
        raise ValueError(f"devices must be a non-empty sequence of distinct jax devices, got {devices!r}")
    return devices


def _select_global(devices: int | Sequence[jax.Device] | None,
                   available: Sequence[jax.Device]) -> tuple[jax.Device, ...]:
    procs = jax.process_count()
    if devices is None:
        return tuple(available)
    per_process = {p: [d for d in available if d.process_index == p] for p in range(procs)}
    fewest = min(len(v) for v in per_process.values())
    allowed = f"a multiple of the process count {procs} up to {procs * fewest}"
    if isinstance(devices, bool):
        raise ValueError(f"devices must be {allowed}, got {devices!r}")
    if isinstance(devices, (int, np.integer)):
        if not (1 <= devices <= procs * fewest and devices % procs == 0):
            raise ValueError(f"devices must be {allowed} in a run of {procs} processes (each process trains "
                             f"rows on the same number of its own devices), got {devices!r}")
        k = int(devices) // procs
        return tuple(d for p in range(procs) for d in per_process[p][:k])
    devices = tuple(devices)
    if not devices or any(not isinstance(d, jax.Device) for d in devices) or len(set(devices)) != len(devices):
        raise ValueError(f"devices must be a non-empty sequence of distinct jax devices, got {devices!r}")
    absent = sorted(set(range(procs)) - {d.process_index for d in devices})
    if absent:
        raise ValueError(f"devices must include devices of every process of the run; none of process(es) "
                         f"{', '.join(map(str, absent))}")
    return devices


def row_sharding(devices: Sequence[jax.Device]) -> NamedSharding:
    """Axis 0 split over ``devices`` (a 1-D mesh named ``rows``)."""
    return NamedSharding(Mesh(np.asarray(devices, dtype=object), (ROWS_AXIS,)), PartitionSpec(ROWS_AXIS))


def jit_per_device(fn: Callable[..., Any], sharding: NamedSharding) -> Any:
    """``jax.jit(jax.vmap(fn))`` with the rows (axis 0 of every argument and result) split over the devices of
    ``sharding`` and each device running its own rows (``jax.shard_map``): nothing crosses devices, and a
    ``batched_cond.run_if`` inside decides per device, on the rows that device holds."""
    batched = jax.vmap(fn)
    if sharding.mesh.size > 1:
        # check_vma off: every value inside is per device (nothing is reduced across devices), and the fill
        # branch of run_if's cond has no device-varying type to match the computed branch's.
        batched = jax.shard_map(batched, mesh=sharding.mesh, in_specs=sharding.spec, out_specs=sharding.spec,
                                check_vma=False)
    return jax.jit(batched, in_shardings=sharding, out_shardings=sharding)


def padded_rows(rows: int, sharding: NamedSharding) -> int:
    """``rows`` rounded up to a multiple of the device count."""
    n = sharding.mesh.size
    return -(-rows // n) * n


def shard_rows(x: Any, sharding: NamedSharding, padded: int) -> jax.Array:
    """A host array ``[rows, ...]`` as a global array ``[padded, ...]`` laid out by ``sharding``, padded with
    copies of the last row."""
    x = np.asarray(x)
    full = x[np.minimum(np.arange(padded), x.shape[0] - 1)]
    return jax.make_array_from_callback(full.shape, sharding, lambda index: full[index])


def to_host(tree: Any, rows: int) -> Any:
    """A pytree of global arrays as host NumPy arrays, padding rows dropped."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree_util.tree_map(lambda x: np.asarray(jax.device_get(x))[:rows], tree)
