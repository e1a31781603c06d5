"""Training runs on disk: seeds vmapped, chunked, checkpointed between chunks, resumable.

``train_seeds`` runs ``jit(vmap(run_chunk))`` over ``seeds`` keys (seed k uses ``PRNGKey(seed0 + k)``),
K iterations at a time, and after every chunk atomically saves the whole state plus the metrics so far
to ``out/checkpoint.npz``. Starting the same command again resumes from the last checkpoint; since a
chunk of K updates is the same scan as K steps of one long scan, the result is bit-identical to an
uninterrupted run. A checkpoint written for another configuration is refused unless ``force``.
"""

from __future__ import annotations

import csv
import io
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import envs_jax
from mcpo_jax import checkpoint
from mcpo_jax.config import Config, upgrade_config_dict
from mcpo_jax.train import METRICS, make_trainer

#: XLA compiler options of ``fast_compile``: backend (LLVM) optimisation off.
FAST_COMPILE = {"xla_backend_optimization_level": 0}


def run_spec(config: Config, env_name: str, env_overrides: dict[str, Any], seeds: int, seed0: int) -> dict:
    """What identifies a run (compared on resume)."""
    return {"config": config.to_dict(), "env": env_name, "env_overrides": _jsonable(env_overrides),
            "seeds": seeds, "seed0": seed0}


def upgrade_spec(spec: Any) -> Any:
    """A saved run spec with the Config fields added since it was written set as they were then."""
    if isinstance(spec, dict) and isinstance(spec.get("config"), dict):
        return dict(spec, config=upgrade_config_dict(spec["config"]))
    return spec


def _resolved(spec: Any) -> Any:
    """``spec`` with its env overrides replaced by the env they build (its params and static options),
    so that two override dicts giving the same env (e.g. one naming a default value) are the same run."""
    spec = upgrade_spec(spec)
    if not isinstance(spec, dict) or "env" not in spec or "env_overrides" not in spec:
        return spec
    try:
        env, params = envs_jax.make(spec["env"], **spec["env_overrides"])
    except (ValueError, TypeError):
        return spec
    leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    resolved = {jax.tree_util.keystr(path): np.asarray(x).tolist() for path, x in leaves}
    static = {k: getattr(env, k) for k in ("max_steps", "random_start") if hasattr(env, k)}
    return dict(spec, env_overrides={"params": resolved, "static": static})


def same_run(a: Any, b: Any) -> bool:
    """Whether two run specs describe the same computation."""
    return a == b or _resolved(a) == _resolved(b)


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(d, default=lambda x: np.asarray(x).tolist()))


def seed_keys(seeds: int, seed0: int = 0) -> jax.Array:
    """Keys ``[seeds, 2]``: seed ``k`` is ``PRNGKey(seed0 + k)`` (the same key for seed k in every run)."""
    return jax.vmap(jax.random.PRNGKey)(jnp.arange(seed0, seed0 + seeds))


class Progress:
    """A one-line progress bar on stderr: iteration, return and unsafe probability."""

    def __init__(self, total: int, label: str, enabled: bool = True, width: int = 24):
        self.total, self.label, self.enabled, self.width = total, label, enabled, width
        self.t0 = time.time()

    def show(self, done: int, metrics: dict[str, np.ndarray] | None) -> None:
        """Redraw the bar at ``done`` iterations, with the seed-mean return and unsafe probability of the
        last one (``metrics[name]`` is ``[seeds, done]``)."""
        if not self.enabled:
            return
        frac = done / max(self.total, 1)
        bar = "#" * int(self.width * frac) + "-" * (self.width - int(self.width * frac))
        extra = ""
        if metrics is not None and done > 0:
            ret = np.nanmean(metrics["return"][:, done - 1])
            unsafe = np.nanmean(metrics["unsafe_prob"][:, done - 1])
            extra = f" return {ret:9.2f}  unsafe_prob {unsafe:.3f}"
        sys.stderr.write(f"\r{self.label} [{bar}] {done}/{self.total}{extra}  {time.time() - self.t0:6.1f}s")
        if done >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def train_seeds(config: Config, env_name: str, env_overrides: dict[str, Any] | None = None, *,
                seeds: int = 10, seed0: int = 0, out: str | Path | None = None, chunk: int = 10,
                force: bool = False, progress: bool = True, label: str | None = None,
                fast_compile: bool = False, devices: int | None = None) -> dict[str, Any]:
    """Train ``seeds`` seeds together; returns ``{"state", "metrics", "timing", "env", "env_params"}``.

    ``metrics[name]`` has shape ``[seeds, num_iterations]``. With ``out`` set, the run checkpoints to
    ``out/checkpoint.npz`` after every chunk and resumes from it. ``fast_compile`` compiles with XLA's
    backend optimisation off (:data:`FAST_COMPILE`): about half the compile time and a few times the run
    time, for smoke tests whose runs are short; its results differ in the last bits from an optimised
    build, so a run must not be resumed under the other setting (the checkpoint spec records it).

    ``devices``: the seed axis is split over this many of ``jax.devices()`` (``seeds`` must be a multiple
    of it); ``None`` takes as many as divide ``seeds``. Each device trains its seeds with no communication.
    One device is a plain ``jit(vmap)``; with several the per-device batch is smaller, which changes the
    last bits of the results, so the spec records the count (a run resumes only on the same count).
    """
    env_overrides = dict(env_overrides or {})
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds must be an integer >= 1, got {seeds!r}")
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be an integer >= 1, got {chunk!r}")
    sharding = seed_sharding(seeds, devices)
    env, env_params = envs_jax.make(env_name, **env_overrides)
    trainer = make_trainer(config, env, env_params)
    spec = run_spec(config, env_name, env_overrides, seeds, seed0)
    if fast_compile:
        spec["fast_compile"] = True
    if sharding is not None:
        spec["devices"] = len(sharding.mesh.devices)
    total = config.num_iterations
    ckpt = Path(out) / "checkpoint.npz" if out is not None else None

    if out is not None and Path(out).exists() and not Path(out).is_dir():
        raise ValueError(f"out must be a directory, but {out} is a file")
    # Decide about an existing checkpoint before anything compiles.
    resume = False
    if ckpt is not None and ckpt.exists():
        try:
            meta = checkpoint.read_meta(ckpt)
        except checkpoint.CheckpointError as err:
            if not force:
                raise checkpoint.CheckpointError(f"{err}; use another --out or --force to start over") from err
            meta = {}
        if not same_run(meta.get("spec"), spec) and not force:
            raise ValueError(f"{ckpt} belongs to a different run (config, env or seeds differ); "
                             f"use another --out or --force to start over")
        resume = same_run(meta.get("spec"), spec)

    # Strong-typed state (no weak types), so that a fresh state and one loaded from a checkpoint have the
    # same types and every chunk of every run, resumed or not, runs the same compiled program.
    init = jit_per_device(lambda k: _strong(trainer.init(k)), sharding)
    keys = seed_keys(seeds, seed0)
    abstract = jax.eval_shape(init, keys)  # traces, compiles nothing
    t0 = time.time()
    state, metrics, done = None, _metrics_template(seeds, 0), 0
    if resume:
        try:
            (state, metrics), meta = checkpoint.load(ckpt, (abstract, _metrics_template(seeds, meta["done"])))
        except checkpoint.CheckpointError as err:
            if not force:
                raise checkpoint.CheckpointError(f"{err}; use another --out or --force to start over") from err
            state, metrics = None, _metrics_template(seeds, 0)
        else:
            metrics = {k: np.asarray(v) for k, v in metrics.items()}
            done = int(meta["done"])
    if state is None:
        state = init(keys)
        jax.block_until_ready(state)
    elif sharding is not None:
        state = jax.device_put(state, sharding)
    bar = Progress(total, label or f"{config.algo} {env_name}", progress)
    bar.show(done, metrics)
    compiled: dict[int, Any] = {}
    compile_s, run_s = 0.0, 0.0
    while done < total:
        k = min(chunk, total - done)
        if k not in compiled:
            tc = time.time()
            fn = jit_per_device(lambda s, k=k: trainer.run(s, None, None, k), sharding)
            compiled[k] = fn.lower(abstract).compile(FAST_COMPILE if fast_compile else None)
            compile_s += time.time() - tc
        tr = time.time()
        state, m = compiled[k](state)
        m = jax.device_get(m)
        run_s += time.time() - tr
        metrics = {name: np.concatenate([metrics[name], np.asarray(m[name])], axis=1) for name in METRICS}
        done += k
        if ckpt is not None:
            checkpoint.save(ckpt, (state, metrics), {"spec": spec, "done": done})
        bar.show(done, metrics)
    timing = {"compile_s": compile_s, "run_s": run_s, "wall_s": time.time() - t0,
              "env_steps": seeds * config.batch_size * total}
    result = {"state": state, "metrics": metrics, "timing": timing, "env": env, "env_params": env_params,
              "trainer": trainer, "spec": spec}
    if out is not None:
        write_outputs(Path(out), result)
    return result


def seed_sharding(seeds: int, devices: int | None = None) -> NamedSharding | None:
    """How ``seeds`` rows are laid out over ``devices`` of ``jax.devices()`` (``None``: as many as divide
    ``seeds``); ``None`` for one device. Raises ``ValueError`` before anything is compiled."""
    available = jax.devices()
    if devices is None:
        n = max(d for d in range(1, len(available) + 1) if seeds % d == 0)
    else:
        if isinstance(devices, bool) or not isinstance(devices, int) or not 1 <= devices <= len(available):
            raise ValueError(f"devices must be an integer in [1, {len(available)}] (jax.devices() here), "
                             f"got {devices!r}")
        if seeds % devices:
            raise ValueError(f"seeds ({seeds}) must be a multiple of devices ({devices})")
        n = devices
    if n == 1:
        return None
    return NamedSharding(Mesh(np.asarray(available[:n], dtype=object), ("seeds",)), PartitionSpec("seeds"))


def jit_per_device(fn: Callable[..., Any], sharding: NamedSharding | None) -> Any:
    """``jax.jit(jax.vmap(fn))`` with the rows (axis 0 of every argument and result) split over the devices of
    ``sharding`` and every device running its own rows: ``jax.shard_map`` over the one mesh axis, so nothing
    crosses devices and a ``batched_cond.run_if`` inside decides per device (on the seeds each device
    holds). ``None``: one device, plain ``jax.jit(jax.vmap(fn))``."""
    batched = jax.vmap(fn)
    if sharding is not None:
        # check_vma off: every value inside is per device (nothing is ever reduced across devices), and the
        # fill branch of run_if's cond has no device-varying type to match the computed branch's.
        batched = jax.shard_map(batched, mesh=sharding.mesh, in_specs=sharding.spec, out_specs=sharding.spec,
                                check_vma=False)
    return jax.jit(batched, in_shardings=sharding, out_shardings=sharding)


def _strong(tree: Any) -> Any:
    """``tree`` with every weakly typed leaf made strongly typed (values unchanged)."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=jnp.result_type(x)), tree)


def _metrics_template(seeds: int, done: int) -> dict[str, np.ndarray]:
    return {k: np.zeros((seeds, done), np.float32) for k in METRICS}


def write_outputs(out: Path, result: dict[str, Any]) -> None:
    """``config.json``, ``metrics.json``, ``metrics.csv`` and ``params.npz`` (final parameters)."""
    out.mkdir(parents=True, exist_ok=True)
    metrics = result["metrics"]
    checkpoint.atomic_write_text(out / "config.json", json.dumps(result["spec"], indent=2, sort_keys=True))
    payload = {k: np.asarray(v).tolist() for k, v in metrics.items()}
    checkpoint.atomic_write_text(out / "metrics.json", json.dumps(payload, allow_nan=True))
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["seed", "iteration", *METRICS])
    seeds, iters = metrics["return"].shape
    for s in range(seeds):
        for i in range(iters):
            w.writerow([s, i, *(f"{float(metrics[k][s, i]):.6g}" for k in METRICS)])
    checkpoint.atomic_write_text(out / "metrics.csv", buf.getvalue())
    checkpoint.save(out / "params.npz", result["state"].params, {"spec": result["spec"], "what": "params"})
