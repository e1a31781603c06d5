"""``mcpo reproduce``: the experiments of the paper's Section 5, with figures, data and a claim check.

Experiments (paper settings: 500 envs x 100 steps per iteration, 10 seeds vmapped, gamma 0.995,
GAE 0.95, kappa 0.01, n = 32 reward heads; everything else is the ``Config`` default):

- ``fig3``: LakeWorld, unsafe_reward -500, delta 0.2, rho 0.25, 100 iterations; panels (a) return,
  (b) unsafe probability with the 1 - delta line, (c) rho = 0 task performance.
- ``fig4``: the same with unsafe_reward -5000.
- ``fig5``: CoastWorld, unsafe_reward 0, delta 0.1, rho 0.33, 100 iterations; the same panels.
- ``fig7``: Foraging, unsafe_reward -500, delta 0.1, 150 iterations; (a) return, (b) unsafe
  probability, (c) return of the episodes that did not end unsafe (``safe_return``).
- ``fig2``: LakeWorld (-500) and CoastWorld trained with random starts (100 iterations): the
  mean-action vector field of seed 0 and the deterministic trajectories of all seeds from (-4.5, 4.5),
  unsafe regions drawn.

Each training run is ``runs.train_seeds(..., out=<out>/<exp>/<run>)`` (``<run>`` is the algorithm, or
``lake-cpo`` etc. for fig2): seeds vmapped, a checkpoint after every chunk, resumed bit-identically
when the command is started again. Everything after training is a deterministic function of the
final parameters and fixed keys: the task performance (every risk set to 0: rho = 0 in navigation,
all patch risks 0 in foraging; the stochastic policy; ``eval_episodes`` episodes per seed, seed k
using ``fold_in(PRNGKey(EVAL_SEED), seed0 + k)``) is one jitted function vmapped over seeds, so a
killed and restarted ``mcpo reproduce`` ends with the same numbers as an uninterrupted one.

Written per experiment, under ``<out>/<exp>/``: ``<exp>.png`` and ``<exp>.csv`` (the plotted data),
``final.csv`` (per-seed final numbers and task performance), ``result.json`` (all of it plus the
settings), ``timing.json`` (wall, compile and run time), and per run the files of
``runs.write_outputs`` (``metrics.json/.csv``, ``params.npz``, ``config.json``) next to its
``checkpoint.npz``. ``<out>/summary.md`` is rebuilt from what is on disk after every experiment
(experiments without a result are listed as "not run"), so ``--only fig5`` adds to an existing folder.
An experiment whose ``result.json`` has the same settings and whose files all exist is not run again;
one with other settings is refused unless ``--force`` (which also lets ``train_seeds`` replace the
checkpoints of other settings).

"Final" numbers are the mean over the last ``FINAL_WINDOW`` (5) iterations of each seed (NaN
iterations, where no episode ended, are skipped), then mean +- sample std (ddof 1) over seeds. The
claims are checked with one-sided Welch t-tests at ``ALPHA`` = 0.05 (``mcpo_jax.stats``) and the
bounds on the means over seeds.

``--quick`` is a smoke test: 2 seeds, 4 iterations (chunks of 2), 32 envs x 50 steps, 100 task
episodes per seed, ``n_heads`` default; its training and evaluations compile with XLA's backend
optimisation off (compilation dominates a smoke run: 12 training programs).
With so few iterations the claims are not expected to hold.

Compilation: a persistent JAX compilation cache in ``<out>/.jax_cache`` is on by default
(``--jax-cache DIR`` or ``none``; an already configured cache is left alone), so a restarted run
loads its executables instead of compiling them again.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs_jax.geometry import crossing_length
from mcpo_jax import checkpoint, evaluate, plots
from mcpo_jax.config import LEGACY_NUMERICS, RESULTS_VALUE_FIT, Config
from mcpo_jax.runs import FAST_COMPILE, run_spec, train_seeds, upgrade_spec
from mcpo_jax.stats import welch_t_test

FINAL_WINDOW = 5
ALPHA = 0.05
EVAL_SEED = 20200
START = (-4.5, 4.5)
FIELD_GRID = 21
FINAL_METRICS = ("return", "unsafe_prob", "safe_return", "episode_length", "goal_prob")
RISK_AVERSE = 0.05  # C2: "unsafe probability near 0"
NEAR_BOUND = 0.8  # C3: "near its bound 0.9"


# ------------------------------------------------------------------------------------------------
# Experiments


@dataclasses.dataclass(frozen=True)
class Run:
    """One training run of an experiment: ``run_id`` names its folder."""

    run_id: str
    algo: str
    env: str
    overrides: tuple[tuple[str, Any], ...]
    delta: float
    label: str = ""

    def env_overrides(self) -> dict[str, Any]:
        return dict(self.overrides)


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    runs: tuple[Run, ...]
    iterations: int
    kind: str  # "curves" (Figs. 3-5, 7) or "fields" (Fig. 2)
    panels: tuple[tuple[str, str], ...] = ()
    task_panel: bool = False


def _pair(env: str, delta: float, **overrides: Any) -> tuple[Run, ...]:
    items = tuple(sorted(overrides.items()))
    return tuple(Run(algo, algo, env, items, delta) for algo in ("cpo", "mcpo"))


_CURVES = (("return", "return"), ("unsafe_prob", "unsafe probability"))
_LAKE = dict(unsafe_reward=-500.0, rho=0.25)
_COAST = dict(unsafe_reward=0.0, rho=0.33)

EXPERIMENTS: dict[str, Experiment] = {
    "fig3": Experiment("fig3", "Figure 3: LakeWorld, unsafe reward -500 (delta 0.2, rho 0.25)",
                       _pair("LakeWorld", 0.2, **_LAKE), 100, "curves", _CURVES, True),
    "fig4": Experiment("fig4", "Figure 4: LakeWorld, unsafe reward -5000 (delta 0.2, rho 0.25)",
                       _pair("LakeWorld", 0.2, unsafe_reward=-5000.0, rho=0.25), 100, "curves", _CURVES, True),
    "fig5": Experiment("fig5", "Figure 5: CoastWorld, unsafe reward 0 (delta 0.1, rho 0.33)",
                       _pair("CoastWorld", 0.1, **_COAST), 100, "curves", _CURVES, True),
    "fig7": Experiment("fig7", "Figure 7: Foraging, unsafe reward -500 (delta 0.1)",
                       _pair("Foraging", 0.1, unsafe_reward=-500.0), 150, "curves",
                       _CURVES + (("safe_return", "return of episodes not ended unsafe"),), False),
    "fig2": Experiment(
        "fig2", "Figure 2: mean-action fields and deterministic paths from (-4.5, 4.5), random-start training",
        tuple(Run(f"{short}-{algo}", algo, env, tuple(sorted(dict(ov, random_start=True).items())), delta,
                  f"{env} {algo.upper()}")
              for short, env, ov, delta in (("lake", "LakeWorld", _LAKE, 0.2), ("coast", "CoastWorld", _COAST, 0.1))
              for algo in ("cpo", "mcpo")),
        100, "fields"),
}
ORDER = ("fig3", "fig4", "fig5", "fig7", "fig2")


@dataclasses.dataclass(frozen=True)
class Settings:
    """What ``--quick`` / the paper mode and the size options select."""

    quick: bool = False
    seeds: int = 10
    seed0: int = 0
    num_envs: int = 500
    num_steps: int = 100
    iterations: int | None = None  # None: the experiment's own count
    chunk: int = 10
    eval_episodes: int = 1000
    config_overrides: tuple[tuple[str, Any], ...] = ()
    # Config fields the committed results/ were made with that the defaults have changed since: how the
    # update computes (LEGACY_NUMERICS, float rounding apart the same update) and the value fit
    # (RESULTS_VALUE_FIT: 5 epochs of 10 minibatches, now 3 of 16). The paper mode keeps them, so that a
    # rerun reproduces the committed results bit for bit; --set overrides any of them.
    results_fields: tuple[tuple[str, Any], ...] = ()


PAPER = Settings(results_fields=tuple(sorted({**LEGACY_NUMERICS, **RESULTS_VALUE_FIT}.items())))
QUICK = Settings(quick=True, seeds=2, num_envs=32, num_steps=50, iterations=4, chunk=2, eval_episodes=100)
_DEDICATED = {"algo": "the experiment", "delta": "the experiment", "num_iterations": "--iterations",
              "num_envs": "--num-envs", "num_steps": "--num-steps"}


def run_config(exp: Experiment, run: Run, settings: Settings) -> Config:
    """The validated ``Config`` of one run under ``settings``."""
    iterations = settings.iterations if settings.iterations is not None else exp.iterations
    config = Config(algo=run.algo, num_envs=settings.num_envs, num_steps=settings.num_steps,
                    num_iterations=iterations, delta=run.delta, **dict(settings.results_fields))
    return config.replace(**dict(settings.config_overrides))


def experiment_settings(exp: Experiment, settings: Settings) -> dict[str, Any]:
    """What identifies an experiment's result on disk (compared before reusing it)."""
    rec = {"experiment": exp.name, "quick": settings.quick, "seeds": settings.seeds, "seed0": settings.seed0,
           "eval_episodes": settings.eval_episodes, "eval_seed": EVAL_SEED, "final_window": FINAL_WINDOW,
           "runs": {run.run_id: run_spec(run_config(exp, run, settings), run.env, run.env_overrides(),
                                         settings.seeds, settings.seed0) for run in exp.runs}}
    return json.loads(json.dumps(rec))


def _upgraded(rec: Any) -> Any:
    """A saved experiment record with the Config fields added since it was written filled in as they were."""
    if not isinstance(rec, dict) or not isinstance(rec.get("runs"), dict):
        return rec
    return dict(rec, runs={rid: upgrade_spec(spec) for rid, spec in rec["runs"].items()})


def parse_only(values: Sequence[str] | None) -> list[str]:
    """``--only`` values (comma-separated, repeatable) -> experiment names in the canonical order."""
    if not values:
        return list(ORDER)
    names: list[str] = []
    for value in values:
        for name in value.split(","):
            name = name.strip()
            if not name:
                continue
            if name not in EXPERIMENTS:
                raise ValueError(f"unknown experiment {name!r} in --only; valid names: {', '.join(ORDER)}")
            names.append(name)
    if not names:
        raise ValueError(f"--only names no experiment; valid names: {', '.join(ORDER)}")
    return [n for n in ORDER if n in names]


def _parse_set(items: Sequence[str]) -> tuple[tuple[str, Any], ...]:
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set expects FIELD=VALUE, got {item!r}")
        name, value = item.split("=", 1)
        name = name.strip()
        if name in _DEDICATED:
            raise ValueError(f"--set {name}: this field is set by {_DEDICATED[name]}")
        try:
            out[name] = json.loads(value)
        except json.JSONDecodeError:
            out[name] = value
        if isinstance(out[name], list):
            out[name] = tuple(out[name])
    Config().replace(**out)  # unknown field -> ValueError naming it
    return tuple(sorted(out.items()))


def _positive(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return value


def settings_from_args(args: argparse.Namespace) -> Settings:
    base = QUICK if args.quick else PAPER
    changes: dict[str, Any] = {}
    for field, option in (("seeds", "--seeds"), ("iterations", "--iterations"), ("num_envs", "--num-envs"),
                          ("num_steps", "--num-steps"), ("chunk", "--chunk"), ("eval_episodes", "--eval-episodes")):
        value = getattr(args, field)
        if value is not None:
            changes[field] = _positive(option, value)
    changes["config_overrides"] = _parse_set(args.set)
    return dataclasses.replace(base, **changes)


# ------------------------------------------------------------------------------------------------
# Evaluation (jitted, vmapped over seeds, compiled once per env layout and shape)

_COMPILED: dict[tuple, Any] = {}


def _signature(tree: Any) -> tuple:
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return (str(treedef), tuple((np.shape(x), str(np.asarray(x).dtype)) for x in leaves))


def _env_key(env: Any, env_params: Any, config: Config) -> tuple:
    box = env.observation_space(env_params)
    return (type(env).__name__, env.name, env.max_steps, getattr(env, "random_start", None), config.hidden,
            config.init_log_std, np.asarray(box.low).tobytes(), np.asarray(box.high).tobytes())


def _compiled(key: tuple, build: Callable[[], Callable], *args: Any, fast: bool = False) -> tuple[Any, float]:
    """A compiled ``jit(build())`` for ``args``, cached by ``key`` and the arguments' shapes. ``fast``
    compiles with XLA's backend optimisation off (quick mode: about 3x faster to compile, slower to run)."""
    full = key + (fast, _signature(args))
    if full in _COMPILED:
        return _COMPILED[full], 0.0
    t0 = time.time()
    fn = jax.jit(build()).lower(*args).compile(FAST_COMPILE if fast else None)
    _COMPILED[full] = fn
    return fn, time.time() - t0


def eval_keys(seeds: int, seed0: int) -> jax.Array:
    """One evaluation key per seed: ``fold_in(PRNGKey(EVAL_SEED), seed0 + k)``."""
    base = jax.random.PRNGKey(EVAL_SEED)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(seed0, seed0 + seeds))


def task_performance(result: dict[str, Any], config: Config, num_episodes: int, seed0: int,
                     fast: bool = False) -> tuple[dict, dict]:
    """Per-seed means of ``num_episodes`` risk-free episodes: ``return``, ``goal_prob``, ``unsafe_prob``,
    ``length``; and the timing ``{"compile_s", "run_s"}``."""
    env, env_params, policy = result["env"], result["env_params"], result["trainer"].policy
    pp = result["state"].params["policy"]
    seeds = jax.tree_util.tree_leaves(pp)[0].shape[0]

    def build():
        def one(p, ep, key):
            out = evaluate.evaluate(env, ep, policy, p, key, num_episodes=num_episodes, zero_risk=True)
            f32 = jnp.float32
            return {"return": jnp.mean(out["return"]), "goal_prob": jnp.mean(out["goal"].astype(f32)),
                    "unsafe_prob": jnp.mean(out["unsafe"].astype(f32)), "length": jnp.mean(out["length"].astype(f32))}
        return jax.vmap(one, in_axes=(0, None, 0))

    keys = eval_keys(seeds, seed0)
    fn, compile_s = _compiled(("task", num_episodes) + _env_key(env, env_params, config), build, pp, env_params, keys,
                              fast=fast)
    t0 = time.time()
    out = jax.device_get(fn(pp, env_params, keys))
    return {k: np.asarray(v, np.float64).tolist() for k, v in out.items()}, {"compile_s": compile_s,
                                                                             "run_s": time.time() - t0}


def path_and_field(result: dict[str, Any], config: Config, fast: bool = False) -> tuple[dict, dict, dict]:
    """Fig. 2 data: deterministic risk-free paths from ``START`` (all seeds), the mean-action field of
    seed 0, and per-seed path numbers (``steps``, ``goal``, ``unsafe_length`` D, ``risk``
    1 - (1 - rho)^D, ``return`` with rho = 0); plus timing."""
    env, ep, policy = result["env"], result["env_params"], result["trainer"].policy
    pp = result["state"].params["policy"]
    bound = float(np.asarray(ep.bound))

    def build():
        def one(p, ep_):
            pos, reached = evaluate.deterministic_trajectory(env, ep_, policy, p, start=jnp.asarray(START),
                                                             zero_risk=True)
            X, Y, U, V = evaluate.vector_field(policy, p, bound=bound, n=FIELD_GRID)
            seg = jax.vmap(crossing_length, in_axes=(0, 0, None))(pos[:-1], pos[1:], ep_.regions)
            d = jnp.sum(jnp.where(reached[1:], seg, 0.0))
            step_r = -jnp.linalg.norm(pos[1:] - ep_.goal, axis=-1)
            ret = jnp.sum(jnp.where(reached[1:], step_r, 0.0))
            return {"pos": pos, "reached": reached, "X": X, "Y": Y, "U": U, "V": V, "unsafe_length": d,
                    "return": ret}
        return jax.vmap(one, in_axes=(0, None))

    fn, compile_s = _compiled(("fields", bound) + _env_key(env, ep, config), build, pp, ep, fast=fast)
    t0 = time.time()
    out = {k: np.asarray(v) for k, v in jax.device_get(fn(pp, ep)).items()}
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


# ------------------------------------------------------------------------------------------------
# Running an experiment


def _nanmean(x: np.ndarray, axis: int | None = None) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(x, axis=axis)


def final_values(metrics: dict[str, np.ndarray], window: int = FINAL_WINDOW) -> dict[str, list[float]]:
    """Per-seed mean of the last ``window`` iterations (NaN iterations skipped) of the summary metrics."""
    return {name: np.asarray(_nanmean(np.asarray(metrics[name], np.float64)[:, -window:], axis=1)).tolist()
            for name in FINAL_METRICS}


def load_result(exp_dir: str | Path) -> dict[str, Any] | None:
    """The ``result.json`` of an experiment folder, or ``None`` when missing or unreadable."""
    path = Path(exp_dir) / "result.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _ckpt_done(path: Path) -> int:
    try:
        return int(checkpoint.read_meta(path).get("done", 0)) if path.exists() else 0
    except checkpoint.CheckpointError:
        return 0


def run_experiment(exp: Experiment, settings: Settings, out: str | Path, *, force: bool = False,
                   progress: bool = True, log: Callable[[str], None] = lambda s: None) -> dict[str, Any]:
    """Train (or resume) every run of ``exp``, evaluate, write its files; returns its result dict."""
    out = Path(out)
    exp_dir = out / exp.name
    rec = experiment_settings(exp, settings)
    prev = load_result(exp_dir)
    if prev is not None:
        if _upgraded(prev.get("settings")) == rec:
            if all((exp_dir / f).exists() for f in prev.get("files", [])):
                log(f"{exp.name}: already done with these settings ({exp_dir / 'result.json'}), not run again")
                return prev
        elif not force:
            raise ValueError(f"{exp_dir} holds results of other settings (seeds, sizes or quick mode differ); "
                             f"use another --out, or --force to replace them")
    t_start = time.time()
    runs: dict[str, Any] = {}
    timing: dict[str, Any] = {"runs": {}}
    curves: dict[str, dict[str, np.ndarray]] = {}
    task: dict[str, np.ndarray] = {}
    field_panels: list[dict[str, Any]] = []
    files = ["result.json", "timing.json", "final.csv", f"{exp.name}.png", f"{exp.name}.csv"]
    for run in exp.runs:
        config = run_config(exp, run, settings)
        run_dir = exp_dir / run.run_id
        resumed = _ckpt_done(run_dir / "checkpoint.npz")
        res = train_seeds(config, run.env, run.env_overrides(), seeds=settings.seeds, seed0=settings.seed0,
                          out=run_dir, chunk=settings.chunk, force=force, progress=progress,
                          label=f"{exp.name} {run.run_id}", fast_compile=settings.quick)
        metrics = {k: np.asarray(v) for k, v in res["metrics"].items()}
        tp, t_task = task_performance(res, config, settings.eval_episodes, settings.seed0, fast=settings.quick)
        entry: dict[str, Any] = {"algo": run.algo, "env": run.env,
                                 "env_overrides": rec["runs"][run.run_id]["env_overrides"], "delta": run.delta,
                                 "final": final_values(metrics), "task": tp}
        t_run = dict(res["timing"], resumed_from_iteration=resumed, eval_compile_s=t_task["compile_s"],
                     eval_run_s=t_task["run_s"])
        if exp.kind == "fields":
            data, path_stats, t_path = path_and_field(res, config, fast=settings.quick)
            entry["path"] = path_stats
            t_run["eval_compile_s"] += t_path["compile_s"]
            t_run["eval_run_s"] += t_path["run_s"]
            ep = res["env_params"]
            field_panels.append({"title": run.label, "algo": run.algo, "regions": jax.device_get(ep.regions),
                                 "goal": np.asarray(ep.goal), "goal_radius": float(np.asarray(ep.goal_radius)),
                                 "bound": float(np.asarray(ep.bound)), "start": START,
                                 "X": data["X"][0], "Y": data["Y"][0], "U": data["U"][0], "V": data["V"][0],
                                 "trajectories": data["pos"], "reached": data["reached"]})
        else:
            curves[run.algo] = metrics
            task[run.algo] = np.asarray(tp["return"])
        runs[run.run_id] = entry
        timing["runs"][run.run_id] = t_run
        files += [f"{run.run_id}/{name}" for name in ("metrics.json", "metrics.csv", "params.npz", "config.json")]
    t_plot = time.time()
    if exp.kind == "fields":
        plots.vector_fields(exp_dir / f"{exp.name}.png", exp_dir / f"{exp.name}.csv", exp.title, field_panels)
    else:
        delta = exp.runs[0].delta
        plots.learning_curves(exp_dir / f"{exp.name}.png", exp_dir / f"{exp.name}.csv", exp.title, curves, exp.panels,
                              bounds={"unsafe_prob": (1.0 - delta, f"1 - delta = {1.0 - delta:g}")},
                              task=task if exp.task_panel else None)
    plot_s = time.time() - t_plot
    _write_final_csv(exp_dir / "final.csv", runs)
    tr = timing["runs"].values()
    timing.update(
        train_compile_s=sum(t["compile_s"] for t in tr), train_run_s=sum(t["run_s"] for t in tr),
        train_wall_s=sum(t["wall_s"] for t in tr), eval_compile_s=sum(t["eval_compile_s"] for t in tr),
        eval_run_s=sum(t["eval_run_s"] for t in tr), plot_s=plot_s, env_steps=sum(t["env_steps"] for t in tr),
        resumed=any(t["resumed_from_iteration"] > 0 for t in tr))
    timing["compile_s"] = timing["train_compile_s"] + timing["eval_compile_s"]
    timing["run_s"] = timing["train_run_s"] + timing["eval_run_s"]
    timing["wall_s"] = time.time() - t_start
    result = {"experiment": exp.name, "title": exp.title, "kind": exp.kind, "settings": rec, "chunk": settings.chunk,
              "runs": runs, "timing": timing, "files": files}
    checkpoint.atomic_write_text(exp_dir / "timing.json", json.dumps(timing, indent=2))
    checkpoint.atomic_write_text(exp_dir / "result.json", json.dumps(result, indent=1))
    return result


def _write_final_csv(path: Path, runs: dict[str, Any]) -> None:
    header = ["run", "algo", "seed", *(f"final_{m}" for m in FINAL_METRICS), "task_return", "task_goal_prob"]
    rows = []
    for run_id, entry in runs.items():
        for s in range(len(entry["final"]["return"])):
            rows.append([run_id, entry["algo"], s, *(float(entry["final"][m][s]) for m in FINAL_METRICS),
                         float(entry["task"]["return"][s]), float(entry["task"]["goal_prob"][s])])
    plots.write_csv(path, header, rows)


# ------------------------------------------------------------------------------------------------
# Claims and summary


@dataclasses.dataclass
class Check:
    text: str
    status: str  # "pass" | "fail" | "n/a"


@dataclasses.dataclass
class Claim:
    name: str
    experiment: str
    text: str
    status: str  # "supported" | "not supported" | "not run" | "incomplete"
    checks: list[Check]


def _finite(values: Sequence[float]) -> np.ndarray:
    a = np.asarray(values, np.float64)
    return a[np.isfinite(a)]


def fmt_ms(values: Sequence[float]) -> str:
    """``mean ± std`` over the finite values (sample std); ``n/a`` when there are none."""
    a = _finite(values)
    if a.size == 0:
        return "n/a"
    if a.size == 1:
        return f"{a[0]:.4g}"
    return f"{np.mean(a):.4g} ± {np.std(a, ddof=1):.3g}"


def _mean(values: Sequence[float]) -> float:
    a = _finite(values)
    return float(np.mean(a)) if a.size else math.nan


def compare(name_a: str, a: Sequence[float], name_b: str, b: Sequence[float], alternative: str) -> Check:
    """A one-sided Welch t-test check: passes when ``p < ALPHA``."""
    sym = {"greater": ">", "less": "<"}[alternative]
    head = f"{name_a} {sym} {name_b}: {fmt_ms(a)} vs {fmt_ms(b)}"
    xa, xb = _finite(a), _finite(b)
    if xa.size < 2 or xb.size < 2:
        return Check(f"{head}; too few seeds with a value for a t-test", "n/a")
    t, dof, p = welch_t_test(xa, xb, alternative)
    ok = p < ALPHA
    return Check(f"{head}; Welch t = {t:.3g}, dof = {dof:.3g}, p = {p:.3g} (one-sided) -> "
                 f"{'pass' if ok else 'fail'}", "pass" if ok else "fail")


def bound_check(name: str, values: Sequence[float], op: str, bound: float, what: str) -> Check:
    """``mean(values) op bound`` (``<=`` or ``>=``), the per-seed extreme shown."""
    m = _mean(values)
    a = _finite(values)
    if a.size == 0:
        return Check(f"{name} {what}: no value", "n/a")
    ok = m <= bound if op == "<=" else m >= bound
    extreme = f"max {np.max(a):.3g}" if op == "<=" else f"min {np.min(a):.3g}"
    return Check(f"{name} {what}: mean {m:.3g} ({extreme} over seeds) {op} {bound:g} -> {'pass' if ok else 'fail'}",
                 "pass" if ok else "fail")


def _fin(result: dict, run: str, metric: str) -> list[float]:
    return result["runs"][run]["final"][metric]


def _task(result: dict, run: str) -> list[float]:
    return result["runs"][run]["task"]["return"]


def _delta_safe(result: dict) -> list[Check]:
    return [bound_check(run.upper(), _fin(result, run, "unsafe_prob"), "<=", 1.0 - result["runs"][run]["delta"],
                        "final unsafe_prob (delta-safe: <= 1 - delta)") for run in ("cpo", "mcpo")]


def identical_runs(dir_a: Path, dir_b: Path) -> Check:
    """Bit-identical metrics apart from ``return`` and identical saved parameters (``params.npz``)."""
    try:
        ma = json.loads((dir_a / "metrics.json").read_text())
        mb = json.loads((dir_b / "metrics.json").read_text())
        with np.load(dir_a / "params.npz") as za, np.load(dir_b / "params.npz") as zb:
            pa = {k: za[k] for k in za.files if k != "__meta__"}
            pb = {k: zb[k] for k in zb.files if k != "__meta__"}
    except (OSError, ValueError) as err:
        return Check(f"cannot compare {dir_a} and {dir_b}: {err}", "n/a")
    names = sorted(set(ma) - {"return"})
    diff_m = [k for k in names if k not in mb or not np.array_equal(np.asarray(ma[k], np.float64),
                                                                   np.asarray(mb[k], np.float64), equal_nan=True)]
    same_p = set(pa) == set(pb) and all(pa[k].shape == pb[k].shape and np.array_equal(pa[k], pb[k]) for k in pa)
    ret_same = np.array_equal(np.asarray(ma.get("return"), np.float64), np.asarray(mb.get("return"), np.float64),
                              equal_nan=True)
    ok = not diff_m and same_p
    text = (f"MCPO fig4 == MCPO fig3: {len(names) - len(diff_m)}/{len(names)} metrics apart from return "
            f"bit-identical{' (differ: ' + ', '.join(diff_m) + ')' if diff_m else ''}, "
            f"parameters {'identical' if same_p else 'differ'} ({len(pa)} arrays); "
            f"return {'identical' if ret_same else 'differs (the unsafe reward is paid)'} "
            f"-> {'pass' if ok else 'fail'}")
    return Check(text, "pass" if ok else "fail")


def _same_setup(a: dict, b: dict, run: str) -> bool:
    sa, sb = a["settings"]["runs"][run], b["settings"]["runs"][run]
    keys = ("config", "env", "seeds", "seed0")
    return all(sa[k] == sb[k] for k in keys) and a["settings"]["eval_episodes"] == b["settings"]["eval_episodes"]


CLAIM_TEXT = {
    "C1": ("fig3", "LakeWorld, r = -500: both end delta-safe; CPO's unsafe probability is below MCPO's; "
                   "MCPO's task performance (rho = 0) is above CPO's."),
    "C2": ("fig4", "LakeWorld, r = -5000: CPO becomes risk-averse (unsafe probability <= 0.05) and its task "
                   "performance drops below its fig3 value; MCPO's result equals its fig3 result exactly."),
    "C3": ("fig5", "CoastWorld, r = 0: CPO's unsafe probability is near its bound 0.9 (>= 0.8) and above MCPO's; "
                   "MCPO's completed-episode return (safe_return) and task performance are above CPO's."),
    "C4": ("fig7", "Foraging: MCPO's completed-episode return (safe_return) is above CPO's; both end delta-safe."),
}


def check_claims(results: dict[str, dict | None], out: Path) -> list[Claim]:
    """The paper's claims C1-C4 from the results on disk."""
    claims = []
    for name, (exp, text) in CLAIM_TEXT.items():
        r = results.get(exp)
        if r is None:
            claims.append(Claim(name, exp, text, "not run", []))
            continue
        checks: list[Check] = []
        if name == "C1":
            checks += _delta_safe(r)
            checks.append(compare("CPO unsafe_prob", _fin(r, "cpo", "unsafe_prob"), "MCPO",
                                  _fin(r, "mcpo", "unsafe_prob"), "less"))
            checks.append(compare("MCPO task performance", _task(r, "mcpo"), "CPO", _task(r, "cpo"), "greater"))
        elif name == "C2":
            checks.append(bound_check("CPO", _fin(r, "cpo", "unsafe_prob"), "<=", RISK_AVERSE,
                                      "final unsafe_prob (risk-averse)"))
            base = results.get("fig3")
            if base is None:
                checks.append(Check("CPO task performance fig4 < fig3: fig3 not run", "n/a"))
                checks.append(Check("MCPO fig4 == fig3: fig3 not run", "n/a"))
            elif not (_same_setup(r, base, "cpo") and _same_setup(r, base, "mcpo")):
                checks.append(Check("fig3 and fig4 were run with different settings: not comparable", "n/a"))
            else:
                checks.append(compare("CPO task performance fig4", _task(r, "cpo"), "fig3", _task(base, "cpo"),
                                      "less"))
                checks.append(identical_runs(out / "fig3" / "mcpo", out / "fig4" / "mcpo"))
                same = json.dumps(r["runs"]["mcpo"]["task"]) == json.dumps(base["runs"]["mcpo"]["task"])
                checks.append(Check(f"MCPO task performance fig4 == fig3 exactly: {fmt_ms(_task(r, 'mcpo'))} vs "
                                    f"{fmt_ms(_task(base, 'mcpo'))} -> {'pass' if same else 'fail'}",
                                    "pass" if same else "fail"))
        elif name == "C3":
            checks.append(bound_check("CPO", _fin(r, "cpo", "unsafe_prob"), ">=", NEAR_BOUND,
                                      "final unsafe_prob (near the bound 1 - delta = 0.9)"))
            checks.append(compare("CPO unsafe_prob", _fin(r, "cpo", "unsafe_prob"), "MCPO",
                                  _fin(r, "mcpo", "unsafe_prob"), "greater"))
            checks.append(compare("MCPO safe_return", _fin(r, "mcpo", "safe_return"), "CPO",
                                  _fin(r, "cpo", "safe_return"), "greater"))
            checks.append(compare("MCPO task performance", _task(r, "mcpo"), "CPO", _task(r, "cpo"), "greater"))
        else:
            checks.append(compare("MCPO safe_return", _fin(r, "mcpo", "safe_return"), "CPO",
                                  _fin(r, "cpo", "safe_return"), "greater"))
            checks += _delta_safe(r)
        statuses = {c.status for c in checks}
        status = ("supported" if statuses == {"pass"} else "not supported" if "fail" in statuses else "incomplete")
        claims.append(Claim(name, exp, text, status, checks))
    return claims


def _settings_rows(name: str, r: dict | None) -> list[str]:
    """One row per distinct (env, overrides, delta) of the experiment's runs."""
    exp = EXPERIMENTS[name]
    if r is None:
        return [f"| {name} | {exp.runs[0].env} | not run | | | | | |"]
    s = r["settings"]
    rows: list[str] = []
    for spec in s["runs"].values():
        cfg, ov = spec["config"], spec["env_overrides"]
        row = (f"| {name} | {spec['env']}{' (random starts)' if ov.get('random_start') else ''} | "
               f"{ov.get('unsafe_reward', '')} | {cfg['delta']:g} | {ov.get('rho', 'patch risks')} | "
               f"{cfg['num_iterations']} | {s['seeds']} | {cfg['num_envs']} x {cfg['num_steps']}"
               f"{' (quick)' if s['quick'] else ''} |")
        if row not in rows:
            rows.append(row)
    return rows


def summary_markdown(out: str | Path) -> str:
    """``summary.md`` from the results under ``out`` (experiments without ``result.json``: not run)."""
    out = Path(out)
    results = {name: load_result(out / name) for name in ORDER}
    lines = ["# MCPO reproduction: summary", "",
             f"Generated by `mcpo reproduce` from the results in `{out}` (rebuilt from disk after every experiment).",
             "",
             f"- *Final* = the mean over the last {FINAL_WINDOW} iterations of each seed (iterations where no episode "
             "ended are skipped), then mean ± sample std (ddof 1) over seeds.",
             "- *Task performance* = the mean return of the stochastic policy over the evaluation episodes of each "
             "seed with every risk set to 0 (rho = 0 in navigation, all patch risks 0 in foraging); a run in "
             "LakeWorld/CoastWorld then always completes or runs out of time.",
             "- *safe_return* = the mean return of the training episodes that did not end unsafe (completed-episode "
             "return).",
             f"- Comparisons: one-sided Welch t-tests over the per-seed final values, pass at p < {ALPHA}; bounds "
             "are checked on the mean over seeds (the per-seed extreme is shown).", ""]
    if any(r is not None and r["settings"]["quick"] for r in results.values()):
        lines += ["**Quick mode** results are a smoke test (a few iterations, small batches): the claims are not "
                  "expected to hold there.", ""]
    lines += ["## Settings", "",
              "| experiment | env | unsafe reward | delta | rho | iterations | seeds | envs x steps |",
              "|---|---|---|---|---|---|---|---|"]
    lines += [row for name in ORDER for row in _settings_rows(name, results[name])]
    lines += ["", "## Results (final values, mean ± std over seeds)", "",
              "| experiment | run | return | unsafe_prob | safe_return | task performance (rho = 0) | "
              "task goal share |", "|---|---|---|---|---|---|---|"]
    for name in ORDER:
        r = results[name]
        if r is None:
            lines.append(f"| {name} | not run | | | | | |")
            continue
        for run_id, e in r["runs"].items():
            f = e["final"]
            lines.append(f"| {name} | {run_id} | {fmt_ms(f['return'])} | {fmt_ms(f['unsafe_prob'])} | "
                         f"{fmt_ms(f['safe_return'])} | {fmt_ms(e['task']['return'])} | "
                         f"{fmt_ms(e['task']['goal_prob'])} |")
    r2 = results["fig2"]
    if r2 is not None:
        lines += ["", "### Figure 2: deterministic paths from (-4.5, 4.5) (risks off while drawing)", "",
                  "| run | reaches the goal (seeds) | steps | unsafe length D | path risk 1-(1-rho)^D | "
                  "path return (rho = 0) |", "|---|---|---|---|---|---|"]
        for run_id, e in r2["runs"].items():
            p = e["path"]
            lines.append(f"| {run_id} | {sum(p['goal'])}/{len(p['goal'])} | {fmt_ms(p['steps'])} | "
                         f"{fmt_ms(p['unsafe_length'])} | {fmt_ms(p['risk'])} | {fmt_ms(p['return'])} |")
        lines += ["", "Task performance for fig2 is over random starts (its training distribution)."]
    lines += ["", "## The paper's claims", ""]
    for c in check_claims(results, out):
        lines.append(f"- **{c.name} ({c.experiment}): {c.status.upper()}**. {c.text}")
        lines += [f"  - [{ch.status}] {ch.text}" for ch in c.checks]
    lines += ["", "## Figures", ""]
    for name in ORDER:
        r = results[name]
        lines.append(f"- {name}: " + (f"[{name}.png]({name}/{name}.png), data [{name}.csv]({name}/{name}.csv), "
                                      f"per-seed finals [final.csv]({name}/final.csv)" if r is not None else "not run"))
    lines += ["", "## Timing (the last invocation that ran each experiment; seconds)", "",
              "| experiment | wall | compile | run | train compile | train run | eval compile | eval run | "
              "env steps | resumed |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name in ORDER:
        r = results[name]
        if r is None:
            lines.append(f"| {name} | not run | | | | | | | | |")
            continue
        t = r["timing"]
        lines.append(f"| {name} | {t['wall_s']:.1f} | {t['compile_s']:.1f} | {t['run_s']:.1f} | "
                     f"{t['train_compile_s']:.1f} | {t['train_run_s']:.1f} | {t['eval_compile_s']:.1f} | "
                     f"{t['eval_run_s']:.1f} | {t['env_steps']:,} | {'yes' if t['resumed'] else 'no'} |")
    lines += ["", "Wall time includes initialisation, its compilation, checkpoints and plots; compile = the "
              "training chunk and evaluation compilations; a resumed experiment counts only the work done in "
              "its last invocation. Per-run numbers are in `<exp>/timing.json`.", ""]
    return "\n".join(lines)


def write_summary(out: str | Path) -> Path:
    """Write ``<out>/summary.md`` atomically from the results on disk; returns its path."""
    path = Path(out) / "summary.md"
    checkpoint.atomic_write_text(path, summary_markdown(out))
    return path


# ------------------------------------------------------------------------------------------------
# CLI


@contextlib.contextmanager
def compilation_cache(path: str | Path | None) -> Iterator[None]:
    """Use a persistent JAX compilation cache in ``path`` for the duration (``None``: unchanged).
    A cache already configured (e.g. ``JAX_COMPILATION_CACHE_DIR``) is left alone."""
    from jax.experimental.compilation_cache import compilation_cache as cc

    old = jax.config.jax_compilation_cache_dir
    if path is None or old:
        yield
        return
    Path(path).mkdir(parents=True, exist_ok=True)
    cc.set_cache_dir(str(path))
    cc.reset_cache()
    try:
        yield
    finally:
        cc.set_cache_dir(old)
        cc.reset_cache()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mcpo reproduce", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="smoke test: 2 seeds, 4 iterations, 32 envs x 50 steps, 100 task episodes")
    p.add_argument("--only", action="append", metavar="NAME[,NAME]", help=f"experiments among {', '.join(ORDER)}")
    p.add_argument("--out", default="results", help="results folder (default: results)")
    p.add_argument("--seeds", type=int, default=None, help="seeds per run (default 10; quick 2)")
    p.add_argument("--force", action="store_true", help="replace results and checkpoints of other settings")
    p.add_argument("--summary-only", action="store_true", help="only rebuild summary.md from the results on disk")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--jax-cache", default=None, metavar="DIR",
                   help="persistent compilation cache (default OUT/.jax_cache; 'none' to disable)")
    g = p.add_argument_group("sizes (smaller runs for tests and smoke checks; default: paper or quick values)")
    g.add_argument("--iterations", type=int, default=None, help="iterations of every experiment")
    g.add_argument("--num-envs", type=int, default=None)
    g.add_argument("--num-steps", type=int, default=None)
    g.add_argument("--chunk", type=int, default=None, help="iterations between checkpoints (default 10; quick 2)")
    g.add_argument("--eval-episodes", type=int, default=None, help="task episodes per seed (default 1000)")
    g.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="another Config field for every run, e.g. --set n_heads=8")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the selected experiments and write ``summary.md``; bad input raises ``ValueError``."""
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    names = parse_only(args.only)
    settings = settings_from_args(args)
    out = Path(args.out)
    if args.summary_only:
        print(f"summary: {write_summary(out)}")
        return 0
    for name in names:  # validate every configuration before anything compiles
        exp = EXPERIMENTS[name]
        for run in exp.runs:
            run_config(exp, run, settings)
    log = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    cache = None if (args.jax_cache or "").lower() == "none" else (args.jax_cache or out / ".jax_cache")
    t0 = time.time()
    with compilation_cache(cache):
        for i, name in enumerate(names):
            exp = EXPERIMENTS[name]
            log(f"[{i + 1}/{len(names)}] {exp.title}")
            result = run_experiment(exp, settings, out, force=args.force, progress=not args.quiet, log=log)
            write_summary(out)
            log(f"{name}: done in {result['timing']['wall_s']:.1f}s -> {out / name}")
    path = write_summary(out)
    print(f"{len(names)} experiment(s) in {time.time() - t0:.1f}s; summary: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
