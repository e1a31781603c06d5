"""``mcpo reproduce``: run the experiments of :mod:`mcpo_jax.experiments.paper`, evaluate, plot, summarise.

Each training run is ``runner.run(..., out=<out>/<exp>/<run>)`` (``<run>`` is the algorithm, or ``lake-cpo``
etc. for fig2): seeds vmapped, a checkpoint after every chunk, resumed bit-identically when the command is
started again. Everything after training is a deterministic function of the final parameters and fixed keys:
the runner's evaluation gives the task performance (every risk set to 0: rho = 0 in navigation, all patch
risks 0 in foraging; the stochastic policy; ``eval_episodes`` episodes per seed) and, for fig2, the
deterministic paths and the mean-action field are one jitted function vmapped over seeds, so a killed and
restarted ``mcpo reproduce`` ends with the same numbers as an uninterrupted one.

Written per experiment, under ``<out>/<exp>/``: ``<exp>.png`` and ``<exp>.csv`` (the plotted data),
``final.csv`` (per-seed final numbers and task performance), ``result.json`` (all of it plus the settings
and the provenance: commit and package versions), ``timing.json``, and per run the runner's files.
``<out>/summary.md`` is rebuilt from what is on disk after every experiment (``summary.write_summary``). An
experiment whose ``result.json`` has the same settings and whose files all exist is not run again; one with
other settings is refused unless ``force``.

"Final" numbers are the mean over the last ``FINAL_WINDOW`` (5) iterations of each seed (NaN iterations,
where no episode ended, are skipped).

Quick mode (``settings.QUICK``) is a smoke test: 2 seeds, 4 iterations, 32 envs x 50 steps, compiled with
XLA's backend optimisation off (compilation dominates a smoke run). The claims are not expected to hold there.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import importlib
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import envs_jax
from envs_jax.geometry import crossing_length
from mcpo_jax.algo import evaluate
from mcpo_jax.atomic import atomic_write_text
from mcpo_jax.experiments.paper import EXPERIMENTS, FIELD_GRID, START, Experiment
from mcpo_jax.experiments.reports import Report
from mcpo_jax.experiments.settings import Settings, experiment_settings, resolve, run_config, same_settings
from mcpo_jax.experiments.stored import FINAL_METRICS, final_values, load_metrics, load_result
from mcpo_jax.experiments.summary import REPORT as SUMMARY
from mcpo_jax.experiments.summary import write_summary
from mcpo_jax.report import plots
from mcpo_jax.report.provenance import provenance
from mcpo_jax.runner import distributed, lock
from mcpo_jax.runner.devices import FAST_COMPILE
from mcpo_jax.runner.loop import run


def report_of(exp: Experiment) -> Report:
    """The report that covers ``exp``: its module's ``REPORT`` (``exp.report``; imported here, at the top, since
    the report modules import the experiments)."""
    return importlib.import_module(f"mcpo_jax.experiments.{exp.report}").REPORT


def write_reports(out: str | Path, names: Sequence[str]) -> list[tuple[str, Path]]:
    """``summary.md``, then each report of the experiments ``names`` that have a result, once (a report covers
    a group: every locomotion task, say); returns ``(the first experiment it was written for, its path)``."""
    written = [("summary", SUMMARY.write(out))]
    done = {SUMMARY}
    for name in names:
        exp = EXPERIMENTS[name]
        report = report_of(exp)
        if report not in done and load_result(Path(out) / exp.path) is not None:
            done.add(report)
            written.append((name, report.write(out)))
    return written


def path_and_field(res: dict[str, Any], fast: bool = False) -> tuple[dict, dict, dict]:
    """Fig. 2 data: deterministic risk-free paths from ``START`` (all seeds), the mean-action field of every
    seed, and per-seed path numbers (``steps``, ``goal``, ``unsafe_length`` D, ``risk`` 1 - (1 - rho)^D,
    ``return`` with rho = 0); plus timing."""
    env, ep, policy = res["env"], res["env_params"], res["policy"]
    pp = res["params"]["policy"]
    bound = float(np.asarray(ep.bound))

    def one(p: Any) -> dict[str, jax.Array]:
        pos, reached = evaluate.deterministic_trajectory(env, ep, policy, p, start=jnp.asarray(START), zero_risk=True)
        X, Y, U, V = evaluate.vector_field(policy, p, bound=bound, n=FIELD_GRID)
        seg = jax.vmap(crossing_length, in_axes=(0, 0, None))(pos[:-1], pos[1:], ep.regions)
        d = jnp.sum(jnp.where(reached[1:], seg, 0.0))
        step_r = -jnp.linalg.norm(pos[1:] - ep.goal, axis=-1)
        ret = jnp.sum(jnp.where(reached[1:], step_r, 0.0))
        return {"pos": pos, "reached": reached, "X": X, "Y": Y, "U": U, "V": V, "unsafe_length": d, "return": ret}

    t0 = time.time()
    exe = jax.jit(jax.vmap(one)).lower(pp).compile(FAST_COMPILE if fast else None)
    compile_s = time.time() - t0
    t0 = time.time()
    out = {k: np.asarray(v) for k, v in jax.device_get(exe(pp)).items()}
    run_s = time.time() - t0
    rho = float(np.asarray(ep.rho))
    goal, radius = np.asarray(ep.goal, np.float64), float(np.asarray(ep.goal_radius))
    stats: dict[str, list] = {"steps": [], "goal": [], "unsafe_length": [], "risk": [], "return": []}
    for s in range(out["pos"].shape[0]):
        path = out["pos"][s][out["reached"][s]]
        d = float(out["unsafe_length"][s])
        stats["steps"].append(int(path.shape[0] - 1))
        stats["goal"].append(bool(np.linalg.norm(path[-1] - goal) <= radius + 1e-6))
        stats["unsafe_length"].append(d)
        stats["risk"].append(1.0 - (1.0 - rho) ** d)
        stats["return"].append(float(out["return"][s]))
    return out, stats, {"compile_s": compile_s, "run_s": run_s}


@dataclasses.dataclass
class Evaluated:
    """What an experiment's trained runs give, per run id: its ``result.json`` entry, its timing, and what its
    figure draws (``curves``, ``task``; Fig. 2's ``fields``)."""

    runs: dict[str, Any] = dataclasses.field(default_factory=dict)
    timing: dict[str, Any] = dataclasses.field(default_factory=dict)
    curves: dict[str, dict[str, np.ndarray]] = dataclasses.field(default_factory=dict)
    task: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    fields: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    max_steps: int | None = None  # the env's time limit (the episode length's range)


def run_experiment(exp: Experiment, settings: Settings, out: str | Path, *, force: bool = False,
                   progress: bool = True, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Train (or resume) every run of ``exp``, evaluate, write its files; returns its result dict. ``log``
    receives one-line messages (default: none). Its steps: :func:`train_runs`, :func:`evaluate_runs`,
    :func:`draw_figures`, :func:`write_result`."""
    log = log or (lambda s: None)
    exp_dir = Path(out) / exp.path
    settings = resolve(exp, settings)
    rec = experiment_settings(exp, settings)
    prev = _reusable(exp, exp_dir, rec, force, log)
    if prev is not None:
        return prev
    t_start = time.time()
    trained = train_runs(exp, settings, exp_dir, force=force, progress=progress)
    evaluated = evaluate_runs(exp, settings, rec, trained)
    t_plot = time.time()
    writer = distributed.is_writer()  # only process 0 of a multi-process run writes
    if writer:
        draw_figures(exp, exp_dir, evaluated)
    result = _result(exp, settings, rec, evaluated, t_start, t_plot)
    if writer:
        write_result(exp_dir, result)
    return result


def train_runs(exp: Experiment, settings: Settings, exp_dir: Path, *, force: bool = False, progress: bool = True
               ) -> dict[str, dict[str, Any]]:
    """Train (or resume) every run of ``exp`` into ``exp_dir/<run>``: the runner's result per run id (metrics,
    final parameters, its final evaluation, timing). ``settings`` are resolved (:func:`resolve`)."""
    return {r.run_id: run(run_config(exp, r, settings), r.env, r.env_overrides(), seeds=settings.seeds,
                          seed0=settings.seed0, out=exp_dir / r.run_id, chunk=settings.chunk,
                          eval_episodes=settings.eval_episodes, force=force, progress=progress,
                          label=f"{exp.name} {r.run_id}", fast_compile=settings.quick)
            for r in exp.runs}


def evaluate_runs(exp: Experiment, settings: Settings, rec: dict[str, Any], trained: dict[str, dict[str, Any]]
                  ) -> Evaluated:
    """Each trained run's ``result.json`` entry (final values over ``exp.final_window``, task performance, the
    final policies on fresh episodes) and what the figure draws; Fig. 2's paths and fields are evaluated here."""
    ev = Evaluated()
    for r in exp.runs:
        res = trained[r.run_id]
        metrics = {k: np.asarray(v) for k, v in res["metrics"].items()}
        if exp.derive is not None:
            metrics = exp.derive(metrics, r)
        tp, evaluated = (_per_seed(res.get(part, {})) for part in ("task", "eval"))
        entry: dict[str, Any] = {"algo": r.algo, "env": r.env, "env_overrides": rec["runs"][r.run_id]["env_overrides"],
                                 "delta": r.delta, "task": tp,
                                 "final": final_values(metrics, window=exp.final_window, names=exp.final_metrics)}
        if r.label:
            entry["label"] = r.label
        if exp.kind != "fields" and "mean" in res:  # the final policies on fresh episodes (runner's evaluation)
            entry.update(eval=evaluated, mean=_per_seed(res["mean"]))
        t_run = dict(res["timing"])
        if exp.kind == "fields":
            data, path_stats, t_path = path_and_field(res, fast=settings.quick)
            entry["path"] = path_stats
            t_run["eval_s"] += t_path["run_s"]
            t_run["compile_s"] += t_path["compile_s"]
            ev.fields.append(_field_panel(r, res["env_params"], data))
        else:
            ev.curves[r.run_id] = metrics
            if "return" in tp:
                ev.task[r.run_id] = np.asarray(tp["return"])
        ev.runs[r.run_id] = entry
        ev.timing[r.run_id] = t_run
        ev.max_steps = getattr(res["env"], "max_steps", None)
    return ev


def draw_figures(exp: Experiment, exp_dir: Path, ev: Evaluated) -> None:
    """The experiment's figure with its data (``<stem>.png``, ``<stem>.csv``) and ``final.csv``."""
    if exp.kind == "fields":
        plots.vector_fields(exp_dir / f"{exp.stem}.png", exp_dir / f"{exp.stem}.csv", exp.title, ev.fields)
    else:
        plot_curves(exp, exp_dir, ev.curves, ev.task, ev.max_steps)
    _write_final_csv(exp_dir / "final.csv", ev.runs, exp.final_metrics)


def _result(exp: Experiment, settings: Settings, rec: dict[str, Any], ev: Evaluated, t_start: float,
            t_plot: float) -> dict[str, Any]:
    """The ``result.json`` of an experiment: its settings, runs, timing (summed over runs), provenance, files."""
    timing: dict[str, Any] = {"runs": ev.timing}
    tr = ev.timing.values()
    timing.update({k: sum(t[k] for t in tr) for k in ("compile_s", "run_s", "eval_s", "env_steps")})
    timing.update(plot_s=time.time() - t_plot, wall_s=time.time() - t_start,
                  resumed=any(t["resumed_from"] > 0 for t in tr))
    files = ["result.json", "timing.json", "final.csv", f"{exp.stem}.png", f"{exp.stem}.csv"]
    files += [f"{r.run_id}/{name}" for r in exp.runs
              for name in ("metrics.json", "metrics.csv", "params.npz", "config.json")]
    return {"experiment": exp.name, "title": exp.title, "kind": exp.kind, "settings": rec, "chunk": settings.chunk,
            "runs": ev.runs, "timing": timing, "provenance": provenance(), "files": files}


def write_result(exp_dir: Path, result: dict[str, Any]) -> None:
    """``timing.json`` and ``result.json`` (last: its presence says the experiment's files are all written)."""
    atomic_write_text(exp_dir / "timing.json", json.dumps(result["timing"], indent=2))
    atomic_write_text(exp_dir / "result.json", json.dumps(result, indent=1))


def run_styles(exp: Experiment) -> dict[str, tuple[str, str]]:
    """Each run's colour and legend label: the run's own colour if set, else its algorithm's when the run is
    the algorithm's plain run (``run_id == algo``: CPO red, MCPO blue), else the next colour of
    :data:`mcpo_jax.report.plots.PALETTE` (never red or blue)."""
    styles, k = {}, 0
    for r in exp.runs:
        if r.color:
            c = r.color
        elif r.run_id == r.algo:
            c = plots.color(r.algo)
        else:
            c, k = plots.palette(k), k + 1
        styles[r.run_id] = (c, r.label or plots.label(r.algo))
    return styles


def algorithm_rows(exp: Experiment) -> list[tuple[str, tuple[str, ...]]]:
    """The rows of a figure split by algorithm: ``(row title, its run ids)``, in the order of ``exp.runs``."""
    algos = list(dict.fromkeys(r.algo for r in exp.runs))
    return [(f"{plots.label(a)}: the shipped defaults and its ablations", tuple(r.run_id for r in exp.runs
                                                                              if r.algo == a)) for a in algos]


def iteration_steps(run_dir: Path) -> int:
    """A run's env steps per iteration and seed (its envs x steps), from its folder's ``config.json``."""
    cfg = json.loads((run_dir / "config.json").read_text())["config"]
    return int(cfg["num_envs"]) * int(cfg["num_steps"])


def plot_curves(exp: Experiment, exp_dir: Path, curves: dict[str, dict[str, np.ndarray]],
                task: dict[str, np.ndarray], max_steps: int | None) -> None:
    """``<exp>.png`` and ``<exp>.csv`` of a curves experiment from its runs' metrics (``[seeds, iterations]``,
    derived metrics included) and task performances; the episode length is bounded by the time limit. An
    experiment compared with another's defaults (``exp.defaults``) draws that run's first seeds beside its own,
    as ``defaults``, when its folder is there. One split by algorithm (``exp.by_algorithm``) draws a row per
    algorithm against env steps (:func:`mcpo_jax.report.plots.curve_rows`; each run's envs x steps from its
    folder), the palette started again in each row."""
    styles = run_styles(exp)
    if exp.defaults:
        base = EXPERIMENTS[exp.defaults]
        metrics = load_metrics(exp_dir.parents[len(Path(exp.path).parts) - 1] / base.path / base.runs[0].run_id)
        if metrics is not None:
            if base.derive is not None:  # its panels may draw a derived metric (locomotion's progress)
                metrics = base.derive(metrics, base.runs[0])
            curves = {"defaults": {k: np.asarray(v, np.float64)[:exp.seeds] for k, v in metrics.items()}, **curves}
            styles = {"defaults": (plots.color(base.runs[0].algo), "defaults"), **styles}
    delta = exp.runs[0].delta
    bounds = ({"unsafe_prob": (1.0 - delta, f"1 - delta = {1.0 - delta:g}")} if exp.bounds is None
              else {m: (v, label) for m, v, label in exp.bounds})
    ranges = {"episode_length": (0.0, float(max_steps))} if max_steps else None
    png, csv_path = exp_dir / f"{exp.stem}.png", exp_dir / f"{exp.stem}.csv"
    if exp.by_algorithm:
        rows = algorithm_rows(exp)
        styles = {k: v for _, ids in rows for k, v in run_styles(dataclasses.replace(
            exp, runs=tuple(r for r in exp.runs if r.run_id in ids))).items()}
        steps = {r.run_id: iteration_steps(exp_dir / r.run_id) for r in exp.runs}
        plots.curve_rows(png, csv_path, exp.title, rows, curves, exp.panels, steps, bounds=bounds, styles=styles,
                         ranges=ranges)
        return
    plots.learning_curves(png, csv_path, exp.title, curves, exp.panels, bounds=bounds,
                          task=task if exp.task_panel else None, styles=styles, ranges=ranges)


def redraw(exp: Experiment, out: str | Path) -> Path | None:
    """Redraw an experiment's figure from what is on disk, no training: a curves figure from its runs'
    ``metrics.json`` and the task performance in ``result.json``, Fig. 2 from its CSV (the plotted field and
    paths); ``None`` when it has no result."""
    exp_dir = Path(out) / exp.path
    result = load_result(exp_dir)
    if result is None:
        return None
    if exp.kind == "fields":
        return _redraw_fields(exp, exp_dir)
    curves, task = {}, {}
    for r in exp.runs:
        saved = load_metrics(exp_dir / r.run_id)
        if saved is None:
            return None
        metrics = {k: np.asarray(v, np.float64) for k, v in saved.items()}
        curves[r.run_id] = exp.derive(metrics, r) if exp.derive is not None else metrics
        tp = result["runs"].get(r.run_id, {}).get("task", {})
        if "return" in tp:
            task[r.run_id] = np.asarray(tp["return"])
    spec = json.loads((exp_dir / exp.runs[0].run_id / "config.json").read_text())
    env = envs_jax.make(spec["env"], **spec["env_overrides"])[0]
    plot_curves(exp, exp_dir, curves, task, getattr(env, "max_steps", None))
    return exp_dir / f"{exp.stem}.png"


def _redraw_fields(exp: Experiment, exp_dir: Path) -> Path | None:
    """Fig. 2 from ``<exp>.csv`` (its panels in the order of ``exp.runs``) and each run's env layout."""
    path = exp_dir / f"{exp.stem}.csv"
    if not path.exists():
        return None
    with open(path) as f:
        rows = list(csv.DictReader(f))
    panels = []
    for letter, r in zip("abcdefgh", exp.runs, strict=False):
        field = [row for row in rows if row["panel"] == letter and row["kind"] == "field"]
        n = int(round(math.sqrt(len(field))))
        grid = {k: np.asarray([float(row[k.lower() if k in "XY" else k.lower()]) for row in field]).reshape(n, n)
                for k in ("X", "Y", "U", "V")}
        seeds = sorted({int(row["seed"]) for row in rows if row["panel"] == letter and row["kind"] == "trajectory"})
        paths = [np.asarray([[float(row["x"]), float(row["y"])] for row in rows if row["panel"] == letter
                             and row["kind"] == "trajectory" and int(row["seed"]) == s]) for s in seeds]
        length = max(len(q) for q in paths)
        traj = np.zeros((len(paths), length, 2))
        reached = np.zeros((len(paths), length), bool)
        for s, q in enumerate(paths):  # the reached positions are a prefix of each path
            traj[s, : len(q)], reached[s, : len(q)] = q, True
        ep = envs_jax.make(r.env, **r.env_overrides())[1]
        panels.append(_field_panel(r, ep, {**{k: v[None] for k, v in grid.items()}, "pos": traj, "reached": reached}))
    plots.vector_fields(exp_dir / f"{exp.stem}.png", path, exp.title, panels)
    return exp_dir / f"{exp.stem}.png"


def _per_seed(part: dict[str, Any]) -> dict[str, list[float]]:
    """An evaluation part of the runner's result (field -> ``[seeds]``) as lists for ``result.json``."""
    return {k: np.asarray(v, np.float64).tolist() for k, v in part.items()}


def _reusable(exp: Experiment, exp_dir: Path, rec: dict[str, Any], force: bool, log: Callable[[str], None]
              ) -> dict[str, Any] | None:
    """The result on disk when it has these settings and all its files (``reused``); ``None`` to run. Another
    result is refused unless ``force``."""
    prev = load_result(exp_dir)
    if prev is None:
        return None
    if same_settings(prev.get("settings"), rec):
        if all((exp_dir / f).exists() for f in prev.get("files", [])):
            log(f"{exp.name}: already done with these settings ({exp_dir / 'result.json'}), not run again; "
                f"to run it again: --force, or another --out")
            return dict(prev, reused=True)
        return None
    if not force:
        raise ValueError(f"{exp_dir} holds results of other settings or of an older version; "
                         f"use another --out, or --force to replace them")
    return None


def _field_panel(r: Any, ep: Any, data: dict[str, np.ndarray]) -> dict[str, Any]:
    """One panel of Fig. 2: the layout, the mean-action field of seed 0 and every seed's path."""
    return {"title": r.label, "algo": r.algo, "regions": jax.device_get(ep.regions), "goal": np.asarray(ep.goal),
            "goal_radius": float(np.asarray(ep.goal_radius)), "bound": float(np.asarray(ep.bound)), "start": START,
            "X": data["X"][0], "Y": data["Y"][0], "U": data["U"][0], "V": data["V"][0],
            "trajectories": data["pos"], "reached": data["reached"]}


def _write_final_csv(path: Path, runs: dict[str, Any], names: Sequence[str] = FINAL_METRICS) -> None:
    """One row per (run, seed): the final values and the task performance (NaN without a task evaluation)."""
    header = ["run", "algo", "seed", *(f"final_{m}" for m in names), "task_return", "task_goal_prob"]
    rows = []
    for run_id, entry in runs.items():
        for s in range(len(entry["final"]["return"])):
            task = [float(entry["task"][k][s]) if k in entry["task"] else math.nan for k in ("return", "goal_prob")]
            rows.append([run_id, entry["algo"], s, *(float(entry["final"][m][s]) for m in names), *task])
    plots.write_csv(path, header, rows)


def reproduce(names: list[str], settings: Settings, out: str | Path, *, force: bool = False,
              progress: bool = True) -> int:
    """Run the experiments ``names`` in order, rebuilding ``summary.md`` after each; returns 0."""
    out = Path(out)
    log = (lambda s: None) if not progress else (lambda s: print(s, file=sys.stderr, flush=True))
    t0 = time.time()
    writer = distributed.is_writer()
    with lock.hold(out, "results folder") if writer else contextlib.nullcontext():
        _run_all(names, settings, out, force, progress, log)
    if writer:
        path = write_summary(out)
        print(f"{len(names)} experiment(s) in {time.time() - t0:.1f}s; summary: {path}")
    return 0


def _run_all(names: list[str], settings: Settings, out: Path, force: bool, progress: bool,
             log: Callable[[str], None]) -> None:
    for i, name in enumerate(names):
        exp = EXPERIMENTS[name]
        log(f"[{i + 1}/{len(names)}] {exp.title}")
        result = run_experiment(exp, settings, out, force=force, progress=progress, log=log)
        if distributed.is_writer():
            write_reports(out, [name])
        if not result.get("reused"):
            log(f"{name}: done in {result['timing']['wall_s']:.1f}s -> {out / name}")
