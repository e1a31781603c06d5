"""Sweeps: seeds x any traceable parameters in one compiled program, sharded over devices.

``sweep(config, env_name, env_overrides, grid, seeds)`` trains every point of the Cartesian product of
``grid`` (e.g. ``{"unsafe_reward": [0, -500, -5000], "delta": [0.1, 0.2]}``) for ``seeds`` seeds. A grid
field is either a traceable Config field (``mcpo_jax.config.TRACEABLE``: ``delta``, ``gamma``, ...) or a
numeric scalar field of the env's params pytree (``unsafe_reward``, ``rho``, ``goal_radius``, ...).
Because all of these are pytree leaves, a point is just data: the grid x seeds is flattened into one
leading "rows" axis of ``P * S`` rows (point-major, seed fastest), and training is one
``jit(vmap(...))`` over that axis: one compilation for the whole sweep, whatever its size.

Sharding. The rows axis is laid out over a 1-D ``jax.sharding.Mesh`` of ``devices`` (default
``jax.devices()``) with ``NamedSharding(mesh, PartitionSpec("rows"))``; the inputs (seed keys and the
swept values) are built with ``jax.make_array_from_callback`` and every program is jitted with that
sharding for its outputs, so XLA runs each device's rows on that device (the rows are independent: no
collectives). When ``P * S`` is not a multiple of the device count the rows are padded with copies of
the last row and the copies are dropped from every result. The same call therefore runs on

* one CPU (the default: one device);
* several GPUs/TPUs of one host (all of ``jax.devices()``; pass ``devices=`` to use a subset);
* several CPU "devices" for testing: ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` in the
  environment before jax is imported;
* several hosts: start the same program on every host and call ``jax.distributed.initialize()``
  (coordinator address, number of processes and process id as arguments or from the cluster's
  environment, e.g. SLURM) before anything else touches jax; ``mcpo sweep --distributed`` does this.
  Every process makes the same ``sweep`` call. ``jax.devices()`` then lists every host's devices, each
  process builds only the shards of its own devices, results are gathered to every process with
  ``multihost_utils.process_allgather``, and only process 0 writes files (``out`` must be on a
  filesystem all hosts see, for resuming). For example, on each of 2 hosts::

      mcpo sweep --distributed --coordinator host0:1234 --num-processes 2 --process-id 0 \\
          --env LakeWorld --unsafe-rewards 0,-500,-5000 --out /shared/sweeps/lake   # --process-id 1 on host1

  (under SLURM, Open MPI, Kubernetes or a TPU pod ``--distributed`` alone is enough: jax finds them).

Decisions.

* Common random numbers: seed ``k`` uses ``PRNGKey(seed0 + k)`` (as ``runs.train_seeds``) at every
  point, so points differ only by their swept values. This makes MCPO's invariance to the unsafe reward
  exact (every metric but ``return`` and every parameter are bit-identical across unsafe rewards) and
  makes each row equal to a separate ``trainer.train(key, hp, env_params)`` of that point.
* A swept Config field is set to its first grid value in the stored config and a swept env field is
  dropped from the stored env overrides (the grid sets it per point), so equal sweeps have equal specs.
* ``env_overrides`` may hold static env options (``max_steps``, ``random_start``); those, and static
  Config fields (``num_envs``, ``algo``, ...), cannot be swept in one program: a grid naming them raises
  ``ValueError`` (run one sweep per value). Values are validated by building the Config / env of every
  value before anything is compiled, so out-of-range values fail like they do in ``Config`` / ``make``.
* After training, the final policy of every row is evaluated (``evaluate.evaluate``, stochastic
  policy, ``eval_episodes`` episodes) twice: with every risk set to 0 (the paper's task performance,
  ``task``) and with the true risk (``eval``: the achieved unsafe probability), keys
  ``fold_in(PRNGKey(seed0 + k), EVAL_SALT)`` at every point.
* With ``out``, the run checkpoints ``out/checkpoint.npz`` after every ``chunk`` iterations (the
  unpadded state, so a checkpoint can be resumed on another number of devices) and resumes from it, as
  ``runs.train_seeds`` does; a chunk of K updates is the same scan as K steps of one scan, so a resumed
  sweep equals an uninterrupted one bit for bit on the same devices. The compiled programs are cached
  per (config, env, grid fields, devices), so repeated sweeps of the same shape do not recompile.

Command line (``mcpo sweep``): one sweep per algorithm, then the figures of the paper's claim::

    mcpo sweep --env LakeWorld --algo cpo,mcpo --unsafe-rewards 0,-10,-100,-500,-1000,-5000 \\
        --deltas 0.2 --seeds 10 --out results/sweeps/lake_unsafe_reward
    mcpo sweep --env CoastWorld --deltas 0.05,0.1,0.2,0.3,0.5 --out results/sweeps/coast_delta
    mcpo sweep --quick --out /tmp/sweep_quick          # tiny sizes, a minute or two on a CPU

writes ``out/{cpo,mcpo}/`` (``checkpoint.npz``, ``params.npz``, ``sweep.json``), ``out/sweep.csv`` (one
row per algorithm, point and seed), ``out/sweep.json`` (everything, per point: mean and standard error
over seeds) and, for a swept ``unsafe_reward``, ``out/unsafe_reward.png`` (rho = 0 task performance and
unsafe probability against the unsafe reward, symlog axis), for a swept ``delta``, ``out/delta.png``
(achieved unsafe probability against the bound 1 - delta), and ``out/<field>.png`` for any other swept
field. Every file is written atomically (temporary file, then ``os.replace``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import difflib
import functools
import io
import itertools
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import envs_jax
from mcpo_jax import checkpoint
from mcpo_jax.config import TRACEABLE, Config
from mcpo_jax.evaluate import evaluate
from mcpo_jax.runs import Progress, jit_per_device, seed_keys
from mcpo_jax.train import METRICS, Trainer, make_trainer

Array = jax.Array

#: Folded into each seed's key for the final evaluations (so they do not reuse training randomness).
EVAL_SALT = 0x5EED
#: The unsafe rewards of the paper's figure (Sec. 5.1).
PAPER_UNSAFE_REWARDS = (0.0, -10.0, -100.0, -500.0, -1000.0, -5000.0)
#: Per-row evaluation results: ``task`` at rho = 0, ``eval`` with the true risk.
EVAL_FIELDS = ("return", "unsafe_prob", "goal_prob", "length")
ROWS_AXIS = "rows"


# ----------------------------------------------------------------------------------------------
# The grid


class Axis(NamedTuple):
    """One swept field: ``kind`` is ``"config"`` (a HyperParams leaf) or ``"env"`` (an env params leaf)."""

    name: str
    kind: str
    values: np.ndarray  # [n], as given (float64; int64 for integer env fields)
    dtype: Any  # of the traced leaf: float32 (int32 for integer env fields)


def _env_param_fields(env_params: Any) -> dict[str, Any]:
    """The pytree (traceable) fields of an env params dataclass, name -> default value."""
    return {f.name: getattr(env_params, f.name) for f in dataclasses.fields(env_params)
            if f.metadata.get("pytree_node", True)}


def validate_grid(config: Config, env_name: str, env_overrides: Mapping[str, Any] | None,
                  grid: Mapping[str, Sequence[float]] | None) -> list[Axis]:
    """Check a sweep spec; return its axes in ``grid`` order. Raises ``ValueError`` naming the bad field
    (unknown, static, not a numeric scalar, empty list, non-finite or out-of-range value) before anything
    is compiled."""
    if not isinstance(config, Config):
        raise ValueError(f"config must be an mcpo_jax.config.Config, got {type(config).__name__}")
    env_overrides = dict(env_overrides or {})
    env, base_ep = envs_jax.make(env_name, **env_overrides)  # bad names / overrides raise here
    grid = {} if grid is None else grid
    if not isinstance(grid, Mapping):
        raise ValueError(f"grid must be a dict of field name -> list of values, got {type(grid).__name__}")
    config_fields = {f.name for f in dataclasses.fields(Config)}
    env_fields = _env_param_fields(base_ep)
    sweepable = sorted(set(TRACEABLE) | {n for n, v in env_fields.items() if _numeric_scalar(v)})
    raw_env = getattr(env, "unwrapped", env)
    axes = []
    for name, values in grid.items():
        if not isinstance(name, str):
            raise ValueError(f"grid field names must be strings, got {name!r}")
        if name in TRACEABLE:
            kind = "config"
        elif name in env_fields:
            if not _numeric_scalar(env_fields[name]):
                shape = np.shape(env_fields[name]) if _is_array_like(env_fields[name]) else "a pytree"
                raise ValueError(f"grid field {name!r} of {env_name} is not a numeric scalar ({shape}); "
                                 f"sweepable fields: {', '.join(sweepable)}")
            kind = "env"
        elif name in config_fields:
            raise ValueError(f"grid field {name!r} is a static Config field (it fixes shapes or the compiled "
                             f"program); run one sweep per value. Sweepable: {', '.join(sweepable)}")
        elif hasattr(raw_env, name) and not callable(getattr(raw_env, name)):
            raise ValueError(f"grid field {name!r} is a static option of {env_name} (it fixes shapes or the "
                             f"compiled program); set it in env_overrides and run one sweep per value. "
                             f"Sweepable: {', '.join(sweepable)}")
        else:
            hint = difflib.get_close_matches(name, sweepable, n=1)
            extra = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise ValueError(f"grid field {name!r} does not exist{extra}; sweepable fields of {env_name}: "
                             f"{', '.join(sweepable)}")
        if isinstance(values, (str, bytes)) or not isinstance(values, (Sequence, np.ndarray)):
            raise ValueError(f"grid field {name!r} must be a list of numbers, got {values!r}")
        values = list(np.asarray(values).ravel()) if isinstance(values, np.ndarray) else list(values)
        if not values:
            raise ValueError(f"grid field {name!r} has an empty list of values")
        for v in values:
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ValueError(f"grid field {name!r}: values must be numbers, got {v!r}")
            if not math.isfinite(float(v)):
                raise ValueError(f"grid field {name!r}: values must be finite, got {v!r}")
        if kind == "config":
            for v in values:
                try:
                    config.replace(**{name: float(v)})
                except ValueError as err:
                    raise ValueError(f"grid field {name!r}: {err}") from None
            arr, dtype = np.asarray(values, np.float64), np.float32
        else:
            integer = np.issubdtype(np.asarray(env_fields[name]).dtype, np.integer)
            if integer and any(float(v) != int(v) for v in values):
                raise ValueError(f"grid field {name!r} is an integer field; got {values!r}")
            for v in values:
                try:
                    envs_jax.make(env_name, **dict(env_overrides, **{name: int(v) if integer else float(v)}))
                except ValueError as err:
                    raise ValueError(f"grid field {name!r}: {err}") from None
            arr = np.asarray(values, np.int64 if integer else np.float64)
            dtype = np.int32 if integer else np.float32
        axes.append(Axis(name, kind, arr, dtype))
    return axes


def _is_array_like(x: Any) -> bool:
    return isinstance(x, (int, float, np.ndarray, np.generic, jax.Array))


def _numeric_scalar(x: Any) -> bool:
    if not _is_array_like(x) or isinstance(x, bool):
        return False
    a = np.asarray(x)
    return a.ndim == 0 and (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer))


def grid_points(axes: Sequence[Axis]) -> dict[str, np.ndarray]:
    """The Cartesian product, point-major in ``axes`` order (last axis fastest): name -> ``[P]``."""
    if not axes:
        return {}
    idx = list(itertools.product(*(range(len(a.values)) for a in axes)))
    return {a.name: a.values[np.asarray([i[j] for i in idx])] for j, a in enumerate(axes)}


# ----------------------------------------------------------------------------------------------
# Compiled programs (cached)


class _Programs:
    """Jitted init / run-chunk / evaluation over the rows axis, their compiled executables by shape."""

    def __init__(self, config: Config, env_name: str, overrides: dict[str, Any], hp_names: tuple[str, ...],
                 env_names: tuple[str, ...], devices: tuple[jax.Device, ...], eval_episodes: int):
        env, base_ep = envs_jax.make(env_name, **overrides)
        self.trainer: Trainer = make_trainer(config, env, base_ep)
        self.env_params = base_ep
        self.mesh = Mesh(np.asarray(devices, dtype=object), (ROWS_AXIS,))
        self.sharding = NamedSharding(self.mesh, PartitionSpec(ROWS_AXIS))
        trainer = self.trainer
        base_hp = config.hyperparams()

        def point(values: dict[str, Array]):
            hp = base_hp.replace(**{n: values[n] for n in hp_names})
            ep = base_ep.replace(**{n: values[n] for n in env_names})
            return hp, ep

        def init_row(key: Array, values: dict[str, Array]):
            return trainer.init(key, *point(values))

        def run_row(state: Any, values: dict[str, Array], k: int):
            return trainer.run(state, *point(values), k)

        def eval_row(policy_params: Any, key: Array, values: dict[str, Array]) -> dict[str, Array]:
            _, ep = point(values)
            k_task, k_risk = jax.random.split(jax.random.fold_in(key, EVAL_SALT))
            out = {}
            for prefix, k, zero in (("task", k_task, True), ("eval", k_risk, False)):
                ev = evaluate(trainer.env, ep, trainer.policy, policy_params, k, num_episodes=eval_episodes,
                              zero_risk=zero)
                out[f"{prefix}/return"] = jnp.mean(ev["return"])
                out[f"{prefix}/unsafe_prob"] = jnp.mean(ev["unsafe"].astype(jnp.float32))
                out[f"{prefix}/goal_prob"] = jnp.mean(ev["goal"].astype(jnp.float32))
                out[f"{prefix}/length"] = jnp.mean(ev["length"].astype(jnp.float32))
            return out

        rows = self.sharding
        self._jitted = {
            "init": jit_per_device(init_row, rows),
            "eval": jit_per_device(eval_row, rows),
        }
        self._run_row = run_row
        self._compiled: dict[tuple, Any] = {}

    def get(self, what: str, args: tuple, k: int = 0) -> tuple[Any, float]:
        """The compiled executable of ``what`` (``init``, ``run`` with chunk length ``k``, ``eval``) for
        these argument shapes, and the seconds spent compiling it now (0 when cached)."""
        shapes = tuple((x.shape, str(x.dtype)) for x in jax.tree_util.tree_leaves(args))
        key = (what, k, shapes)
        if key in self._compiled:
            return self._compiled[key], 0.0
        if what == "run":
            fn = jit_per_device(functools.partial(self._run_row, k=k), self.sharding)
        else:
            fn = self._jitted[what]
        t0 = time.perf_counter()
        compiled = fn.lower(*args).compile()
        self._compiled[key] = compiled
        return compiled, time.perf_counter() - t0


@functools.lru_cache(maxsize=8)
def _programs(config: Config, env_name: str, overrides_json: str, hp_names: tuple[str, ...],
              env_names: tuple[str, ...], devices: tuple[jax.Device, ...], eval_episodes: int) -> _Programs:
    return _Programs(config, env_name, json.loads(overrides_json), hp_names, env_names, devices, eval_episodes)


# ----------------------------------------------------------------------------------------------
# Host <-> sharded arrays


def _pad_index(rows: int, padded: int) -> np.ndarray:
    return np.minimum(np.arange(padded), rows - 1)


def _shard(x: Any, sharding: NamedSharding, padded: int) -> Array:
    """A host array ``[rows, ...]`` as a global array ``[padded, ...]`` laid out by ``sharding`` (each
    process builds only its own devices' shards, so this also works across hosts)."""
    x = np.asarray(x)
    full = x[_pad_index(x.shape[0], padded)]
    return jax.make_array_from_callback(full.shape, sharding, lambda index: full[index])


def _to_host(tree: Any, rows: int) -> Any:
    """Gather a pytree of global arrays to host NumPy arrays and drop the padding rows."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree_util.tree_map(lambda x: np.asarray(jax.device_get(x))[:rows], tree)


def _jsonable(x: Any) -> Any:
    return json.loads(json.dumps(x, default=lambda v: np.asarray(v).tolist()))


def _check_int(name: str, value: Any, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {value!r}")
    return int(value)


# ----------------------------------------------------------------------------------------------
# The sweep


def sweep(config: Config, env_name: str, env_overrides: Mapping[str, Any] | None = None,
          grid: Mapping[str, Sequence[float]] | None = None, seeds: int = 1, seed0: int = 0,
          devices: Sequence[jax.Device] | None = None, *, out: str | Path | None = None,
          chunk: int | None = None, eval_episodes: int = 1000, force: bool = False, progress: bool = False,
          label: str | None = None) -> dict[str, Any]:
    """Train every point of ``grid`` x ``seeds`` seeds in one sharded program; see the module docstring.

    Returns a dict with ``axes`` (grid field names), ``grid`` (name -> values), ``shape`` (the grid's
    shape), ``metrics`` (name -> ``[*shape, seeds, num_iterations]``), ``params`` (the final parameters,
    leaves ``[*shape, seeds, ...]``; ``params["policy"]`` is the policy), ``task`` and ``eval`` (name ->
    ``[*shape, seeds]``: mean ``return``, ``unsafe_prob``, ``goal_prob``, ``length`` of ``eval_episodes``
    episodes of the final stochastic policy at rho = 0 and with the true risk), ``timing``,
    ``num_devices``, ``rows``, ``padded_rows``, ``spec``, ``config``, ``env_params``.
    ``chunk``: iterations per compiled call (default: all; with ``out``, a checkpoint after each).
    """
    env_overrides = dict(env_overrides or {})
    axes = validate_grid(config, env_name, env_overrides, grid)
    seeds = _check_int("seeds", seeds, 1)
    seed0 = _check_int("seed0", seed0, 0)
    eval_episodes = _check_int("eval_episodes", eval_episodes, 1)
    total = config.num_iterations
    chunk = total if chunk is None else _check_int("chunk", chunk, 1)
    if devices is None:
        devices = jax.devices()
    devices = tuple(devices)
    if not devices or any(not isinstance(d, jax.Device) for d in devices) or len(set(devices)) != len(devices):
        raise ValueError(f"devices must be a non-empty sequence of distinct jax devices, got {devices!r}")

    hp_axes = [a for a in axes if a.kind == "config"]
    env_axes = [a for a in axes if a.kind == "env"]
    config = config.replace(**{a.name: float(a.values[0]) for a in hp_axes})
    overrides = {k: v for k, v in env_overrides.items() if k not in {a.name for a in env_axes}}
    overrides_json = json.dumps(_jsonable(overrides), sort_keys=True)
    spec = _jsonable({"config": config.to_dict(), "env": env_name, "env_overrides": overrides,
                      "grid": {a.name: a.values.tolist() for a in axes}, "seeds": seeds, "seed0": seed0,
                      "eval_episodes": eval_episodes})
    ckpt = Path(out) / "checkpoint.npz" if out is not None else None
    resume = False
    if ckpt is not None and ckpt.exists():  # checked before anything compiles
        resume = checkpoint.read_meta(ckpt).get("spec") == spec
        if not resume and not force:
            raise ValueError(f"{ckpt} belongs to a different sweep (config, env, grid or seeds differ); "
                             f"use another out or force=True to start over")

    progs = _programs(config, env_name, overrides_json, tuple(a.name for a in hp_axes),
                      tuple(a.name for a in env_axes), devices, eval_episodes)

    shape = tuple(len(a.values) for a in axes)
    num_points = int(np.prod(shape, dtype=np.int64))
    rows = num_points * seeds
    padded = -(-rows // len(devices)) * len(devices)
    points = grid_points(axes)
    dtypes = {a.name: a.dtype for a in axes}
    row_values = {n: np.repeat(v, seeds).astype(dtypes[n]) for n, v in points.items()}
    row_keys = np.tile(np.asarray(seed_keys(seeds, seed0)), (num_points, 1))
    put = functools.partial(_shard, sharding=progs.sharding, padded=padded)
    keys_d = put(row_keys)
    values_d = {n: put(v) for n, v in row_values.items()}

    t_start = time.perf_counter()
    compile_s = run_s = 0.0
    init_fn, dt = progs.get("init", (keys_d, values_d))
    compile_s += dt
    state = init_fn(keys_d, values_d)
    metrics = {k: np.zeros((rows, 0), np.float32) for k in METRICS}
    done = 0
    writer = jax.process_index() == 0
    if resume:
        meta = checkpoint.read_meta(ckpt)
        template = (_to_host(state, rows), {k: np.zeros((rows, int(meta["done"])), np.float32) for k in METRICS})
        (host_state, metrics), meta = checkpoint.load(ckpt, template)
        metrics = {k: np.asarray(v) for k, v in metrics.items()}
        state = jax.tree_util.tree_map(put, host_state)
        done = int(meta["done"])
    bar = Progress(total, label or f"sweep {config.algo} {env_name} ({rows} runs)", progress)
    bar.show(done, metrics)
    while done < total:
        k = min(chunk, total - done)
        run_fn, dt = progs.get("run", (state, values_d), k)
        compile_s += dt
        t0 = time.perf_counter()
        state, m = run_fn(state, values_d)
        m = _to_host(m, rows)
        run_s += time.perf_counter() - t0
        metrics = {name: np.concatenate([metrics[name], m[name]], axis=1) for name in METRICS}
        done += k
        if ckpt is not None:
            host_state = _to_host(state, rows)
            if writer:
                checkpoint.save(ckpt, (host_state, metrics), {"spec": spec, "done": done})
        bar.show(done, metrics)

    eval_args = (state.params["policy"], keys_d, values_d)
    eval_fn, dt = progs.get("eval", eval_args)
    compile_s += dt
    t0 = time.perf_counter()
    ev = _to_host(eval_fn(*eval_args), rows)
    eval_s = time.perf_counter() - t0
    params = _to_host(state.params, rows)

    def grid_shape(x: np.ndarray) -> np.ndarray:
        return x.reshape(shape + (seeds,) + x.shape[1:])

    result = {
        "axes": [a.name for a in axes],
        "grid": {a.name: a.values.tolist() for a in axes},
        "shape": shape,
        "seeds": seeds,
        "metrics": {k: grid_shape(v) for k, v in metrics.items()},
        "params": jax.tree_util.tree_map(grid_shape, params),
        "task": {f: grid_shape(ev[f"task/{f}"]) for f in EVAL_FIELDS},
        "eval": {f: grid_shape(ev[f"eval/{f}"]) for f in EVAL_FIELDS},
        "timing": {"compile_s": compile_s, "run_s": run_s, "eval_s": eval_s,
                   "wall_s": time.perf_counter() - t_start,
                   "env_steps": rows * config.batch_size * total},
        "num_devices": len(devices),
        "devices": [str(d) for d in devices],
        "rows": rows,
        "padded_rows": padded,
        "spec": spec,
        "config": config,
        "env_params": progs.env_params,
    }
    if out is not None and writer:
        _write_sweep(Path(out), result)
    return result


def _nan_to_none(x: Any) -> Any:
    """Nested lists of floats with NaN/inf replaced by ``None`` (standard JSON)."""
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    return x if isinstance(x, (int, str)) or x is None or math.isfinite(x) else None


def _write_sweep(out: Path, result: dict[str, Any]) -> None:
    """``sweep.json`` (spec, grid, per-iteration metrics, evaluations, timing) and ``params.npz``."""
    payload = {k: result[k] for k in ("spec", "axes", "grid", "seeds", "timing", "num_devices", "rows")}
    payload["shape"] = list(result["shape"])
    for part in ("metrics", "task", "eval"):
        payload[part] = {k: _nan_to_none(np.asarray(v, np.float64).tolist()) for k, v in result[part].items()}
    checkpoint.atomic_write_text(out / "sweep.json", json.dumps(payload))
    checkpoint.save(out / "params.npz", result["params"], {"spec": result["spec"], "what": "params"})


# ----------------------------------------------------------------------------------------------
# Tables and figures over algorithms


def summary_rows(results: Mapping[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per algorithm, point and seed: the swept values, the evaluations and the last iteration's
    training metrics (``final_<metric>``)."""
    out = []
    for algo, res in results.items():
        axes, shape, seeds = res["axes"], tuple(res["shape"]), res["seeds"]
        for idx in itertools.product(*(range(n) for n in shape)):
            for s in range(seeds):
                row: dict[str, Any] = {"algo": algo}
                row.update({name: res["grid"][name][i] for name, i in zip(axes, idx, strict=True)})
                row["seed"] = res["spec"]["seed0"] + s
                for part in ("task", "eval"):
                    row.update({f"{part}_{f}": float(res[part][f][idx + (s,)]) for f in EVAL_FIELDS})
                for m in ("return", "unsafe_prob", "safe_return", "cost_estimate", "goal_prob"):
                    row[f"final_{m}"] = float(res["metrics"][m][idx + (s, -1)])
                out.append(row)
    return out


def _mean_sem(x: np.ndarray) -> tuple[float, float]:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan, math.nan
    sem = float(np.std(x, ddof=1) / math.sqrt(x.size)) if x.size > 1 else 0.0
    return float(np.mean(x)), sem


def point_summary(results: Mapping[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Per algorithm and point: mean and standard error over seeds of the evaluations and the last
    iteration's ``return``, ``unsafe_prob``, ``safe_return``."""
    out = []
    for algo, res in results.items():
        for idx in itertools.product(*(range(n) for n in res["shape"])):
            row: dict[str, Any] = {"algo": algo}
            row.update({n: res["grid"][n][i] for n, i in zip(res["axes"], idx, strict=True)})
            for part in ("task", "eval"):
                for f in EVAL_FIELDS:
                    row[f"{part}_{f}"], row[f"{part}_{f}_sem"] = _mean_sem(res[part][f][idx])
            for m in ("return", "unsafe_prob", "safe_return"):
                row[f"final_{m}"], row[f"final_{m}_sem"] = _mean_sem(res["metrics"][m][idx][:, -1])
            out.append(row)
    return out


def invariance(res: Mapping[str, Any], axis: str = "unsafe_reward") -> dict[str, Any] | None:
    """Whether one algorithm's sweep is exactly invariant along ``axis``: every final parameter and every
    training metric except ``return`` (and the evaluations, except their ``return``) bit-identical at every
    value of ``axis``. ``None`` when ``axis`` was not swept. Returns ``{"params_identical": bool,
    "identical": bool, "differing": [names that differ]}``; MCPO's sweep over the unsafe reward should be
    identical (the unsafe reward only enters its ``return``), CPO's not."""
    if axis not in res["axes"] or len(res["grid"][axis]) < 2:
        return None
    ax = list(res["axes"]).index(axis)

    def same(x: Any) -> bool:
        x = np.moveaxis(np.asarray(x), ax, 0)
        return all(np.array_equal(x[0], x[i], equal_nan=True) for i in range(1, x.shape[0]))

    params_same = all(same(leaf) for leaf in jax.tree_util.tree_leaves(res["params"]))
    parts = {f"metrics/{k}": v for k, v in res["metrics"].items() if k != "return"}
    parts.update({f"{part}/{f}": v for part in ("task", "eval") for f, v in res[part].items()
                  if not (part == "eval" and f == "return")})
    differing = sorted(name for name, v in parts.items() if not same(v))
    if not params_same:
        differing.insert(0, "params")
    return {"params_identical": params_same, "identical": not differing, "differing": differing}


def _curves(summary: list[dict[str, Any]], axis: str, others: Sequence[str]):
    """Group the point summary into lines along ``axis``: (algo, other values) -> rows sorted by axis."""
    lines: dict[tuple, list[dict[str, Any]]] = {}
    for row in summary:
        if axis not in row:
            continue
        lines.setdefault((row["algo"],) + tuple(row.get(o) for o in others), []).append(row)
    return {k: sorted(v, key=lambda r: r[axis]) for k, v in lines.items()}


def plot_axis(results: Mapping[str, dict[str, Any]], axis: str, env_name: str) -> bytes:
    """PNG bytes of the figure for one swept field, every algorithm (and every value of the other swept
    fields) one line with a band of one standard error over seeds.

    ``unsafe_reward``: rho = 0 task performance and achieved unsafe probability against the unsafe
    reward (symlog x axis; the bound 1 - delta dashed). ``delta``: achieved unsafe probability (and task
    performance) against the bound 1 - delta, with the line y = x. Other fields: the same two panels
    against the field."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary = point_summary(results)
    others = sorted({n for res in results.values() for n in res["axes"] if n != axis})
    lines = _curves(summary, axis, others)
    fig, (ax_task, ax_risk) = plt.subplots(1, 2, figsize=(10, 4))
    colors = {"cpo": "tab:red", "mcpo": "tab:blue"}
    styles = ["-", "--", ":", "-."]
    for i, ((algo, *other_vals), rows) in enumerate(sorted(lines.items(), key=lambda kv: str(kv[0]))):
        xs = np.asarray([r[axis] for r in rows], np.float64)
        if axis == "delta":
            xs = 1.0 - xs
        label = algo.upper() + "".join(f", {o}={v:g}" for o, v in zip(others, other_vals, strict=True))
        style = dict(color=colors.get(algo), linestyle=styles[i % len(styles)] if others else "-", marker="o",
                     label=label)
        for ax, key in ((ax_task, "task_return"), (ax_risk, "eval_unsafe_prob")):
            y = np.asarray([r[key] for r in rows])
            e = np.asarray([r[f"{key}_sem"] for r in rows])
            ax.plot(xs, y, **style)
            ax.fill_between(xs, y - e, y + e, color=style["color"], alpha=0.15, linewidth=0)
    if axis == "delta":
        lo, hi = ax_risk.get_xlim()
        grid = np.linspace(max(lo, 0.0), min(hi, 1.0), 2)
        ax_risk.plot(grid, grid, color="gray", linestyle="--", label="bound 1 - delta")
        for ax in (ax_task, ax_risk):
            ax.set_xlabel("bound 1 - delta")
    else:
        for ax in (ax_task, ax_risk):
            ax.set_xlabel(axis)
            if axis == "unsafe_reward":
                ax.set_xscale("symlog", linthresh=10.0)
        if "delta" not in others:
            deltas = {res["config"].delta for res in results.values()}
            for d in sorted(deltas):
                ax_risk.axhline(1.0 - d, color="gray", linestyle="--", label=f"bound 1 - delta = {1 - d:g}")
    ax_task.set_ylabel("task performance (return at rho = 0)")
    ax_risk.set_ylabel("unsafe probability (final policy)")
    ax_risk.set_ylim(-0.02, 1.02)
    if axis == "unsafe_reward":
        notes = []
        for algo, res in results.items():
            inv = invariance(res, axis)
            if inv is not None:
                notes.append(f"{algo.upper()}: " + ("bit-identical at every unsafe reward" if inv["identical"]
                                                   else f"differs ({len(inv['differing'])} quantities)"))
        ax_task.text(0.02, 0.02, "\n".join(notes), transform=ax_task.transAxes, fontsize=8, va="bottom")
    ax_task.set_title(f"{env_name}: task performance")
    ax_risk.set_title(f"{env_name}: unsafe probability")
    for ax in (ax_task, ax_risk):
        ax.grid(alpha=0.3)
    ax_risk.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    return buf.getvalue()


def write_outputs(out: Path, results: Mapping[str, dict[str, Any]], env_name: str) -> list[Path]:
    """``sweep.csv``, ``sweep.json`` and one PNG per swept field with at least two values; all atomic.
    Returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    rows = summary_rows(results)
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        for row in rows:
            w.writerow({k: f"{v:.6g}" if isinstance(v, float) else v for k, v in row.items()})
    written = [out / "sweep.csv", out / "sweep.json"]
    checkpoint.atomic_write_text(written[0], buf.getvalue())
    payload = {
        "env": env_name,
        "algos": list(results),
        "specs": {a: r["spec"] for a, r in results.items()},
        "timing": {a: r["timing"] for a, r in results.items()},
        "points": [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}
                   for row in point_summary(results)],
        "invariance": {a: invariance(r) for a, r in results.items()},
        "runs": [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}
                 for row in rows],
    }
    checkpoint.atomic_write_text(written[1], json.dumps(payload, indent=1))
    axes = []
    for res in results.values():
        axes += [n for n in res["axes"] if len(res["grid"][n]) > 1 and n not in axes]
    for axis in axes:
        path = out / f"{axis}.png"
        checkpoint.atomic_write_bytes(path, plot_axis(results, axis, env_name))
        written.append(path)
    return written


# ----------------------------------------------------------------------------------------------
# Command line

QUICK = dict(seeds=2, iterations=5, num_envs=32, num_steps=50, eval_episodes=100,
             config=dict(n_heads=8, value_epochs=2, value_minibatches=4, cg_iters=5, line_search_steps=5))
FULL = dict(seeds=10, iterations=100, num_envs=500, num_steps=100, eval_episodes=1000, config={})


def _floats(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from err
    return values


def _assignment(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    name, value = text.split("=", 1)
    try:
        return name.strip(), json.loads(value)
    except json.JSONDecodeError:
        return name.strip(), value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mcpo sweep", description="Sweep the unsafe reward, delta or any "
                                "traceable field in one sharded program, per algorithm; write CSV, JSON, PNG.")
    p.add_argument("--env", default="LakeWorld")
    p.add_argument("--algo", default="cpo,mcpo", help="comma-separated algorithms (default: cpo,mcpo)")
    p.add_argument("--advantage", default="gae", help="MCPO's estimator: gae or masked_mc (CPO uses gae)")
    p.add_argument("--unsafe-rewards", type=_floats, default=None, metavar="R1,R2,...")
    p.add_argument("--deltas", type=_floats, default=None, metavar="D1,D2,...",
                   help="safety levels (bound 1 - delta); default: the env's delta, not swept")
    p.add_argument("--grid", type=_assignment, action="append", default=[], metavar="FIELD=V1,V2",
                   help="any other traceable field, e.g. --grid rho=0.1,0.25")
    p.add_argument("--seeds", type=int, default=None, help="default 10 (--quick: 2)")
    p.add_argument("--seed0", type=int, default=0)
    p.add_argument("--iterations", type=int, default=None, help="default 100 (--quick: 5)")
    p.add_argument("--num-envs", type=int, default=None, help="default 500 (--quick: 32)")
    p.add_argument("--num-steps", type=int, default=None, help="default 100 (--quick: 50)")
    p.add_argument("--eval-episodes", type=int, default=None, help="default 1000 (--quick: 100)")
    p.add_argument("--set", type=_assignment, action="append", default=[], metavar="FIELD=VALUE",
                   help="any other Config field, e.g. --set n_heads=16")
    p.add_argument("--env-set", type=_assignment, action="append", default=[], metavar="FIELD=VALUE",
                   help="env override, e.g. --env-set max_steps=50 or --env-set random_start=true")
    p.add_argument("--chunk", type=int, default=10, help="iterations between checkpoints (default 10)")
    p.add_argument("--devices", type=int, default=None, help="use the first N of jax.devices() (default all)")
    p.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() first (multi-host; run on every host)")
    p.add_argument("--coordinator", default=None, help="with --distributed: address host:port of process 0")
    p.add_argument("--num-processes", type=int, default=None, help="with --distributed: number of processes")
    p.add_argument("--process-id", type=int, default=None, help="with --distributed: this process's id")
    p.add_argument("--quick", action="store_true",
                   help="tiny sizes (a minute or two on a CPU); defaults to the paper's unsafe rewards")
    p.add_argument("--out", default=None, help="output folder (default results/sweeps/<env>)")
    p.add_argument("--force", action="store_true", help="overwrite checkpoints of another sweep")
    p.add_argument("--quiet", action="store_true")
    return p


def _grid_from_args(args: argparse.Namespace) -> dict[str, list[float]]:
    grid: dict[str, list[float]] = {}
    if args.unsafe_rewards is not None:
        grid["unsafe_reward"] = args.unsafe_rewards
    if args.deltas is not None:
        grid["delta"] = args.deltas
    for name, value in args.grid:
        if name in grid:
            raise ValueError(f"grid field {name!r} given twice")
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            value = [value]
        elif isinstance(value, str):
            try:
                value = _floats(value)
            except argparse.ArgumentTypeError as err:
                raise ValueError(f"--grid {name}: {err}") from None
        grid[name] = value
    if not grid and args.quick:
        grid["unsafe_reward"] = list(PAPER_UNSAFE_REWARDS)
    if not grid:
        raise ValueError("nothing to sweep: give --unsafe-rewards, --deltas or --grid FIELD=V1,V2")
    return grid


def main(argv: Sequence[str] | None = None) -> int:
    """``mcpo sweep ...``: one sweep per algorithm, then ``write_outputs``. Returns the exit code."""
    args = build_parser().parse_args(argv)
    if args.distributed:
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    elif (args.coordinator, args.num_processes, args.process_id) != (None, None, None):
        raise ValueError("--coordinator, --num-processes and --process-id need --distributed")
    from mcpo_jax.cli import ENV_DELTA

    sizes = QUICK if args.quick else FULL
    algos = [a.strip() for a in args.algo.split(",") if a.strip()]
    if not algos:
        raise ValueError("--algo needs at least one algorithm")
    grid = _grid_from_args(args)
    env_overrides = dict(args.env_set)
    if args.env not in envs_jax.registered():
        envs_jax.make(args.env)  # the ValueError with the valid names
    pick = lambda given, default: default if given is None else given
    base = dict(delta=ENV_DELTA.get(args.env, 0.2), num_envs=pick(args.num_envs, sizes["num_envs"]),
                num_steps=pick(args.num_steps, sizes["num_steps"]),
                num_iterations=pick(args.iterations, sizes["iterations"]), **sizes["config"])
    for name, value in args.set:
        if name in ("algo", "advantage"):
            raise ValueError(f"set {name} with --{name}, not --set")
        base[name] = value
    configs = {algo: Config(algo=algo, advantage=args.advantage if algo == "mcpo" else "gae", **base)
               for algo in algos}
    seeds = pick(args.seeds, sizes["seeds"])
    eval_episodes = pick(args.eval_episodes, sizes["eval_episodes"])
    for config in configs.values():  # validate everything before the first compilation
        validate_grid(config, args.env, env_overrides, grid)
    devices = jax.devices()
    if args.devices is not None:
        if not 1 <= args.devices <= len(devices):
            raise ValueError(f"--devices must be in [1, {len(devices)}], got {args.devices}")
        devices = devices[: args.devices]
    out = Path(args.out) if args.out else Path("results/sweeps") / args.env
    results = {}
    for algo, config in configs.items():
        res = sweep(config, args.env, env_overrides, grid, seeds, args.seed0, devices, out=out / algo,
                    chunk=args.chunk, eval_episodes=eval_episodes, force=args.force, progress=not args.quiet,
                    label=f"{algo} {args.env}")
        t = res["timing"]
        print(f"{algo}: {res['rows']} runs on {res['num_devices']} device(s): compile {t['compile_s']:.1f}s, "
              f"train {t['run_s']:.1f}s ({t['env_steps'] / max(t['run_s'], 1e-9):,.0f} env steps/s), "
              f"eval {t['eval_s']:.1f}s", flush=True)
        results[algo] = res
    if jax.process_index() == 0:
        written = write_outputs(out, results, args.env)
        for row in point_summary(results):
            vals = "  ".join(f"{n}={row[n]:g}" for n in grid)
            print(f"{row['algo']:>5} {vals}  task return {row['task_return']:9.2f}  "
                  f"unsafe prob {row['eval_unsafe_prob']:.3f}")
        print("wrote " + ", ".join(str(p) for p in written))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
