"""The grid of a run: which fields are swept, the points, and every row's inputs.

A grid field is a traceable Config field (:data:`mcpo_jax.config.TRACEABLE`: ``delta``, ``gamma``, ...) or a
numeric scalar field of the env's params pytree (``unsafe_reward``, ``rho``, ...). Both are pytree leaves,
so a point is data: grid x seeds is one leading axis of ``P * S`` rows, point-major with the seed fastest.
Static env options (``max_steps``, ``random_start``) and static Config fields (``num_envs``, ``algo``) fix
the compiled program and cannot be swept. Every row gets all of its hyperparameters and env params as data
(:func:`row_inputs`): a swept field is only a column of other values, so a seed run and each point of a grid
run the same program.

Common random numbers: seed ``k`` uses ``PRNGKey(seed0 + k)`` at every point (:func:`seed_keys`), so points
differ only by their swept values. This makes MCPO's invariance to the unsafe reward exact (every metric but
``return`` and every parameter bit-identical across unsafe rewards).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs_jax
from envs_jax.core import did_you_mean
from envs_jax.wrappers import without_stats
from mcpo_jax.config import TRACEABLE, Config, HyperParams

Array = jax.Array


class Axis(NamedTuple):
    """One swept field: ``kind`` is ``"config"`` (a HyperParams leaf) or ``"env"`` (an env params leaf)."""

    name: str
    kind: str
    values: np.ndarray  # [n], as given (float64; int64 for integer env fields)
    dtype: Any  # of the traced leaf: float32 (int32 for integer env fields)


def env_param_fields(env_params: Any) -> dict[str, Any]:
    """The pytree fields of an env params dataclass: name -> value."""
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
    env_fields = env_param_fields(base_ep)
    sweepable = sorted(set(TRACEABLE) | {n for n, v in env_fields.items() if _numeric_scalar(v)})
    axes = []
    for name, values in grid.items():
        kind = _axis_kind(config, env_name, without_stats(env), env_fields, sweepable, name)
        axes.append(_axis(config, env_name, env_overrides, env_fields, name, kind, values))
    return axes


def _axis_kind(config: Config, env_name: str, raw_env: Any, env_fields: dict[str, Any], sweepable: list[str],
               name: Any) -> str:
    """``"config"`` or ``"env"``; ``ValueError`` for a name that cannot be swept, saying why."""
    if not isinstance(name, str):
        raise ValueError(f"grid field names must be strings, got {name!r}")
    if name == "cost_limit" and config.cost_limit is None:
        raise ValueError("grid field 'cost_limit' is the bound of the per-step cost constraint, which is "
                         "chosen statically: set Config.cost_limit to a number (algo='cpo') to sweep it")
    if name in TRACEABLE:
        return "config"
    if name in env_fields:
        if not _numeric_scalar(env_fields[name]):
            raise ValueError(f"grid field {name!r} of {env_name} is not a numeric scalar "
                             f"(shape {np.shape(env_fields[name])}); sweepable fields: {', '.join(sweepable)}")
        return "env"
    if name in {f.name for f in dataclasses.fields(Config)}:
        raise ValueError(f"grid field {name!r} is a static Config field (it fixes shapes or the compiled "
                         f"program); run once per value. Sweepable: {', '.join(sweepable)}")
    if hasattr(raw_env, name) and not callable(getattr(raw_env, name)):
        raise ValueError(f"grid field {name!r} is a static option of {env_name} (it fixes shapes or the "
                         f"compiled program); set it in env_overrides and run once per value. "
                         f"Sweepable: {', '.join(sweepable)}")
    raise ValueError(f"grid field {name!r} does not exist{did_you_mean(name, sweepable)}; sweepable fields of "
                     f"{env_name}: {', '.join(sweepable)}")


def _axis(config: Config, env_name: str, env_overrides: dict[str, Any], env_fields: dict[str, Any], name: str,
          kind: str, values: Any) -> Axis:
    """The axis of one grid field, every value checked by building its Config or env."""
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
        return Axis(name, kind, np.asarray(values, np.float64), np.float32)
    integer = np.issubdtype(np.asarray(env_fields[name]).dtype, np.integer)
    if integer and any(float(v) != int(v) for v in values):
        raise ValueError(f"grid field {name!r} is an integer field; got {values!r}")
    for v in values:
        try:
            envs_jax.make(env_name, **dict(env_overrides, **{name: int(v) if integer else float(v)}))
        except ValueError as err:
            raise ValueError(f"grid field {name!r}: {err}") from None
    return Axis(name, kind, np.asarray(values, np.int64 if integer else np.float64),
                np.int32 if integer else np.float32)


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
    return hp_rows.replace(**hp_cols), ep_rows.replace(**ep_cols)


def grid_columns(axes: Sequence[Axis], seeds: int) -> dict[str, np.ndarray]:
    """Each swept field's value per row (point-major, seed fastest), in the traced dtype: name -> ``[rows]``."""
    points = grid_points(axes)
    return {a.name: np.repeat(points[a.name], seeds).astype(a.dtype) for a in axes}
