"""Run folders: what a run writes, and reading them back after training.

Files under a run's ``out``: ``checkpoint.npz`` and ``metrics.csv`` (one row per grid point, seed and
iteration), both rewritten after every chunk (:func:`save_chunk`), ``.lock`` (:mod:`mcpo_jax.runner.lock`),
and at the end ``config.json`` (the spec), ``metrics.json`` (name -> nested list ``[*grid shape, seeds,
iterations]``), ``params.npz`` (final parameters, leaves ``[*grid shape, seeds, ...]``) and, with evaluation,
``eval.json`` (:func:`write_outputs`); all written atomically.

- :func:`load_run`: a run folder of :func:`mcpo_jax.runner.loop.run` (``mcpo train``, ``mcpo sweep``, ``mcpo
  reproduce``) as a :class:`Run`: its spec, Config, env, metrics and the latest parameters of every seed (a
  finished run's ``params.npz``, or an unfinished run's ``checkpoint.npz``).
- :func:`evaluate_run`: the final policy of every seed on fresh episodes (``mcpo eval``): sampled actions with the
  true risk (``eval``) and with every risk 0 (``task``), and the mean action (``mean``), each with the episode
  cost and the unsafe-end probability; with the run's own evaluation keys, so ``episodes`` equal to the run's
  ``eval_episodes`` gives the run's ``eval.json``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import json
from collections.abc import Mapping
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mcpo_jax.algo.evaluate import EVAL_FIELDS, EVAL_PARTS, eval_row
from mcpo_jax.algo.update import METRICS, init, policy
from mcpo_jax.atomic import atomic_write_text
from mcpo_jax.config import TRACEABLE, Config, check_int
from mcpo_jax.runner import checkpoint, devices
from mcpo_jax.runner.spec import FORMAT, Plan, row_inputs, run_env, seed_keys


@dataclasses.dataclass(frozen=True)
class Run:
    """A loaded run folder. ``metrics[name]`` is ``[*shape, seeds, done]`` and ``params`` has leaves
    ``[*shape, seeds, ...]`` (``shape`` is the grid's shape, ``()`` without a grid); ``eval`` is the folder's
    ``eval.json`` (or ``None``)."""

    path: Path
    spec: dict[str, Any]
    config: Config
    env_name: str
    env: Any
    env_params: Any
    axes: list[str]
    grid: dict[str, list[float]]
    shape: tuple[int, ...]
    seeds: int
    seed0: int
    done: int
    metrics: dict[str, np.ndarray]
    params: Any
    eval: dict[str, Any] | None
    static: Any = dataclasses.field(repr=False, compare=False)  # the static bundle (spec.run_env), built once

    @property
    def complete(self) -> bool:
        """Whether every iteration of the config is done."""
        return self.done >= self.config.num_iterations

    @property
    def points(self) -> list[tuple[int, ...]]:
        """The grid points' indices (``[()]`` without a grid)."""
        return list(itertools.product(*(range(n) for n in self.shape)))

    def point_label(self, idx: tuple[int, ...]) -> str:
        """``unsafe_reward=-500, delta=0.1`` for a grid point ("" without a grid)."""
        return ", ".join(f"{a}={self.grid[a][i]:g}" for a, i in zip(self.axes, idx, strict=True))

    def point(self, idx: tuple[int, ...]) -> tuple[Config, Any]:
        """The Config and env params of a grid point."""
        config, ep = self.config, self.env_params
        for a, i in zip(self.axes, idx, strict=True):
            value = self.grid[a][i]
            if a in TRACEABLE:
                config = config.replace(**{a: float(value)})
            else:
                ep = ep.replace(**{a: jnp.asarray(value, jnp.asarray(getattr(ep, a)).dtype)})
        return config, ep

    def policy(self, policy_params: Any, obs: jax.Array) -> tuple[jax.Array, ...]:
        """The policy's distribution parameters at raw observations (one seed's ``params["policy"]``):
        ``(mean, log_std)`` of the Gaussian (Box actions) or ``(logits,)`` (Discrete actions)."""
        return policy(self.static, policy_params, obs)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{path} is unreadable: {err}") from None


def _axes(path: Path, spec: dict[str, Any], meta: dict[str, Any] | None) -> list[str]:
    """The grid fields in the order of the arrays' axes. The saved spec's JSON has sorted keys, so the order
    comes from the checkpoint's or ``params.npz``'s ``axes``, else from the columns of ``metrics.csv``."""
    names = set(spec["grid"])
    if len(names) <= 1:
        return list(spec["grid"])
    candidates = [meta.get("axes") if meta else None]
    if (path / "params.npz").exists():
        candidates.append(checkpoint.read_meta(path / "params.npz").get("axes"))
    if (path / "metrics.csv").exists():
        with open(path / "metrics.csv") as f:
            header = f.readline().strip().split(",")
        candidates.append(header[: header.index("seed")] if "seed" in header else None)
    for axes in candidates:
        if isinstance(axes, list) and set(axes) == names and len(axes) == len(names):
            return axes
    raise ValueError(f"{path}: the order of the grid fields {', '.join(sorted(names))} is recorded nowhere "
                     f"(no checkpoint.npz, params.npz or metrics.csv that names them)")


def load_run(path: str | Path) -> Run:
    """Load the run folder ``path`` (see :class:`Run`); raises ``ValueError`` naming what is missing or
    unreadable. A finished run reads ``config.json``, ``metrics.json`` and ``params.npz``; an unfinished one
    its ``checkpoint.npz`` (the parameters and metrics of the last finished chunk)."""
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"run folder {path} does not exist (or is not a folder)")
    ckpt, params_file = path / "checkpoint.npz", path / "params.npz"
    meta = checkpoint.read_meta(ckpt) if ckpt.exists() else None
    if meta is not None:
        spec = meta.get("spec")
    elif (path / "config.json").exists():
        spec = _read_json(path / "config.json")
    else:
        raise ValueError(f"{path} is not a run folder: it has neither checkpoint.npz nor config.json")
    if not isinstance(spec, dict) or spec.get("format") != FORMAT:
        version = spec.get("format", 1) if isinstance(spec, dict) else None
        raise ValueError(f"{path} holds a run of format {version}; this mcpo-jax reads format {FORMAT}")
    config = Config.from_dict(spec["config"])
    env, env_params, static = run_env(config, spec["env"], spec["env_overrides"])
    axes = _axes(path, spec, meta)
    grid = {a: list(spec["grid"][a]) for a in axes}
    shape = tuple(len(grid[a]) for a in axes)
    seeds, seed0 = int(spec["seeds"]), int(spec["seed0"])
    rows = int(np.prod(shape, dtype=np.int64)) * seeds
    one = jax.eval_shape(partial(init, static), jax.random.PRNGKey(0), config.hyperparams(), env_params).params
    template = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(shape + (seeds,) + a.shape, a.dtype), one)

    def grid_shape(x: np.ndarray) -> np.ndarray:
        return np.asarray(x).reshape(shape + (seeds,) + np.shape(x)[1:])

    finished = params_file.exists() and (path / "metrics.json").exists()
    if finished and meta is not None:  # a finished run's files, unless a later run is under way in the folder
        finished = (int(meta["done"]) >= config.num_iterations
                    and checkpoint.read_meta(params_file).get("spec") == spec)
    if finished:
        params, _ = checkpoint.load(params_file, template)
        metrics = {k: np.asarray(v, np.float32) for k, v in _read_json(path / "metrics.json").items()}
        done = int(next(iter(metrics.values())).shape[-1])
    elif meta is not None:
        done = int(meta["done"])
        arrays = checkpoint.read_arrays(ckpt)
        names = checkpoint.leaf_names({"state": {"params": template}})
        missing = [n for n in names if n not in arrays]
        if missing or any(f"metrics/{k}" not in arrays for k in METRICS):
            raise checkpoint.CheckpointError(f"checkpoint {ckpt} lacks {(missing or ['metrics'])[0]!r}")
        leaves = [grid_shape(arrays[n]) for n in names]
        params = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), leaves)
        metrics = {k: grid_shape(arrays[f"metrics/{k}"]) for k in METRICS}
        if any(np.shape(v)[: len(shape) + 1] != shape + (seeds,) for v in metrics.values()) or rows == 0:
            raise checkpoint.CheckpointError(f"checkpoint {ckpt} does not match its spec")
    else:
        raise ValueError(f"{path} has no params.npz and metrics.json (finished run) or checkpoint.npz")
    ev = _read_json(path / "eval.json") if (path / "eval.json").exists() else None
    return Run(path=path, spec=spec, config=config, env_name=spec["env"], env=env, env_params=env_params,
               axes=axes, grid=grid, shape=shape, seeds=seeds, seed0=seed0, done=done, metrics=metrics,
               params=params, eval=ev, static=static)


def evaluate_run(run: Run, episodes: int = 1000, zero_risk: bool = False) -> dict[str, Any]:
    """Evaluate the latest policy of every grid point and seed on ``episodes`` fresh episodes: sampled actions
    with every risk set to 0 (``task``: the paper's task performance) and, unless ``zero_risk``, sampled actions
    with the true risk (``eval``: the policy the constraint is about) and the mean action with the true risk
    (``mean``), with the observation statistics the policy carries (frozen). Returns ``{"episodes": N, "task":
    {field: [*shape, seeds]}, "eval": {...}, "mean": {...}}`` with the fields
    :data:`mcpo_jax.algo.evaluate.EVAL_FIELDS` (the episode cost and the unsafe-end probability among them) as
    nested lists; seed ``k`` uses the run's evaluation keys (those of ``PRNGKey(seed0 + k)``), as the runner's
    own evaluation does."""
    check_int("episodes", episodes)
    parts = ("task",) if zero_risk else EVAL_PARTS
    points = run.points
    num_points, rows = len(points), len(points) * run.seeds
    keys = jnp.tile(seed_keys(run.seeds, run.seed0), (num_points, 1))  # seed k: the same key at every point
    env_axes = [a for a in run.axes if a not in TRACEABLE]  # Config axes do not change an episode
    values = {a: np.repeat(np.asarray([run.grid[a][idx[run.axes.index(a)]] for idx in points]), run.seeds)
              .astype(np.asarray(getattr(run.env_params, a)).dtype) for a in env_axes}
    static = run.static
    _, ep_rows = row_inputs(run.config.hyperparams(), run.env_params, rows, values)
    flat = jax.tree_util.tree_map(lambda x: np.asarray(x).reshape((rows,) + np.shape(x)[len(run.shape) + 1:]),
                                  run.params["policy"])
    one = partial(eval_row, static, episodes=episodes, parts=parts)
    res = jax.device_get(jax.jit(devices.map_rows(one))(flat, keys, ep_rows))  # each row as the runner's own
    out: dict[str, Any] = {"episodes": episodes}
    for part in (p for p in parts if p in res):  # no "task" for an env without a risk-free variant
        out[part] = {f: np.asarray(res[part][f], np.float64).reshape(run.shape + (run.seeds,)).tolist()
                     for f in EVAL_FIELDS}
    return out


def save_chunk(out: Path, plan: Plan, host_state: Any, metrics: dict[str, np.ndarray], done: int) -> None:
    """After a chunk: ``checkpoint.npz`` (the host state ``[rows, ...]`` and the metrics ``[rows, done]``), then
    ``metrics.csv``."""
    checkpoint.save(out / "checkpoint.npz", {"state": host_state, "metrics": metrics},
                    {"spec": plan.spec, "done": done, "axes": [a.name for a in plan.axes]})
    write_metrics_csv(out, _layout(plan), {n: plan.grid_shape(v) for n, v in metrics.items()}, plan.seed0)


def _layout(plan: Plan) -> dict[str, Any]:
    return {"axes": [a.name for a in plan.axes], "grid": {a.name: a.values.tolist() for a in plan.axes},
            "shape": plan.shape, "seeds": plan.seeds}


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
    atomic_write_text(out / "metrics.csv", buf.getvalue())


def write_outputs(out: Path, result: dict[str, Any]) -> None:
    """``config.json``, ``metrics.json``, ``metrics.csv``, ``params.npz`` and (evaluated) ``eval.json``."""
    out.mkdir(parents=True, exist_ok=True)
    metrics = result["metrics"]
    write_metrics_csv(out, result, metrics, result["spec"]["seed0"])
    atomic_write_text(out / "config.json", json.dumps(result["spec"], indent=2, sort_keys=True))
    payload = {k: np.asarray(v).tolist() for k, v in metrics.items()}
    atomic_write_text(out / "metrics.json", json.dumps(payload, allow_nan=True))
    checkpoint.save(out / "params.npz", result["params"], {"spec": result["spec"], "what": "params",
                                                           "axes": result["axes"]})
    if "eval" in result:
        ev = {"episodes": result["spec"]["eval_episodes"]}  # the keys of evaluate_run's (mcpo eval's)
        ev.update({part: {f: np.asarray(v, np.float64).tolist() for f, v in result[part].items()}
                   for part in EVAL_PARTS if part in result})
        atomic_write_text(out / "eval.json", json.dumps(ev, allow_nan=True))
