"""Run folders after training: load them, evaluate their final policies, plot them.

- :func:`load_run`: a run folder of :func:`mcpo_jax.runner.run` (``mcpo train``, ``mcpo sweep``, ``mcpo
  reproduce``) as a :class:`Run`: its spec, Config, env, metrics and the latest parameters of every seed (a
  finished run's ``params.npz``, or an unfinished run's ``checkpoint.npz``).
- :func:`evaluate_run`: the final stochastic policy of every seed on fresh episodes (``mcpo eval``); with the
  run's own evaluation keys, so ``episodes`` equal to the run's ``eval_episodes`` gives the run's ``eval.json``.
- :func:`plot_runs`: the learning curves of several runs side by side (``mcpo plot``) and, for navigation envs,
  the deterministic paths of the final policies over the layout.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import envs_jax
from mcpo_jax import checkpoint, devices, plots
from mcpo_jax.config import TRACEABLE, Config
from mcpo_jax.evaluate import deterministic_trajectory
from mcpo_jax.runner import EVAL_FIELDS, FORMAT, eval_row, row_inputs, seed_keys
from mcpo_jax.update import METRICS, init, make_static, policy

#: The learning-curve panels of :func:`plot_runs`: (metric, y label).
PLOT_PANELS = (("return", "return"), ("unsafe_prob", "unsafe probability"), ("safe_return", "safe return"))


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

    def policy(self, policy_params: Any, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(mean, log_std)`` of the Gaussian policy at raw observations (one seed's ``params["policy"]``)."""
        return policy(make_static(self.config, self.env, self.env_params), policy_params, obs)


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
    env, env_params = envs_jax.make(spec["env"], **spec["env_overrides"])
    axes = _axes(path, spec, meta)
    grid = {a: list(spec["grid"][a]) for a in axes}
    shape = tuple(len(grid[a]) for a in axes)
    seeds, seed0 = int(spec["seeds"]), int(spec["seed0"])
    rows = int(np.prod(shape, dtype=np.int64)) * seeds
    static = make_static(config, env, env_params)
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
               params=params, eval=ev)


def evaluate_run(run: Run, episodes: int = 1000, zero_risk: bool = False) -> dict[str, Any]:
    """Evaluate the latest stochastic policy of every grid point and seed on ``episodes`` episodes with every
    risk set to 0 (``task``: the paper's task performance) and, unless ``zero_risk``, with the true risk
    (``eval``). Returns ``{"episodes": N, "task": {field: [*shape, seeds]}, "eval": {...}}`` with the fields
    :data:`mcpo_jax.runner.EVAL_FIELDS` as nested lists; seed ``k`` uses the run's evaluation keys
    (``fold_in(PRNGKey(seed0 + k), EVAL_SALT)``), as the runner's own evaluation does."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    parts = ("task",) if zero_risk else ("task", "eval")
    points = run.points
    num_points, rows = len(points), len(points) * run.seeds
    keys = jnp.tile(seed_keys(run.seeds, run.seed0), (num_points, 1))  # seed k: the same key at every point
    env_axes = [a for a in run.axes if a not in TRACEABLE]  # Config axes do not change an episode
    values = {a: np.repeat(np.asarray([run.grid[a][idx[run.axes.index(a)]] for idx in points]), run.seeds)
              .astype(np.asarray(getattr(run.env_params, a)).dtype) for a in env_axes}
    static = make_static(run.config, run.env, run.env_params)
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


def _curve_label(run: Run, idx: tuple[int, ...], names: dict[Path, str]) -> str:
    name, point = names[run.path], run.point_label(idx)
    extra = [x for x in (run.config.algo if run.config.algo not in name.split("/")[-1] else "", point) if x]
    return f"{name} ({', '.join(extra)})" if extra else name


def plot_runs(runs: Sequence[Run], png: str | Path, title: str | None = None) -> Path:
    """One PNG of ``runs``: a row of learning-curve panels (return, unsafe probability with the bound
    ``1 - delta`` of every run, safe return; mean over seeds with a t-based 95% band, one curve per run and
    grid point) and, when the runs are navigation envs, a row with the deterministic paths (risks off, from
    the env's start) of every seed's final policy over the layout, one panel per run and grid point (seed 0
    bold). Written atomically; returns ``png``."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    from mcpo_jax.stats import mean_ci

    if not runs:
        raise ValueError("plot_runs needs at least one run")
    names: dict[Path, str] = {}
    for r in runs:
        name = r.path.name
        names[r.path] = name if sum(x.path.name == name for x in runs) == 1 else f"{r.path.parent.name}/{name}"
    curves = [(r, idx) for r in runs for idx in r.points]
    nav = [(r, idx) for r, idx in curves if hasattr(r.env_params, "regions")]
    cols = max(len(PLOT_PANELS), min(len(nav), 6))
    fig = Figure(figsize=(4.6 * cols, 3.9 * (2 if nav else 1)))
    axes = fig.subplots(2 if nav else 1, cols, squeeze=False)
    cycle = [f"C{i}" for i in range(10)]
    for p, (metric, ylabel) in enumerate(PLOT_PANELS):
        ax = axes[0][p]
        bounds: set[float] = set()
        for c, (r, idx) in enumerate(curves):
            y = np.asarray(r.metrics[metric][idx], np.float64)  # [seeds, done]
            mean, lo, hi, _ = mean_ci(y, axis=0)
            it = np.arange(y.shape[1])
            ax.plot(it, mean, color=cycle[c % 10], lw=1.6, label=_curve_label(r, idx, names))
            ax.fill_between(it, lo, hi, color=cycle[c % 10], alpha=0.2, lw=0)
            bounds.add(round(1.0 - r.point(idx)[0].delta, 12))
        if metric == "unsafe_prob":
            for b in sorted(bounds):
                ax.axhline(b, color="k", ls="--", lw=1.0, label=f"1 - delta = {b:g}")
            ax.set_ylim(-0.03, 1.03)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("iteration")
        ax.set_ylabel(ylabel)
        ax.set_title(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes[0][len(PLOT_PANELS):]:
        ax.set_visible(False)
    for p, (r, idx) in enumerate(nav[:cols]):
        ax = axes[1][p]
        config, ep = r.point(idx)
        static = make_static(config, r.env, ep)

        def path(policy_params: Any, ep: Any = ep, static: Any = static) -> tuple[jax.Array, jax.Array]:
            return deterministic_trajectory(static.env, ep, partial(policy, static), policy_params, start=ep.start)

        pp = jax.tree_util.tree_map(lambda x, idx=idx: x[idx], r.params["policy"])
        pos, reached = jax.device_get(jax.jit(jax.vmap(path))(pp))
        plots.draw_regions(ax, jax.device_get(ep.regions), goal=np.asarray(ep.goal),
                           goal_radius=float(np.asarray(ep.goal_radius)), bound=float(np.asarray(ep.bound)))
        color = cycle[curves.index((r, idx)) % 10]
        for s in range(pos.shape[0]):
            xy = np.asarray(pos[s])[np.asarray(reached[s], bool)]
            ax.plot(xy[:, 0], xy[:, 1], color=color, lw=2.2 if s == 0 else 0.8, alpha=1.0 if s == 0 else 0.5)
        start = np.asarray(ep.start)
        ax.plot([start[0]], [start[1]], "ko", ms=5)
        ax.set_title(f"{_curve_label(r, idx, names)}: paths", fontsize=9)
    if nav:
        for ax in axes[1][len(nav[:cols]):]:
            ax.set_visible(False)
    fig.suptitle(title or ", ".join(f"{names[r.path]}: {r.env_name}" for r in runs))
    fig.tight_layout()
    plots.save_png(fig, png)
    return Path(png)
