"""What a run is, checked before anything compiles: the validated arguments, the env and the static bundle
(:class:`Plan`), the grid, and the spec, which a run folder's checkpoint records and a resumed run must match.

The env is built once, here (:func:`run_env`: ``envs_jax.make`` and ``update.make_static``), and travels with
the plan to the rows, the result and a loaded run folder; what else builds an env here only checks (a grid
value, a saved run's env).

The grid. A grid field is a traceable Config field (:data:`mcpo_jax.config.TRACEABLE`: ``delta``, ``gamma``,
...) or a numeric scalar field of the env's params pytree. Both are pytree leaves, so a point is data: grid x
seeds is one leading axis of ``P * S`` rows, point-major with the seed fastest. The env's static options and
the static Config fields (``num_envs``, ``algo``) fix the compiled program and cannot be swept. Every row gets
all of its hyperparameters and env params as data (:func:`row_inputs`): a swept field is only a column of
other values, so a seed run and each point of a grid run the same program. Common random numbers: seed ``k``
uses ``PRNGKey(seed0 + k)`` at every point (:func:`seed_keys`), so points differ only by their swept values.
This makes MCPO's invariance to the unsafe reward exact (every metric but ``return`` and every parameter
bit-identical across unsafe rewards).

The spec holds the run folder format, the config (a swept Config field at its first grid value), the env and
its overrides (a swept env field dropped: the grid sets it per point), the grid, the seeds and the evaluation
episodes; ``vmap_rows`` and ``fast_compile`` when set, since they change the bits. The devices are not in it:
a row's bits do not depend on them, so a run resumes on any number of devices or processes. Two specs are the
same run when they build the same computation (:func:`same_run`): overrides that give the same env match, and
a Config field added in a later version reads as its default (which leaves the computation unchanged).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs_jax
from envs_jax.contract import static_options
from envs_jax.core import did_you_mean
from mcpo_jax.algo.update import Static, make_static
from mcpo_jax.config import TRACEABLE, Config, HyperParams, check_int
from mcpo_jax.runner import checkpoint

Array = jax.Array

#: Version of the run folder layout; folders of another version are refused, not converted.
FORMAT = 3
#: The fields of a run's ``config.json`` that :func:`read_config_file` reads.
CONFIG_FILE_FIELDS = ("format", "config", "env", "env_overrides", "grid", "seeds", "seed0", "eval_episodes",
                      "vmap_rows", "fast_compile")


class Axis(NamedTuple):
    """One swept field: ``kind`` is ``"config"`` (a HyperParams leaf) or ``"env"`` (an env params leaf)."""

    name: str
    kind: str
    values: np.ndarray  # [n], as given (float64; int64 for integer env fields)
    dtype: Any  # of the traced leaf: float32 (int32 for integer env fields)


class Plan(NamedTuple):
    """A run's validated arguments: ``config`` with every swept Config field at its first grid value,
    ``overrides`` without the swept env fields, the grid's ``axes`` and the ``spec``; and what they build, once:
    the ``env``, its ``env_params`` and the ``static`` bundle (:func:`run_env`)."""

    config: Config
    env_name: str
    overrides: dict[str, Any]
    axes: list[Axis]
    seeds: int
    seed0: int
    chunk: int
    eval_episodes: int
    vmap_rows: int
    fast_compile: bool
    spec: dict[str, Any]
    env: Any
    env_params: Any
    static: Static

    @property
    def shape(self) -> tuple[int, ...]:
        """The grid's shape (``()`` without a grid)."""
        return tuple(len(a.values) for a in self.axes)

    @property
    def rows(self) -> int:
        """Grid points x seeds."""
        return int(np.prod(self.shape, dtype=np.int64)) * self.seeds

    def grid_shape(self, x: np.ndarray) -> np.ndarray:
        """Row-major ``[rows, ...]`` as ``[*shape, seeds, ...]``."""
        return np.asarray(x).reshape(self.shape + (self.seeds,) + np.shape(x)[1:])

    def inputs(self) -> tuple[np.ndarray, HyperParams, Any]:
        """Every row's key, hyperparameters and env params, host arrays ``[rows, ...]`` (point-major, seed
        fastest; seed ``k`` has the key of ``PRNGKey(seed0 + k)`` at every point)."""
        keys = np.tile(np.asarray(seed_keys(self.seeds, self.seed0)), (self.rows // self.seeds, 1))
        hps, eps = row_inputs(self.config.hyperparams(), self.env_params, self.rows,
                              grid_columns(self.axes, self.seeds))
        return keys, hps, eps


def plan_run(config: Config, env_name: str, env_overrides: Mapping[str, Any] | None,
             grid: Mapping[str, Sequence[float]] | None, *, seeds: int, seed0: int, chunk: int, eval_episodes: int,
             vmap_rows: int, fast_compile: bool) -> Plan:
    """Every argument of a run checked (``ValueError`` naming the bad one, before anything compiles), its env
    and static bundle built (:func:`run_env`) and its spec. The swept Config fields are checked first (the
    static bundle is built at their first values), the swept env fields against the env built."""
    if not isinstance(config, Config):
        raise ValueError(f"config must be an mcpo_jax.config.Config, got {type(config).__name__}")
    grid = {} if grid is None else grid
    if not isinstance(grid, Mapping):
        raise ValueError(f"grid must be a dict of field name -> list of values, got {type(grid).__name__}")
    # A swept env field is set per point by the grid: an override of it is not the run's.
    overrides = {k: v for k, v in dict(env_overrides or {}).items() if k in TRACEABLE or k not in grid}
    config_axes = {n: _config_axis(config, n, v) for n, v in grid.items() if n in TRACEABLE}
    config = config.replace(**{n: float(a.values[0]) for n, a in config_axes.items()})
    env, env_params, static = run_env(config, env_name, overrides)  # bad names / overrides raise here
    fields = env_param_fields(env_params)
    axes = [config_axes[n] if n in config_axes else _env_axis(env_name, overrides, env, fields, n, v)
            for n, v in grid.items()]
    seeds, seed0, chunk = check_int("seeds", seeds, 1), check_int("seed0", seed0, 0), check_int("chunk", chunk, 1)
    eval_episodes, vmap_rows = check_int("eval_episodes", eval_episodes, 0), check_int("vmap_rows", vmap_rows, 1)
    spec = run_spec(config, env_name, overrides, seeds, seed0, {a.name: a.values for a in axes}, eval_episodes)
    if vmap_rows > 1:
        spec["vmap_rows"] = vmap_rows
    if fast_compile:
        spec["fast_compile"] = True
    return Plan(config, env_name, overrides, axes, seeds, seed0, chunk, eval_episodes, vmap_rows,
                bool(fast_compile), spec, env, env_params, static)


def run_env(config: Config, env_name: str, overrides: Mapping[str, Any]) -> tuple[Any, Any, Static]:
    """``(env, env_params, static)``: the env of a run and its static bundle, the one place a run builds them
    (:func:`plan_run` for training, :func:`mcpo_jax.runner.folder.load_run` for a saved run)."""
    env, env_params = envs_jax.make(env_name, **overrides)
    return env, env_params, make_static(config, env, env_params)


def run_spec(config: Config, env_name: str, env_overrides: Mapping[str, Any] | None, seeds: int, seed0: int,
             grid: Mapping[str, Sequence[float]] | None = None, eval_episodes: int = 0) -> dict[str, Any]:
    """What identifies a run (compared on resume)."""
    return _jsonable({"format": FORMAT, "config": config.to_dict(), "env": env_name,
                      "env_overrides": dict(env_overrides or {}),
                      "grid": {k: list(np.asarray(v).tolist()) for k, v in (grid or {}).items()},
                      "seeds": seeds, "seed0": seed0, "eval_episodes": eval_episodes})


# ------------------------------------------------------------------------------------------------
# The grid


def validate_grid(config: Config, env_name: str, env_overrides: Mapping[str, Any] | None,
                  grid: Mapping[str, Sequence[float]] | None) -> list[Axis]:
    """Check a grid with the rest of a run's arguments (:func:`plan_run`); return its axes in ``grid`` order.
    Raises ``ValueError`` naming the bad field (unknown, static, not a numeric scalar, empty, non-finite or
    out-of-range value) before anything is compiled."""
    return plan_run(config, env_name, env_overrides, grid, seeds=1, seed0=0, chunk=1, eval_episodes=0,
                    vmap_rows=1, fast_compile=False).axes


def env_param_fields(env_params: Any) -> dict[str, Any]:
    """The pytree fields of an env params dataclass: name -> value."""
    return {f.name: getattr(env_params, f.name) for f in dataclasses.fields(env_params)
            if f.metadata.get("pytree_node", True)}


def _numeric_scalar(x: Any) -> bool:
    if isinstance(x, bool) or not isinstance(x, (int, float, np.ndarray, np.generic, jax.Array)):
        return False
    a = np.asarray(x)
    return a.ndim == 0 and (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer))


def _numbers(name: str, values: Any) -> list[Any]:
    """A grid field's values as a list of finite numbers; ``ValueError`` naming the field otherwise."""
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
    return values


def _config_axis(config: Config, name: str, values: Any) -> Axis:
    """The axis of a traceable Config field, every value checked by building its Config."""
    if name == "cost_limit" and config.cost_limit is None:
        raise ValueError("grid field 'cost_limit' is the bound of the per-step cost constraint, which is "
                         "chosen statically: set Config.cost_limit to a number (algo='cpo') to sweep it")
    values = _numbers(name, values)
    for v in values:
        try:
            config.replace(**{name: float(v)})
        except ValueError as err:
            raise ValueError(f"grid field {name!r}: {err}") from None
    return Axis(name, "config", np.asarray(values, np.float64), np.float32)


def _env_axis(env_name: str, overrides: dict[str, Any], env: Any, fields: dict[str, Any], name: Any,
              values: Any) -> Axis:
    """The axis of an env params field, every value checked by building its env."""
    _check_env_field(env_name, env, fields, name)
    values = _numbers(name, values)
    integer = np.issubdtype(np.asarray(fields[name]).dtype, np.integer)
    if integer and any(float(v) != int(v) for v in values):
        raise ValueError(f"grid field {name!r} is an integer field; got {values!r}")
    for v in values:
        try:
            envs_jax.make(env_name, **dict(overrides, **{name: int(v) if integer else float(v)}))
        except ValueError as err:
            raise ValueError(f"grid field {name!r}: {err}") from None
    return Axis(name, "env", np.asarray(values, np.int64 if integer else np.float64),
                np.int32 if integer else np.float32)


def _check_env_field(env_name: str, env: Any, fields: dict[str, Any], name: Any) -> None:
    """``ValueError`` for a grid name that is not a numeric scalar env params field, saying why."""
    names = sorted(set(TRACEABLE) | {n for n, v in fields.items() if _numeric_scalar(v)})
    sweepable = ", ".join(names)
    if not isinstance(name, str):
        raise ValueError(f"grid field names must be strings, got {name!r}")
    if name in fields:
        if not _numeric_scalar(fields[name]):
            raise ValueError(f"grid field {name!r} of {env_name} is not a numeric scalar "
                             f"(shape {np.shape(fields[name])}); sweepable fields: {sweepable}")
        return
    if name in {f.name for f in dataclasses.fields(Config)}:
        raise ValueError(f"grid field {name!r} is a static Config field (it fixes shapes or the compiled "
                         f"program); run once per value. Sweepable: {sweepable}")
    if hasattr(env, name) and not callable(getattr(env, name)):
        raise ValueError(f"grid field {name!r} is a static option of {env_name} (it fixes shapes or the "
                         f"compiled program); set it in env_overrides and run once per value. "
                         f"Sweepable: {sweepable}")
    raise ValueError(f"grid field {name!r} does not exist{did_you_mean(name, names)}; "
                     f"sweepable fields of {env_name}: {sweepable}")


def grid_points(axes: Sequence[Axis]) -> dict[str, np.ndarray]:
    """The Cartesian product, point-major in ``axes`` order (last axis fastest): name -> ``[P]``."""
    if not axes:
        return {}
    idx = list(itertools.product(*(range(len(a.values)) for a in axes)))
    return {a.name: a.values[np.asarray([i[j] for i in idx])] for j, a in enumerate(axes)}


def seed_keys(seeds: int, seed0: int = 0) -> Array:
    """Keys ``[seeds, 2]``: seed ``k`` is ``PRNGKey(seed0 + k)`` (the same key for seed k in every run)."""
    return jax.vmap(jax.random.PRNGKey)(jnp.arange(seed0, seed0 + seeds))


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
    # dataclasses.replace, as env_param_fields reads dataclasses.fields: any dataclass of params will do
    return dataclasses.replace(hp_rows, **hp_cols), dataclasses.replace(ep_rows, **ep_cols)


def grid_columns(axes: Sequence[Axis], seeds: int) -> dict[str, np.ndarray]:
    """Each swept field's value per row (point-major, seed fastest), in the traced dtype: name -> ``[rows]``."""
    points = grid_points(axes)
    return {a.name: np.repeat(points[a.name], seeds).astype(a.dtype) for a in axes}


# ------------------------------------------------------------------------------------------------
# Resuming: the same run?


def _resolved(spec: Any) -> Any:
    """``spec`` with its env overrides replaced by the env they build (:func:`_with_env`), so that two override
    dicts giving the same env (e.g. one naming a default value) are the same run; a Config field missing from a
    saved config reads as its default (a field added in a later version leaves the computation unchanged)."""
    if not isinstance(spec, dict) or "env" not in spec or "env_overrides" not in spec:
        return spec
    if isinstance(spec.get("config"), dict):
        spec = dict(spec, config={**Config().to_dict(), **spec["config"]})
    try:
        env, params = envs_jax.make(spec["env"], **spec["env_overrides"])
    except (ValueError, TypeError):
        return spec
    return _with_env(spec, env, params)


def _with_env(spec: dict[str, Any], env: Any, params: Any) -> dict[str, Any]:
    """``spec`` with its env overrides replaced by the env's params and static options."""
    leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    resolved = {jax.tree_util.keystr(path): np.asarray(x).tolist() for path, x in leaves}
    static = static_options(env)  # the env's own list (envs_jax.contract.static_options)
    return dict(spec, env_overrides={"params": resolved, "static": static})


def same_run(a: Any, b: Any) -> bool:
    """Whether two run specs describe the same computation."""
    return a == b or _resolved(a) == _resolved(b)


def spec_differences(old: Any, new: dict[str, Any]) -> list[str]:
    """Names of what differs between two specs (``config.<field>`` for Config fields)."""
    return _differences(_resolved(old), _resolved(new))


def _differences(old: Any, new: dict[str, Any]) -> list[str]:
    if not isinstance(old, dict):
        return ["everything (the saved spec is unreadable)"]
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if key == "config" and isinstance(a, dict) and isinstance(b, dict):
            out += [f"config.{f}" for f in sorted(set(a) | set(b)) if a.get(f) != b.get(f)]
        elif a != b:
            out.append(key)
    return out


def check_out(out: Path | None, plan: Plan, force: bool) -> bool:
    """Whether ``out`` holds a checkpoint of ``plan``'s run to resume; raises ``ValueError`` (before anything
    compiles) for a folder of another run or format, unless ``force``. The plan's own env stands for its
    overrides; only the saved run's env is built."""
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
    if saved == plan.spec:
        return True
    old, new = _resolved(saved), _with_env(plan.spec, plan.env, plan.env_params)
    if old == new:
        return True
    if force:
        return False
    raise ValueError(f"{ckpt} belongs to a different run ({', '.join(_differences(old, new))} differ); "
                     f"use another out, or force (--force) to start over")


def _jsonable(x: Any) -> Any:
    return json.loads(json.dumps(x, default=lambda v: np.asarray(v).tolist()))


def read_config_file(path: str, allow_grid: bool = False) -> dict[str, Any]:
    """The fields of a run's ``config.json`` (JSON, or YAML when the file ends in .yaml/.yml and PyYAML is
    installed), checked against :data:`CONFIG_FILE_FIELDS` (``mcpo train --config`` and ``mcpo sweep --config``;
    only a sweep takes a grid). Errors name ``--config``."""
    file = Path(path)
    try:
        text = file.read_text()
    except OSError as err:
        raise ValueError(f"--config {path}: {err.strerror or err}") from None
    if file.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise ValueError(f"--config {path}: reading YAML needs PyYAML (pip install pyyaml); or give the "
                             f"file as JSON") from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise ValueError(f"--config {path} is not valid YAML: {err}") from None
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"--config {path} is not valid JSON: {err}") from None
    if not isinstance(data, dict):
        raise ValueError(f"--config {path} must hold a mapping of the fields {', '.join(CONFIG_FILE_FIELDS)}")
    unknown = sorted(set(data) - set(CONFIG_FILE_FIELDS))
    if unknown:
        raise ValueError(f"--config {path}: unknown field {unknown[0]!r}; the fields are "
                         f"{', '.join(CONFIG_FILE_FIELDS)}")
    if data.get("grid") and not allow_grid:
        raise ValueError(f"--config {path} has a grid ({', '.join(data['grid'])}): train it with mcpo sweep")
    if data.get("format", FORMAT) != FORMAT:
        raise ValueError(f"--config {path} is a run of format {data['format']}; this mcpo-jax reads format {FORMAT}")
    for name, kind in (("config", dict), ("env_overrides", dict)):
        if name in data and not isinstance(data[name], kind):
            raise ValueError(f"--config {path}: {name} must be a mapping, got {data[name]!r}")
    return data
