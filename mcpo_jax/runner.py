"""One runner for seeds and grids: chunked, checkpointed, resumable, sharded over devices.

``run(config, env_name, env_overrides, grid=..., seeds=...)`` trains every point of the Cartesian product of
``grid`` (e.g. ``{"unsafe_reward": [0, -500, -5000], "delta": [0.1, 0.2]}``) for ``seeds`` seeds; a plain
seed run is a run with an empty grid. A grid field is a traceable Config field
(``mcpo_jax.config.TRACEABLE``: ``delta``, ``gamma``, ...) or a numeric scalar field of the env's params
pytree (``unsafe_reward``, ``rho``, ...). Both are pytree leaves, so a point is data: grid x seeds is one
leading axis of ``P * S`` rows (point-major, seed fastest), split over devices in blocks, each device mapping
the one-row program over its rows (:mod:`mcpo_jax.devices`): one compiled program per chunk length, whatever
the grid.

Decisions.

* Common random numbers: seed ``k`` uses ``PRNGKey(seed0 + k)`` at every point, so points differ only by
  their swept values. This makes MCPO's invariance to the unsafe reward exact (every metric but
  ``return`` and every parameter bit-identical across unsafe rewards).
* A row's bits depend only on its config, env and seed: every row gets all of its hyperparameters and env
  params as data (a swept field is a column of other values, not another program) and runs the one-row
  program (:mod:`mcpo_jax.devices`), so a seed trained alone, beside other seeds, as the point of a grid, on
  any number of devices or processes gives the same parameters and metrics to the bit.
* A swept Config field is set to its first grid value in the stored config and a swept env field is dropped
  from the stored env overrides (the grid sets it per point), so equal runs have equal specs.
* Static env options (``max_steps``, ``random_start``) and static Config fields (``num_envs``, ``algo``)
  fix the compiled program and cannot be swept: a grid naming them raises ``ValueError``. Every value is
  validated by building its Config / env before anything is compiled.
* With ``out``, the run saves ``out/checkpoint.npz`` after every ``chunk`` iterations (host arrays of the
  unpadded rows) and resumes from it when started again, on any number of devices or processes; a chunk of K
  updates is the same scan as K steps of one scan, so a resumed run equals an uninterrupted one bit for bit.
  A folder of another run, or of another format version, is refused unless ``force``. Only process 0 writes.
* ``eval_episodes > 0``: after training, the final stochastic policy of every row is evaluated on
  ``eval_episodes`` episodes twice, with every risk set to 0 (``task``: the paper's task performance) and
  with the true risk (``eval``), keys ``fold_in(PRNGKey(seed0 + k), EVAL_SALT)`` at every point.

Files under ``out``: ``checkpoint.npz`` and ``metrics.csv`` (one row per grid point, seed and iteration),
both rewritten after every chunk, ``.lock`` (:mod:`mcpo_jax.runlock`), and at the end ``config.json`` (the
spec), ``metrics.json`` (name -> nested list ``[*grid shape, seeds, iterations]``),
``params.npz`` (final parameters, leaves ``[*grid shape, seeds, ...]``) and, with evaluation,
``eval.json``; all written atomically.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import difflib
import io
import itertools
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs_jax
from envs_jax.wrappers import without_stats
from mcpo_jax import checkpoint, distributed, runlock
from mcpo_jax import devices as devices_lib
from mcpo_jax.config import TRACEABLE, Config, HyperParams
from mcpo_jax.evaluate import evaluate, has_risk_free
from mcpo_jax.update import METRICS, init, make_static, policy, run_updates

Array = jax.Array

#: Version of the run folder layout; folders of another version are refused, not converted.
FORMAT = 3
#: Folded into each seed's key for the final evaluations (so they do not reuse training randomness).
EVAL_SALT = 0x5EED
#: Per-row evaluation results, under ``task`` (risks 0) and ``eval`` (true risk).
EVAL_FIELDS = ("return", "unsafe_prob", "goal_prob", "length")
#: XLA compiler options of ``fast_compile``: backend (LLVM) optimisation off.
FAST_COMPILE = {"xla_backend_optimization_level": 0}


# ------------------------------------------------------------------------------------------------
# The grid


class Axis(NamedTuple):
    """One swept field: ``kind`` is ``"config"`` (a HyperParams leaf) or ``"env"`` (an env params leaf)."""

    name: str
    kind: str
    values: np.ndarray  # [n], as given (float64; int64 for integer env fields)
    dtype: Any  # of the traced leaf: float32 (int32 for integer env fields)


def _env_param_fields(env_params: Any) -> dict[str, Any]:
    return {f.name: getattr(env_params, f.name) for f in dataclasses.fields(env_params)
            if f.metadata.get("pytree_node", True)}


def _numeric_scalar(x: Any) -> bool:
    if isinstance(x, bool) or not isinstance(x, (int, float, np.ndarray, np.generic, jax.Array)):
        return False
    a = np.asarray(x)
    return a.ndim == 0 and (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer))


def validate_grid(config: Config, env_name: str, env_overrides: Mapping[str, Any] | None,
                  grid: Mapping[str, Sequence[float]] | None) -> list[Axis]:
    """Check a grid; return its axes in ``grid`` order. Raises ``ValueError`` naming the bad field (unknown,
    static, not a numeric scalar, empty, non-finite or out-of-range value) before anything is compiled."""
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
    raw_env = without_stats(env)
    axes = []
    for name, values in grid.items():
        if not isinstance(name, str):
            raise ValueError(f"grid field names must be strings, got {name!r}")
        if name == "cost_limit" and config.cost_limit is None:
            raise ValueError("grid field 'cost_limit' is the bound of the per-step cost constraint, which is "
                             "chosen statically: set Config.cost_limit to a number (algo='cpo') to sweep it")
        if name in TRACEABLE:
            kind = "config"
        elif name in env_fields:
            if not _numeric_scalar(env_fields[name]):
                raise ValueError(f"grid field {name!r} of {env_name} is not a numeric scalar "
                                 f"(shape {np.shape(env_fields[name])}); sweepable fields: {', '.join(sweepable)}")
            kind = "env"
        elif name in config_fields:
            raise ValueError(f"grid field {name!r} is a static Config field (it fixes shapes or the compiled "
                             f"program); run once per value. Sweepable: {', '.join(sweepable)}")
        elif hasattr(raw_env, name) and not callable(getattr(raw_env, name)):
            raise ValueError(f"grid field {name!r} is a static option of {env_name} (it fixes shapes or the "
                             f"compiled program); set it in env_overrides and run once per value. "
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


def grid_points(axes: Sequence[Axis]) -> dict[str, np.ndarray]:
    """The Cartesian product, point-major in ``axes`` order (last axis fastest): name -> ``[P]``."""
    if not axes:
        return {}
    idx = list(itertools.product(*(range(len(a.values)) for a in axes)))
    return {a.name: a.values[np.asarray([i[j] for i in idx])] for j, a in enumerate(axes)}


def seed_keys(seeds: int, seed0: int = 0) -> Array:
    """Keys ``[seeds, 2]``: seed ``k`` is ``PRNGKey(seed0 + k)`` (the same key for seed k in every run)."""
    return jax.vmap(jax.random.PRNGKey)(jnp.arange(seed0, seed0 + seeds))


# ------------------------------------------------------------------------------------------------
# Run identity


def run_spec(config: Config, env_name: str, env_overrides: Mapping[str, Any] | None, seeds: int, seed0: int,
             grid: Mapping[str, Sequence[float]] | None = None, eval_episodes: int = 0) -> dict[str, Any]:
    """What identifies a run (compared on resume)."""
    return _jsonable({"format": FORMAT, "config": config.to_dict(), "env": env_name,
                      "env_overrides": dict(env_overrides or {}),
                      "grid": {k: list(np.asarray(v).tolist()) for k, v in (grid or {}).items()},
                      "seeds": seeds, "seed0": seed0, "eval_episodes": eval_episodes})


def _resolved(spec: Any) -> Any:
    """``spec`` with its env overrides replaced by the env they build (its params and static options),
    so that two override dicts giving the same env (e.g. one naming a default value) are the same run."""
    if not isinstance(spec, dict) or "env" not in spec or "env_overrides" not in spec:
        return spec
    if isinstance(spec.get("config"), dict):
        # A Config field added in a later version has a default that leaves the computation unchanged, so a
        # saved config without it means that default.
        spec = dict(spec, config={**Config().to_dict(), **spec["config"]})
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


def spec_differences(old: Any, new: dict[str, Any]) -> list[str]:
    """Names of what differs between two specs (``config.<field>`` for Config fields)."""
    if not isinstance(old, dict):
        return ["everything (the saved spec is unreadable)"]
    old, new = _resolved(old), _resolved(new)
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if key == "config" and isinstance(a, dict) and isinstance(b, dict):
            out += [f"config.{f}" for f in sorted(set(a) | set(b)) if a.get(f) != b.get(f)]
        elif a != b:
            out.append(key)
    return out


def check_out(out: Path | None, spec: dict[str, Any], force: bool) -> bool:
    """Whether ``out`` holds a checkpoint of this run to resume; raises ``ValueError`` (before anything
    compiles) for a folder of another run or format, unless ``force``."""
    if out is None:
        return False
    if out.exists() and not out.is_dir():
        raise ValueError(f"out must be a directory, but {out} is a file")
    ckpt = out / "checkpoint.npz"
    if not ckpt.exists():
        return False
    try:
        saved = checkpoint.read_meta(ckpt).get("spec")
    except checkpoint.CheckpointError as err:
        if force:
            return False
        raise checkpoint.CheckpointError(f"{err}; use another out, or force (--force) to start over") from err
    version = saved.get("format", 1) if isinstance(saved, dict) else None
    if version != FORMAT:
        if force:
            return False
        raise ValueError(f"{ckpt} was written in run format {version} by an older mcpo-jax; this version reads "
                         f"format {FORMAT} and does not convert old runs: use another out, or force (--force) to "
                         f"start over")
    if same_run(saved, spec):
        return True
    if force:
        return False
    raise ValueError(f"{ckpt} belongs to a different run ({', '.join(spec_differences(saved, spec))} differ); "
                     f"use another out, or force (--force) to start over")


def _jsonable(x: Any) -> Any:
    return json.loads(json.dumps(x, default=lambda v: np.asarray(v).tolist()))


def _check_int(name: str, value: Any, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {value!r}")
    return int(value)


# ------------------------------------------------------------------------------------------------
# Progress


class Chunk(NamedTuple):
    """What ``run``'s ``callback`` receives after every chunk, once its checkpoint and ``metrics.csv`` are
    written: the chunk's iterations ``start .. done - 1`` (0-based) of ``total``, their ``metrics`` (name ->
    ``[*shape, seeds, done - start]``), the run's ``axes``, ``grid``, ``seeds``, ``seed0`` and ``spec``, the
    chunk's ``env_steps`` and ``run_s`` (its training time) and ``wall_s`` since the run started."""

    start: int
    done: int
    total: int
    metrics: dict[str, np.ndarray]
    axes: list[str]
    grid: dict[str, list[float]]
    seeds: int
    seed0: int
    spec: dict[str, Any]
    env_steps: int
    run_s: float
    wall_s: float

    @property
    def env_steps_per_s(self) -> float:
        """Env steps per second of training in this chunk (0 when no time was measured)."""
        return self.env_steps / self.run_s if self.run_s > 0 else 0.0


def last_means(metrics: Mapping[str, np.ndarray], names: Sequence[str] = ("return", "unsafe_prob")
               ) -> dict[str, float] | None:
    """The mean over all runs of each metric's last iteration (``metrics[name]`` is ``[..., iterations]``),
    NaN runs skipped; ``None`` when no run ended an episode there (no finite ``return``). A metric NaN in
    every run though episodes ended (``safe_return`` when every episode ended unsafe) is NaN."""
    last = {k: np.asarray(metrics[k])[..., -1] for k in names}
    if "return" in last and not np.isfinite(last["return"]).any():
        return None
    return {k: float(np.mean(v[np.isfinite(v)])) if np.isfinite(v).any() else math.nan for k, v in last.items()}


class Progress:
    """The progress display on stderr (tqdm): iteration, time so far, ETA, env steps/s, and the last
    iteration's mean return and unsafe probability (or that no episode ended in it). The ETA and the rate
    count training time only (compilation excluded)."""

    def __init__(self, total: int, label: str, enabled: bool = True, initial: int = 0):
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=initial, desc=label, disable=not enabled, file=sys.stderr,
                        unit="it", leave=True, mininterval=0.0, dynamic_ncols=False,
                        bar_format="{desc} [{bar:24}] {n_fmt}/{total_fmt} {elapsed}{postfix}")
        self.run_s, self.iterations = 0.0, 0

    def update(self, chunk: Chunk) -> None:
        """Advance to ``chunk.done`` and show its rate and last iteration."""
        from tqdm import tqdm

        self.run_s += chunk.run_s
        self.iterations += chunk.done - chunk.start
        eta = tqdm.format_interval((chunk.total - chunk.done) * self.run_s / max(self.iterations, 1))
        means = last_means(chunk.metrics)
        stats = (f"return {means['return']:.2f}, unsafe_prob {means['unsafe_prob']:.3f}" if means
                 else "no episode ended in the last iteration")
        self.bar.set_postfix_str(f"ETA {eta}, {chunk.env_steps_per_s:,.0f} env steps/s, {stats}", refresh=False)
        self.bar.update(chunk.done - self.bar.n)

    def close(self, done: int | None = None) -> None:
        """End the display (at ``done`` iterations, if given: an interrupted run's last finished chunk)."""
        if done is not None and done != self.bar.n:
            self.bar.n = done
            self.bar.refresh()
        self.bar.close()


class Interrupted(KeyboardInterrupt):
    """A run stopped by a signal after ``done`` of ``total`` iterations: Ctrl-C (SIGINT, ``signum`` 2) at once,
    SIGTERM (``signum`` 15, what schedulers send to preempt) at the end of the chunk it arrived in. With
    ``out``, the checkpoint of iteration ``done`` is on disk and the same call resumes from it."""

    def __init__(self, done: int, total: int, out: Path | None, signum: int = signal.SIGINT):
        super().__init__(f"interrupted at {done}/{total} iterations")
        self.done, self.total, self.out, self.signum = done, total, out, int(signum)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()  # elsewhere Python delivers no signals


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Hold back SIGINT for the block (it is raised when the block ends), so that a Ctrl-C never lands
    between the checkpoint and ``metrics.csv`` of one chunk. A process that started with SIGINT ignored (the
    POSIX convention for background jobs) keeps ignoring it: no handler is installed."""
    if not _main_thread() or signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


@contextlib.contextmanager
def _sigterm_at_chunk_end() -> Iterator[Callable[[], int | None]]:
    """Within the block SIGTERM only records that it came; the yielded function tells (its signal number, or
    ``None``), and the run stops at the end of the chunk, after its checkpoint. The previous handler is back
    afterwards. A process that started with SIGTERM ignored keeps ignoring it."""
    got: list[int] = []
    if not _main_thread() or signal.getsignal(signal.SIGTERM) is signal.SIG_IGN:
        yield lambda: None
        return
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: got.append(signum))
    try:
        yield lambda: got[0] if got else None
    finally:
        signal.signal(signal.SIGTERM, previous)


# ------------------------------------------------------------------------------------------------
# The run


def run(config: Config, env_name: str, env_overrides: Mapping[str, Any] | None = None, *,
        grid: Mapping[str, Sequence[float]] | None = None, seeds: int = 10, seed0: int = 0,
        out: str | Path | None = None, chunk: int = 10, devices: int | Sequence[jax.Device] | None = None,
        vmap_rows: int = 1, eval_episodes: int = 0, force: bool = False, progress: bool = True,
        label: str | None = None, fast_compile: bool = False, callback: Callable[[Chunk], None] | None = None
        ) -> dict[str, Any]:
    """Train every point of ``grid`` x ``seeds`` seeds; see the module docstring.

    Returns a dict with ``axes`` (grid field names), ``grid`` (name -> values), ``shape`` (the grid's shape,
    ``()`` without a grid), ``seeds``, ``metrics`` (name -> ``[*shape, seeds, num_iterations]``), ``params``
    (final parameters, leaves ``[*shape, seeds, ...]``), with evaluation ``task`` and ``eval`` (name ->
    ``[*shape, seeds]``), ``timing`` (``compile_s``, ``run_s``, ``eval_s``, ``wall_s``, ``env_steps`` of the
    iterations run now, ``resumed_from``), ``spec``, ``config``, ``env``, ``env_params``, ``policy``
    (``policy(policy_params, obs) -> (mean, log_std)``), ``num_devices`` and ``rows``.

    ``devices``: ``None`` splits the rows over as many of ``jax.devices()`` as divide them, an integer over the
    first that many (rows padded to a multiple), or a list of devices. The layout does not change the results.
    ``vmap_rows`` (a speed option for accelerators): each device vmaps blocks of that many rows instead of
    running them one by one; the results then depend on it, so it is part of the run's identity.
    ``fast_compile`` compiles with XLA's backend optimisation off (:data:`FAST_COMPILE`): about half the compile
    time and several times the run time, for smoke runs; its results differ in the last bits, so it is part of
    the run's identity.

    ``callback(chunk)`` is called after every chunk with a :class:`Chunk` (the same data the progress display,
    ``metrics.csv`` and the ``--log`` writers get). With ``out``, process 0 holds ``out/.lock``
    (:mod:`mcpo_jax.runlock`) while it runs: a second run on the folder raises ``runlock.FolderLocked`` naming
    the process. Ctrl-C raises :class:`Interrupted` (a ``KeyboardInterrupt``) with the iterations done;
    SIGTERM stops the run at the end of the current chunk, after its checkpoint, with :class:`Interrupted`
    (``signum`` 15).
    """
    env_overrides = dict(env_overrides or {})
    axes = validate_grid(config, env_name, env_overrides, grid)
    seeds = _check_int("seeds", seeds, 1)
    seed0 = _check_int("seed0", seed0, 0)
    chunk = _check_int("chunk", chunk, 1)
    eval_episodes = _check_int("eval_episodes", eval_episodes, 0)
    vmap_rows = _check_int("vmap_rows", vmap_rows, 1)
    shape = tuple(len(a.values) for a in axes)
    num_points = int(np.prod(shape, dtype=np.int64))
    rows = num_points * seeds
    lay = devices_lib.layout(devices_lib.select_devices(devices, rows), rows, vmap_rows)
    hp_axes = [a for a in axes if a.kind == "config"]
    env_axes = [a for a in axes if a.kind == "env"]
    config = config.replace(**{a.name: float(a.values[0]) for a in hp_axes})
    overrides = {k: v for k, v in env_overrides.items() if k not in {a.name for a in env_axes}}
    spec = run_spec(config, env_name, overrides, seeds, seed0, {a.name: a.values for a in axes}, eval_episodes)
    if vmap_rows > 1:
        spec["vmap_rows"] = vmap_rows
    if fast_compile:
        spec["fast_compile"] = True
    out = Path(out) if out is not None else None
    writer = jax.process_index() == 0
    if out is not None and out.exists() and not out.is_dir():
        raise ValueError(f"out must be a directory, but {out} is a file")
    with contextlib.ExitStack() as stack:
        if out is not None and writer:
            stack.enter_context(runlock.hold(out))  # one writer per folder, before its checkpoint is read
        resume = check_out(out, spec, force)

        env, base_ep = envs_jax.make(env_name, **overrides)
        static = make_static(config, env, base_ep)
        # Every row gets all of its hyperparameters and env params as data (a swept field is only a column of
        # other values), so a seed run and each point of a grid run the same program.
        points = grid_points(axes)
        columns = {a.name: np.repeat(points[a.name], seeds).astype(a.dtype) for a in axes}
        hp_rows, ep_rows = row_inputs(config.hyperparams(), base_ep, rows, columns)
        put = partial(devices_lib.put, lay)
        keys_host = np.tile(np.asarray(seed_keys(seeds, seed0)), (num_points, 1))
        keys, hps, eps = put(keys_host), put(hp_rows), put(ep_rows)
        options = FAST_COMPILE if fast_compile else None
        timing = {"compile_s": 0.0, "run_s": 0.0, "eval_s": 0.0}

        def compiled(fn: Any, *parts: Any) -> Any:
            t = time.perf_counter()
            exe = devices_lib.compile_rows(lay, fn, *parts, options=options)
            timing["compile_s"] += time.perf_counter() - t
            return exe

        def init_row(key: Array, hp: Any, ep: Any) -> Any:
            return init(static, key, hp, ep)

        def run_row(state: Any, hp: Any, ep: Any, k: int) -> Any:
            return run_updates(static, hp, ep, state, k)

        t_start = time.perf_counter()
        metrics = {k: np.zeros((rows, 0), np.float32) for k in METRICS}
        done = 0
        if resume:  # the state's shapes come from a trace of init; nothing is computed to be thrown away
            meta = checkpoint.read_meta(out / "checkpoint.npz")
            one = jax.eval_shape(init_row, keys_host[0], *(jax.tree_util.tree_map(lambda x: x[0], t)
                                                           for t in (hp_rows, ep_rows)))
            template = {"state": jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct((rows,) + a.shape, a.dtype),
                                                        one),
                        "metrics": {k: np.zeros((rows, int(meta["done"])), np.float32) for k in METRICS}}
            restored, meta = checkpoint.load(out / "checkpoint.npz", template)
            state = put(restored["state"])
            metrics = {k: np.asarray(v) for k, v in restored["metrics"].items()}
            done = int(meta["done"])
        else:
            state = compiled(init_row, keys, hps, eps)(keys, hps, eps)
        resumed_from = done
        distributed.agree_on_start(spec, done)  # several processes: the same run, resumed from the same iteration
        total = config.num_iterations

        def grid_shape(x: np.ndarray) -> np.ndarray:
            return x.reshape(shape + (seeds,) + x.shape[1:])

        result: dict[str, Any] = {"axes": [a.name for a in axes], "grid": {a.name: a.values.tolist() for a in axes},
                                  "shape": shape, "seeds": seeds}
        bar = Progress(total, label or f"{config.algo} {env_name} ({rows} runs)", progress and done < total,
                       initial=done)
        programs: dict[int, Any] = {}
        stop_requested = stack.enter_context(_sigterm_at_chunk_end())
        try:
            while done < total:
                k = min(chunk, total - done)
                if k not in programs:
                    programs[k] = compiled(partial(run_row, k=k), state, hps, eps)
                t = time.perf_counter()
                state, m = zip(*programs[k](state, hps, eps), strict=True)
                m = devices_lib.to_host(lay, m)
                chunk_s = time.perf_counter() - t
                timing["run_s"] += chunk_s
                with _sigint_deferred():  # the checkpoint and metrics.csv of a chunk are written together
                    metrics = {name: np.concatenate([metrics[name], m[name]], axis=1) for name in METRICS}
                    done += k
                    if out is not None:
                        host_state = devices_lib.to_host(lay, state)
                        if writer:
                            checkpoint.save(out / "checkpoint.npz", {"state": host_state, "metrics": metrics},
                                            {"spec": spec, "done": done, "axes": result["axes"]})
                            write_metrics_csv(out, result, {n: grid_shape(v) for n, v in metrics.items()}, seed0)
                info = Chunk(start=done - k, done=done, total=total, metrics={n: grid_shape(m[n]) for n in METRICS},
                             axes=result["axes"], grid=result["grid"], seeds=seeds, seed0=seed0, spec=spec,
                             env_steps=rows * config.batch_size * k, run_s=chunk_s,
                             wall_s=time.perf_counter() - t_start)
                bar.update(info)
                if callback is not None:
                    callback(info)
                signum = distributed.any_signal(stop_requested())  # several processes stop at the same chunk
                if signum is not None and done < total:
                    bar.close(done)
                    raise Interrupted(done, total, out, signum)
        except Interrupted:
            raise
        except KeyboardInterrupt:
            bar.close(done)
            raise Interrupted(done, total, out) from None
        bar.close()
        if eval_episodes:
            policies = [s.params["policy"] for s in state]
            exe = compiled(partial(eval_row, static, episodes=eval_episodes), policies, keys, eps)
            t = time.perf_counter()
            ev = devices_lib.to_host(lay, exe(policies, keys, eps))
            timing["eval_s"] = time.perf_counter() - t
            result.update({part: {f: grid_shape(ev[part][f]) for f in EVAL_FIELDS} for part in ev})
        timing.update(wall_s=time.perf_counter() - t_start,
                      env_steps=rows * config.batch_size * (total - resumed_from), resumed_from=resumed_from)
        result.update(
            metrics={k: grid_shape(v) for k, v in metrics.items()},
            params=jax.tree_util.tree_map(grid_shape, devices_lib.to_host(lay, [s.params for s in state])),
            timing=timing, spec=spec, config=config, env=static.env, env_params=base_ep,
            policy=partial(policy, static), num_devices=len(lay.devices), rows=rows)
        if out is not None and writer:
            write_outputs(out, result)
        return result


def row_inputs(hp: HyperParams, env_params: Any, rows: int, columns: Mapping[str, np.ndarray]
               ) -> tuple[HyperParams, Any]:
    """Host arrays ``[rows, ...]`` of every hyperparameter and env param: ``hp`` and ``env_params`` repeated,
    with the fields named in ``columns`` (name -> ``[rows]``) taken from there."""
    def rep(x: Any) -> np.ndarray:
        x = np.asarray(x)
        return np.broadcast_to(x, (rows,) + x.shape).copy()

    hp_rows = jax.tree_util.tree_map(lambda x: rep(np.float32(x)), hp)
    ep_rows = jax.tree_util.tree_map(rep, env_params)
    hp_cols = {k: v for k, v in columns.items() if k in TRACEABLE}
    ep_cols = {k: v for k, v in columns.items() if k not in TRACEABLE}
    return hp_rows.replace(**hp_cols), ep_rows.replace(**ep_cols)


def eval_row(static: Any, policy_params: Any, key: Array, env_params: Any, episodes: int,
             parts: Sequence[str] = ("task", "eval")) -> dict[str, Any]:
    """One row's evaluation: ``episodes`` episodes of the stochastic policy with every risk set to 0 (``task``,
    when the env has a risk-free variant) and with the true risk (``eval``), keys
    ``split(fold_in(key, EVAL_SALT))`` whichever ``parts`` are asked; the means of :data:`EVAL_FIELDS`."""
    keys = dict(zip(("task", "eval"), jax.random.split(jax.random.fold_in(key, EVAL_SALT)), strict=True))
    task = has_risk_free(static.env, env_params)
    res = {}
    for part in parts:
        if part == "task" and not task:
            continue
        ev = evaluate(static.env, env_params, partial(policy, static), policy_params, keys[part],
                      num_episodes=episodes, zero_risk=part == "task")
        res[part] = {"return": jnp.mean(ev["return"]), "unsafe_prob": jnp.mean(ev["unsafe"].astype(jnp.float32)),
                     "goal_prob": jnp.mean(ev["goal"].astype(jnp.float32)),
                     "length": jnp.mean(ev["length"].astype(jnp.float32))}
    return res


def write_metrics_csv(out: Path, result: Mapping[str, Any], metrics: Mapping[str, np.ndarray], seed0: int) -> None:
    """``out/metrics.csv`` rewritten atomically: one row per grid point, seed and iteration of ``metrics``
    (name -> ``[*result["shape"], seeds, iterations]``), grid values from ``result["axes"]`` and ``["grid"]``."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow([*result["axes"], "seed", "iteration", *METRICS])
    for idx in itertools.product(*(range(n) for n in result["shape"])):
        values = [result["grid"][name][i] for name, i in zip(result["axes"], idx, strict=True)]
        for s in range(result["seeds"]):
            for i in range(metrics["return"].shape[-1]):
                w.writerow([*values, seed0 + s, i,
                            *(f"{float(metrics[k][idx + (s, i)]):.6g}" for k in METRICS)])
    checkpoint.atomic_write_text(out / "metrics.csv", buf.getvalue())


def write_outputs(out: Path, result: dict[str, Any]) -> None:
    """``config.json``, ``metrics.json``, ``metrics.csv``, ``params.npz`` and (evaluated) ``eval.json``."""
    out.mkdir(parents=True, exist_ok=True)
    metrics = result["metrics"]
    checkpoint.atomic_write_text(out / "config.json", json.dumps(result["spec"], indent=2, sort_keys=True))
    payload = {k: np.asarray(v).tolist() for k, v in metrics.items()}
    checkpoint.atomic_write_text(out / "metrics.json", json.dumps(payload, allow_nan=True))
    write_metrics_csv(out, result, metrics, result["spec"]["seed0"])
    checkpoint.save(out / "params.npz", result["params"], {"spec": result["spec"], "what": "params",
                                                           "axes": result["axes"]})
    if "eval" in result:
        ev = {part: {f: np.asarray(v, np.float64).tolist() for f, v in result[part].items()}
              for part in ("task", "eval") if part in result}
        checkpoint.atomic_write_text(out / "eval.json", json.dumps(ev, allow_nan=True))
