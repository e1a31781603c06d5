"""What identifies a run, checked before anything compiles: the validated arguments (:class:`Plan`) and the
spec, which a run folder's checkpoint records and a resumed run must match.

The spec holds the run folder format, the config (a swept Config field at its first grid value), the env and
its overrides (a swept env field dropped: the grid sets it per point), the grid, the seeds and the evaluation
episodes; ``vmap_rows`` and ``fast_compile`` when set, since they change the bits. The devices are not in it:
a row's bits do not depend on them, so a run resumes on any number of devices or processes. Two specs are the
same run when they build the same computation (:func:`same_run`): overrides that give the same env match, and
a Config field added in a later version reads as its default (which leaves the computation unchanged).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

import envs_jax
from envs_jax.contract import static_options
from mcpo_jax.config import Config, check_int
from mcpo_jax.runner import checkpoint
from mcpo_jax.runner.grid import Axis, validate_grid

#: Version of the run folder layout; folders of another version are refused, not converted.
FORMAT = 3
#: The fields of a run's ``config.json`` that :func:`read_config_file` reads.
CONFIG_FILE_FIELDS = ("format", "config", "env", "env_overrides", "grid", "seeds", "seed0", "eval_episodes",
                      "vmap_rows", "fast_compile")


class Plan(NamedTuple):
    """A run's validated arguments: ``config`` with every swept Config field at its first grid value,
    ``overrides`` without the swept env fields, the grid's ``axes``, and the ``spec``."""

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


def plan_run(config: Config, env_name: str, env_overrides: Mapping[str, Any] | None,
             grid: Mapping[str, Sequence[float]] | None, *, seeds: int, seed0: int, chunk: int, eval_episodes: int,
             vmap_rows: int, fast_compile: bool) -> Plan:
    """Every argument of a run checked (``ValueError`` naming the bad one) and its spec."""
    env_overrides = dict(env_overrides or {})
    axes = validate_grid(config, env_name, env_overrides, grid)
    seeds, seed0, chunk = check_int("seeds", seeds, 1), check_int("seed0", seed0, 0), check_int("chunk", chunk, 1)
    eval_episodes, vmap_rows = check_int("eval_episodes", eval_episodes, 0), check_int("vmap_rows", vmap_rows, 1)
    config = config.replace(**{a.name: float(a.values[0]) for a in axes if a.kind == "config"})
    swept_env = {a.name for a in axes if a.kind == "env"}
    overrides = {k: v for k, v in env_overrides.items() if k not in swept_env}
    spec = run_spec(config, env_name, overrides, seeds, seed0, {a.name: a.values for a in axes}, eval_episodes)
    if vmap_rows > 1:
        spec["vmap_rows"] = vmap_rows
    if fast_compile:
        spec["fast_compile"] = True
    return Plan(config, env_name, overrides, axes, seeds, seed0, chunk, eval_episodes, vmap_rows,
                bool(fast_compile), spec)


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
    static = static_options(env)  # the env's own list (envs_jax.contract.static_options)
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
