"""Rows (seeds x grid points) laid out over devices, each device running the one-device program.

A run's rows are independent trainings. They are split over the run's devices in contiguous blocks of
``per_device`` rows (padded with copies of the last row), and every device runs the same single-device program
on its block: ``jax.lax.map`` of the per-row function, one row after another (:func:`compile_rows`). A row's
program is therefore the program of that row trained alone, whatever the number of rows beside it, of
devices or of processes, and so are its bits: a seed trained alone, among other seeds, as a point of a sweep,
on any device count or as a row of a multi-process run gives the same parameters and metrics to the bit.
Two designs that looked simpler do not have that property, measured on this package's update: ``jax.vmap``
over the rows (XLA rounds the batched gradient contractions of the policy step and the value fits
differently for another batch size), and one program over a device mesh (``shard_map``: XLA's SPMD pipeline
simplifies some divisions of the value fit differently from a one-device program). ``docs/design.md``
("Bits that depend only on config and seed") has the measurements.

``vmap_rows`` > 1 is a speed option for accelerators: each device maps over blocks of that many rows, each
block ``jax.vmap``-ed; the bits then depend on ``vmap_rows`` (and only on it).

On the CPU, XLA shows one device unless told otherwise: :func:`use_host_devices` sets
``--xla_force_host_platform_device_count`` before JAX starts its backends. Each device's program is compiled
for that device (one compilation per device; they run in parallel threads), and the devices run their
blocks concurrently (JAX dispatches asynchronously). In a multi-process run every process compiles and runs
the blocks of its own devices, and :func:`to_host` gathers the rows of every process.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np

from mcpo_jax.config import check_int

#: XLA compiler options of ``fast_compile`` (:func:`compile_rows`' ``options``): backend (LLVM) optimisation off.
FAST_COMPILE = {"xla_backend_optimization_level": 0}


def host_device_flags(xla_flags: str, n: int) -> str:
    """``xla_flags`` (an ``XLA_FLAGS`` value) with its host device count, if any, replaced by ``n``."""
    kept = [f for f in xla_flags.split() if "xla_force_host_platform_device_count" not in f]
    return " ".join([*kept, f"--xla_force_host_platform_device_count={n}"])


def use_host_devices(n: int) -> None:
    """Make the CPU platform show ``n`` devices. XLA reads the flag when the first computation starts JAX's
    backends, so this must run before any; raises ``ValueError`` otherwise, and for ``n < 1``."""
    check_int("host_devices", n)
    from jax._src import xla_bridge  # no public API tells whether the backends have started

    if xla_bridge.backends_are_initialized():
        raise ValueError("host_devices must be set before JAX starts its backends")
    os.environ["XLA_FLAGS"] = host_device_flags(os.environ.get("XLA_FLAGS", ""), n)


def select_devices(devices: int | Sequence[jax.Device] | None, rows: int) -> tuple[jax.Device, ...]:
    """The devices a run of ``rows`` rows uses: ``None`` takes the most of ``jax.devices()`` that divide
    ``rows`` (no padding), an integer the first that many, a sequence those devices. Raises ``ValueError``
    naming ``devices`` before anything is compiled.

    In a multi-process run (``jax.distributed``) every process trains some rows on the same number of its own
    devices: ``None`` takes every device of every process (rows padded to a multiple), an integer ``n`` (a
    multiple of the process count) the first ``n / process count`` devices of each process, and a sequence must
    hold as many devices of every process. The devices come back ordered by process."""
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
    return _distinct_devices(devices)


def _distinct_devices(devices: Sequence[jax.Device]) -> tuple[jax.Device, ...]:
    devices = tuple(devices)
    if not devices or any(not isinstance(d, jax.Device) for d in devices) or len(set(devices)) != len(devices):
        raise ValueError(f"devices must be a non-empty sequence of distinct jax devices, got {devices!r}")
    return devices


def _select_global(devices: int | Sequence[jax.Device] | None,
                   available: Sequence[jax.Device]) -> tuple[jax.Device, ...]:
    procs = jax.process_count()
    per_process = {p: [d for d in available if d.process_index == p] for p in range(procs)}
    fewest = min(len(v) for v in per_process.values())
    if devices is None:
        return tuple(d for p in range(procs) for d in per_process[p][:fewest])
    allowed = f"a multiple of the process count {procs} up to {procs * fewest}"
    if isinstance(devices, bool):
        raise ValueError(f"devices must be {allowed}, got {devices!r}")
    if isinstance(devices, (int, np.integer)):
        if not (1 <= devices <= procs * fewest and devices % procs == 0):
            raise ValueError(f"devices must be {allowed} in a run of {procs} processes (each process trains "
                             f"rows on the same number of its own devices), got {devices!r}")
        k = int(devices) // procs
        return tuple(d for p in range(procs) for d in per_process[p][:k])
    devices = _distinct_devices(devices)
    counts = [sum(d.process_index == p for d in devices) for p in range(procs)]
    if len(set(counts)) != 1:
        raise ValueError(f"devices must hold as many devices of every process of the run (each process trains "
                         f"rows on the same number of its own devices); per process: {counts}")
    return tuple(sorted(devices, key=lambda d: d.process_index))


@dataclasses.dataclass(frozen=True)
class Layout:
    """``rows`` rows over ``devices`` (every process's), in contiguous blocks of ``per_device`` rows; device
    ``i`` holds rows ``i * per_device ..``, padded with copies of the last row. ``vmap_rows`` rows are vmapped
    together (1: every row alone)."""

    devices: tuple[jax.Device, ...]
    rows: int
    vmap_rows: int = 1

    @property
    def per_device(self) -> int:
        """Rows per device: ``rows / len(devices)`` rounded up to a multiple of ``vmap_rows``."""
        n = -(-self.rows // len(self.devices))
        return -(-n // self.vmap_rows) * self.vmap_rows

    @property
    def padded(self) -> int:
        return self.per_device * len(self.devices)

    @property
    def local(self) -> tuple[int, ...]:
        """Indices (into ``devices``) of this process's devices."""
        me = jax.process_index()
        return tuple(i for i, d in enumerate(self.devices) if d.process_index == me)


def layout(devices: Sequence[jax.Device], rows: int, vmap_rows: int = 1) -> Layout:
    """The :class:`Layout` of ``rows`` rows over ``devices``; ``vmap_rows`` an integer >= 1."""
    return Layout(tuple(devices), int(rows), check_int("vmap_rows", vmap_rows))


def put(lay: Layout, tree: Any) -> list[Any]:
    """A host pytree of arrays ``[rows, ...]`` as one pytree ``[per_device, ...]`` per local device (in
    ``lay.local`` order), committed to that device."""
    index = np.minimum(np.arange(lay.padded), lay.rows - 1)

    def block(x: Any, i: int) -> np.ndarray:
        return np.asarray(x)[index[i * lay.per_device:(i + 1) * lay.per_device]]

    return [jax.device_put(jax.tree_util.tree_map(lambda x, i=i: block(x, i), tree), lay.devices[i])
            for i in lay.local]


def to_host(lay: Layout, parts: Sequence[Any]) -> Any:
    """Per-local-device pytrees (from :func:`put` or a :func:`compile_rows` program) as one host pytree of NumPy
    arrays ``[rows, ...]``, padding dropped; every process's rows in a multi-process run (a collective)."""
    parts = jax.device_get(list(parts))
    tree = jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *parts)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[: lay.rows], tree)


def map_rows(fn: Callable[..., Any], vmap_rows: int = 1) -> Callable[..., Any]:
    """``fn`` (one row's arguments -> one row's results) over a leading axis of rows: ``jax.lax.map``, so every
    row runs the program of a row alone; with ``vmap_rows`` > 1, over blocks of that many rows, each vmapped
    (the leading axis must then be a multiple of ``vmap_rows``)."""
    if vmap_rows == 1:
        return lambda *args: jax.lax.map(lambda a: fn(*a), args)

    def mapped(*args: Any) -> Any:
        blocks = jax.tree_util.tree_map(lambda x: x.reshape((-1, vmap_rows) + x.shape[1:]), args)
        out = jax.lax.map(lambda a: jax.vmap(fn)(*a), blocks)
        return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), out)

    return mapped


def compile_rows(lay: Layout, fn: Callable[..., Any], *parts: Sequence[Any],
                 options: dict[str, Any] | None = None) -> Callable[..., list[Any]]:
    """``fn`` per row (:func:`map_rows`), compiled for each local device on that device's arguments ``parts``
    (each a list over the local devices, as :func:`put` gives). Returns ``call(*parts) -> [outputs per local
    device]``; the devices run concurrently. The local devices' programs compile in parallel threads."""
    mapped = jax.jit(map_rows(fn, lay.vmap_rows))

    def one(i: int) -> Any:
        return mapped.lower(*(p[i] for p in parts)).compile(options)

    n = len(lay.local)
    if n == 1:
        exes = [one(0)]
    else:
        with concurrent.futures.ThreadPoolExecutor(max_workers=n) as pool:
            exes = list(pool.map(one, range(n)))

    def call(*args: Sequence[Any]) -> list[Any]:
        return [exe(*(a[i] for a in args)) for i, exe in enumerate(exes)]

    return call
