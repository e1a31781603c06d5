"""The ``mcpo`` command: ``train``, ``sweep``, ``reproduce``, ``table1``, ``bench``, ``eval``, ``plot``.

One handler per command and :func:`main`'s dispatch; the flags are :mod:`mcpo_jax.cli_parser`'s (the package's
only argument parser). Bad input is reported as one line ``mcpo: error: ...`` with exit
code 2, before anything compiles. Ctrl-C ends a run with one line (where it stopped, what was saved, how to
resume) and exit code 130; SIGTERM (a scheduler's preemption) ends it at the end of the current chunk, after
its checkpoint, with such a line and exit code 143. Every command uses JAX's persistent compilation cache
(``mcpo_jax.runner.compile_cache``: ``--jax-cache DIR``, ``MCPO_JAX_CACHE`` or ``~/.cache/mcpo-jax/jax``).
The modules that start JAX are imported inside the commands, after ``--host-devices`` is applied: XLA reads
the host device count when its backends start.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mcpo_jax.atomic import atomic_write_bytes, atomic_write_text
from mcpo_jax.cli_parser import (
    COMMANDS,
    PAPER_UNSAFE_REWARDS,
    QUICK_SWEEP,
    SIZES,
    _assignments,
    _check_env,
    _floats,
    _ints,
    _names,
    _pick,
    _wants_distributed,
    build_parser,
)
from mcpo_jax.config import ALGOS, Config, check_int
from mcpo_jax.runner import compile_cache, distributed
from mcpo_jax.runner.devices import use_host_devices

# ------------------------------------------------------------------------------------------------
# Commands


def _summary(m: dict[str, Any]) -> str:
    from mcpo_jax.runner.progress import last_means

    means = last_means(m, ("return", "unsafe_prob", "safe_return"))
    if means is None:
        return ("no episode ended in the final iteration, so there is no return to report (longer segments, "
                "--num-steps, let episodes end)")
    safe = (f"{means['safe_return']:.2f}" if math.isfinite(means["safe_return"])
            else "n/a (every episode ended unsafe)")
    return f"final return {means['return']:.2f}  unsafe_prob {means['unsafe_prob']:.3f}  safe_return {safe}"


def _run_settings(args: argparse.Namespace, sizes: dict[str, Any], file: dict[str, Any], algo: str | None = None
                  ) -> tuple[str, Config, dict[str, Any], dict[str, Any]]:
    """``(env name, config, env overrides, runner keyword arguments)`` from the shared run flags: the flags
    override ``--config FILE``, which overrides ``sizes`` (the command's defaults). ``algo`` (``--algo``) is set
    in the same step as the flags, so that a field valid only for it (``--set cost_limit=25`` for CPO) is checked
    against it, not against the default algorithm."""
    env_name = _pick(args.env, file.get("env", "LakeWorld"))
    _check_env(env_name)
    if "config" in file:
        config = Config.from_dict(file["config"])
    else:
        config = Config(num_envs=sizes["num_envs"], num_steps=sizes["num_steps"],
                        num_iterations=sizes["iterations"], delta=_env_delta(env_name), **sizes["config"])
    sets = _assignments(args.set, "--set")
    for name in ("algo", "advantage"):
        if name in sets:
            raise ValueError(f"set {name} with --{name}, not --set")
    flags = {"advantage": args.advantage, "num_envs": args.num_envs, "num_steps": args.num_steps,
             "num_iterations": args.iterations, "delta": args.delta}
    flags["algo"] = algo
    config = config.replace(**{k: v for k, v in flags.items() if v is not None}, **sets)
    overrides: dict[str, Any] = dict(file.get("env_overrides", {}))
    overrides.update(_assignments(args.env_set, "--env-set"))
    if args.unsafe_reward is not None:
        overrides["unsafe_reward"] = args.unsafe_reward
    if args.random_start:
        overrides["random_start"] = True
    kwargs = dict(seeds=_pick(args.seeds, file.get("seeds", sizes["seeds"])),
                  seed0=_pick(args.seed0, file.get("seed0", 0)), chunk=_pick(args.chunk, 10), devices=args.devices,
                  vmap_rows=_pick(args.vmap_rows, file.get("vmap_rows", 1)),
                  eval_episodes=_pick(args.eval_episodes, file.get("eval_episodes", sizes.get("eval_episodes", 0))),
                  fast_compile=bool(_pick(args.fast_compile, file.get("fast_compile", False))), force=args.force,
                  progress=not args.quiet)
    return env_name, config, overrides, kwargs


def _log_names(args: argparse.Namespace) -> list[str]:
    if not args.log:
        return []
    from mcpo_jax.runner import loggers

    return loggers.check_names(_names(args.log))


def _config_of(args: argparse.Namespace, allow_grid: bool) -> dict[str, Any]:
    if not args.config:
        return {}
    from mcpo_jax.runner.spec import read_config_file

    return read_config_file(args.config, allow_grid=allow_grid)


def cmd_train(args: argparse.Namespace) -> int:
    """``mcpo train``: one ``runner.loop.run`` without a grid; prints the final metrics and timing."""
    file = _config_of(args, allow_grid=False)
    env_name, config, overrides, kwargs = _run_settings(args, SIZES, file, args.algo)
    log_names = _log_names(args)
    from mcpo_jax.runner import loggers
    from mcpo_jax.runner.loop import run

    out = Path(_pick(args.out, "runs/train"))
    logs = loggers.make(log_names, out) if log_names else None
    try:
        res = run(config, env_name, overrides, out=out, label=f"{config.algo} {env_name}", callback=logs, **kwargs)
    finally:
        if logs is not None:
            logs.close()
    t = res["timing"]
    if t["resumed_from"] >= config.num_iterations:
        print(f"{out} is complete ({config.num_iterations} iterations, {res['rows']} seeds); nothing to train")
        print(_summary(res["metrics"]))
        return 0
    print(_summary(res["metrics"]))
    rate = f"{t['env_steps'] / t['run_s']:,.0f} env steps/s" if t["run_s"] > 0 else "nothing left to run"
    resumed = f", resumed at {t['resumed_from']}" if t["resumed_from"] else ""
    print(f"compile {t['compile_s']:.1f}s  run {t['run_s']:.1f}s  ({rate}{resumed})  -> {out}")
    return 0


def _sweep_grid(args: argparse.Namespace, file: dict[str, Any]) -> dict[str, list[float]]:
    if args.unsafe_rewards is not None and args.unsafe_reward is not None:
        raise ValueError("give --unsafe-reward (one value) or --unsafe-rewards (a swept list), not both")
    if args.deltas is not None and args.delta is not None:
        raise ValueError("give --delta (one value) or --deltas (a swept list), not both")
    grid: dict[str, list[float]] = {}
    if args.unsafe_rewards is not None:
        grid["unsafe_reward"] = _floats(args.unsafe_rewards, "--unsafe-rewards")
    if args.deltas is not None:
        grid["delta"] = _floats(args.deltas, "--deltas")
    for item in args.grid:
        if "=" not in item:
            raise ValueError(f"--grid expects FIELD=V1,V2, got {item!r}")
        name, values = (s.strip() for s in item.split("=", 1))
        if name in grid:
            raise ValueError(f"grid field {name!r} given twice")
        grid[name] = _floats(values, f"--grid {name}")
    if not grid:
        grid = {k: list(v) for k, v in (file.get("grid") or {}).items()}
    if not grid and args.quick:
        grid["unsafe_reward"] = list(PAPER_UNSAFE_REWARDS)
    if not grid:
        raise ValueError("nothing to sweep: give --unsafe-rewards, --deltas or --grid FIELD=V1,V2")
    return grid


def _env_delta(env: str) -> float:
    """The paper's delta of a paper env (``paper.ENV_DELTA``), else Config's default: the handlers' default, so
    that the parser reads nothing of the experiments."""
    from mcpo_jax.experiments.paper import ENV_DELTA

    return ENV_DELTA.get(env, Config().delta)


def cmd_sweep(args: argparse.Namespace) -> int:
    """``mcpo sweep``: ``runner.sweep.sweep``, one run per algorithm over the grid, then its tables; with
    ``--redraw``, only the figures of the finished sweep in ``--out``."""
    if args.redraw:
        if not args.out:
            raise ValueError("--redraw needs --out, the finished sweep's folder")
        print("wrote " + ", ".join(str(p) for p in _redraw_sweep(Path(args.out))))
        return 0
    file = _config_of(args, allow_grid=True)
    algos = _names(args.algo)
    env_name, config, overrides, kwargs = _run_settings(args, QUICK_SWEEP if args.quick else
                                                        dict(SIZES, eval_episodes=1000), file,
                                                        algos[0] if len(algos) == 1 else None)
    if not algos:
        raise ValueError(f"--algo needs at least one of {', '.join(ALGOS)}")
    configs = {a: config.replace(algo=a, advantage=config.advantage if a == "mcpo" else "gae") for a in algos}
    grid = _sweep_grid(args, file)
    from mcpo_jax.runner.spec import validate_grid

    for c in configs.values():  # everything validated before the first compilation
        validate_grid(c, env_name, overrides, grid)
    out = Path(args.out) if args.out else Path("results/sweeps") / env_name
    log_names = _log_names(args)
    from mcpo_jax.report import sweep_report
    from mcpo_jax.runner import distributed as dist
    from mcpo_jax.runner.sweep import sweep

    results, written = sweep(configs, env_name, grid, overrides, out, log_names=log_names,
                             say=lambda line: print(line, flush=True), report=sweep_report.write_outputs, **kwargs)
    if dist.is_writer():
        for row in sweep_report.point_summary(results):
            vals = "  ".join(f"{n}={row[n]:g}" for n in grid)
            print(f"{row['algo']:>5} {vals}  task return {row['task_return']:9.2f}  "
                  f"unsafe prob {row['eval_unsafe_prob']:.3f}")
        print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _redraw_sweep(out: Path) -> list[Path]:
    """``mcpo sweep --redraw``: the figures of a finished sweep folder redrawn from its run folders
    (``<out>/<algo>/``: metrics, the final parameters' ``eval.json``, spec), no training and no other file
    rewritten; returns the PNGs."""
    import numpy as np

    from mcpo_jax.report import sweep_report
    from mcpo_jax.runner.folder import load_run

    meta = json.loads((out / "sweep.json").read_text())
    results = {}
    for algo in meta["algos"]:
        run = load_run(out / algo)
        if run.eval is None or not run.complete:
            raise ValueError(f"{out / algo} is not a finished, evaluated run: rerun the sweep instead")
        res = {"axes": run.axes, "grid": run.grid, "shape": run.shape, "seeds": run.seeds, "spec": run.spec,
               "config": run.config, "metrics": run.metrics, "params": run.params}
        res.update({part: {f: np.asarray(v, np.float64) for f, v in run.eval[part].items()}
                    for part in ("task", "eval") if part in run.eval})
        results[algo] = res
    written = []
    first = results[meta["algos"][0]]
    for axis in [n for n in first["axes"] if len(first["grid"][n]) > 1]:
        path = out / f"{axis}.png"
        atomic_write_bytes(path, sweep_report.plot_axis(results, axis, meta["env"]))
        written.append(path)
    return written


#: Batch sizes a run of an experiment may set itself: (Config field, option, ``Settings`` field).
_RUN_SIZES = (("num_envs", "--num-envs", "num_envs"), ("num_steps", "--num-steps", "num_steps"),
              ("num_iterations", "--iterations", "iterations"))


def cmd_reproduce(args: argparse.Namespace) -> int:
    """``mcpo reproduce``: the selected experiments of Section 5, then ``summary.md``."""
    import dataclasses

    from mcpo_jax.experiments import paper
    from mcpo_jax.experiments.settings import DEDICATED, PAPER, QUICK, run_config

    names = paper.parse_only(args.only)
    out = Path(args.out)
    if args.summary_only:
        from mcpo_jax.experiments.reproduce import redraw, write_reports

        for name in names if args.only else paper.EXPERIMENTS:  # the curve figures, from the run folders
            fig = redraw(paper.EXPERIMENTS[name], out)
            if fig is not None:
                print(f"{name}: {fig}")
        for name, path in write_reports(out, list(paper.EXPERIMENTS)):  # summary.md and the reports that have run
            print(f"{name}: {path}")
        return 0
    changes: dict[str, Any] = {}
    for field, option in (("seeds", "--seeds"), ("iterations", "--iterations"), ("num_envs", "--num-envs"),
                          ("num_steps", "--num-steps"), ("chunk", "--chunk"), ("eval_episodes", "--eval-episodes")):
        value = getattr(args, field)
        if value is not None:
            changes[field] = check_int(option, value, 1)
    sets = _assignments(args.set, "--set")
    for name in sets:
        if name in DEDICATED:
            raise ValueError(f"--set {name}: this field is set by {DEDICATED[name]}")
    Config().replace(**sets)  # unknown field -> ValueError naming it
    changes["config_overrides"] = tuple(sorted(sets.items()))
    if args.seed0:
        changes["seed0"] = args.seed0
    settings = dataclasses.replace(QUICK if args.quick else PAPER, **changes)
    for name in names:  # validate every configuration before anything compiles
        exp = paper.EXPERIMENTS[name]
        for r in exp.runs:
            config = run_config(exp, r, settings)
            # a size the run sets itself (its batches are part of what it tests) is not overridden silently
            own = [(field, option) for field, option, key in _RUN_SIZES if field in dict(r.config) and key in changes]
            if own and not args.quick:
                field, option = own[0]
                raise ValueError(f"{option}: {name}'s run {r.run_id} sets its own {field} "
                                 f"({dict(r.config)[field]}); leave the option out for this experiment")
            if config.reset_each_iteration or config.stagger_starts:  # the env's time limit decides
                import envs_jax
                from mcpo_jax.algo.rollout import check_episode_starts

                env, env_params = envs_jax.make(r.env, **r.env_overrides())
                try:
                    check_episode_starts(config.num_steps, config.stagger_starts, config.reset_each_iteration,
                                         env, env_params)
                except ValueError as err:
                    raise ValueError(f"{name}'s run {r.run_id} at these sizes{' (--quick)' if args.quick else ''}"
                                     f": {err}") from None
    from mcpo_jax.experiments import reproduce

    return reproduce.reproduce(names, settings, out, force=args.force, progress=not args.quiet)


def cmd_table1(args: argparse.Namespace) -> int:
    """``mcpo table1``: Table 1 as Markdown on stdout; with ``--out OUT``, also ``OUT/table1.md`` and
    ``OUT/table1.png``."""
    from mcpo_jax.experiments import table1_report

    print(table1_report.write_table1(args.out, search_layouts=args.search))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """``mcpo bench``: ``bench.run_benchmarks`` with the parsed lists."""
    from mcpo_jax import bench

    bench.run_benchmarks(
        _names(args.what), envs=_names(args.envs), num_envs=_ints(args.num_envs, "--num-envs"),
        num_steps=args.num_steps, max_env_steps=args.max_env_steps, repeats=args.repeats, seed=args.seed,
        algos=_names(args.algos), seeds=_ints(args.seeds, "--seeds"), train_envs=args.train_envs,
        train_steps=args.train_steps, host_devices=_ints(args.host_devices, "--host-devices"),
        phases=not args.no_phases, out=args.out)
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    """``mcpo eval RUN``: :func:`mcpo_jax.runner.folder.evaluate_run` of the run folder, written to
    ``RUN/eval.json``."""
    check_int("--episodes", args.episodes, 1)
    import numpy as np

    from mcpo_jax.runner import lock as runlock
    from mcpo_jax.runner.folder import evaluate_run, load_run

    run = load_run(args.run)
    with runlock.hold(run.path):
        res = evaluate_run(run, episodes=args.episodes, zero_risk=args.zero_risk)
        atomic_write_text(run.path / "eval.json", json.dumps(res, allow_nan=True))
    for part, what in (("task", "sampled actions, risks 0"), ("eval", "sampled actions, true risk"),
                       ("mean", "mean action, true risk")):
        if part in res:
            r = {f: float(np.mean(v)) for f, v in res[part].items()}
            print(f"{part} ({what}, {args.episodes} episodes x {run.seeds} seeds): return {r['return']:.2f}  "
                  f"episode_cost {r['episode_cost']:.3g}  unsafe_prob {r['unsafe_prob']:.3f}  "
                  f"goal_prob {r['goal_prob']:.3f}  length {r['length']:.1f}")
    print(f"-> {run.path / 'eval.json'}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    """``mcpo plot RUN [RUN ...] --out FILE.png``: :func:`mcpo_jax.report.run_plots.plot_runs`."""
    if not args.out.lower().endswith(".png"):
        raise ValueError(f"--out must name a .png file, got {args.out!r}")
    from mcpo_jax.report.run_plots import plot_runs
    from mcpo_jax.runner.folder import load_run

    runs = [load_run(r) for r in args.runs]
    print(f"-> {plot_runs(runs, args.out, title=args.title)}")
    return 0


HANDLERS = {"train": cmd_train, "sweep": cmd_sweep, "reproduce": cmd_reproduce, "table1": cmd_table1,
            "bench": cmd_bench, "eval": cmd_eval, "plot": cmd_plot}


def _interrupted(err: KeyboardInterrupt) -> tuple[str, int]:
    """The one line of a run stopped by a signal (where it stopped, what was saved, how to resume) and the
    exit code, 128 + the signal's number: 130 for Ctrl-C (SIGINT), 143 for SIGTERM."""
    import signal

    done, total, out = (getattr(err, k, None) for k in ("done", "total", "out"))
    signum = int(getattr(err, "signum", signal.SIGINT))
    what = "interrupted" if signum == signal.SIGINT else f"stopped by {signal.Signals(signum).name}"
    if done is None:
        return f"{what}", 128 + signum
    if out is None:
        saved = "nothing saved (no run folder)"
    elif done == 0:
        saved = "no chunk had finished, nothing saved"
    else:
        saved = f"checkpoint of iteration {done} saved in {Path(out) / 'checkpoint.npz'}"
    return f"{what} at {done}/{total} iterations; {saved}; run the same command to resume", 128 + signum


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mcpo``; returns the exit code (2 with a one-line message for bad input)."""
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] not in COMMANDS and not argv[0].startswith("-"):
        from envs_jax.core import did_you_mean  # here: importing envs_jax starts JAX's backends

        extra = did_you_mean(argv[0], COMMANDS)
        print(f"mcpo: error: unknown command {argv[0]!r}{extra}; commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    multi = False
    try:
        # Before anything starts JAX's backends: XLA reads the host device count then, and
        # jax.distributed.initialize must come first.
        if _wants_distributed(args):
            distributed.check(args.coordinator, args.num_processes, args.process_id, args.heartbeat_timeout)
        if getattr(args, "host_devices", None) is not None and args.command != "bench":
            use_host_devices(args.host_devices)
        if args.command != "table1":
            compile_cache.enable(args.jax_cache)
        if _wants_distributed(args):
            distributed.initialize(args.coordinator, args.num_processes, args.process_id,
                                   timeout=args.heartbeat_timeout)
            multi = True
        code = HANDLERS[args.command](args)
    except BaseException as err:
        if multi and (isinstance(err, ValueError) and "gloo" in str(err).lower()
                      or not isinstance(err, (ValueError, SystemExit, KeyboardInterrupt))):
            # A collective failed (usually: another process died) or something unexpected: say so and leave
            # at once, without the shutdown barrier's wait for processes that may be dead.
            if not isinstance(err, (RuntimeError, ValueError)):
                import traceback

                traceback.print_exc()
            print(f"mcpo: error: {distributed.stopped(err)}", file=sys.stderr)
            distributed.exit_now(1)
        if isinstance(err, KeyboardInterrupt):
            message, code = _interrupted(err)
            print(message, file=sys.stderr)
            if multi:
                distributed.exit_now(code)
            return code
        missing_extra = isinstance(err, ImportError) and 'pip install "mcpo-jax[' in str(err)
        if not isinstance(err, ValueError) and not missing_extra:
            raise
        print(f"mcpo: error: {' '.join(str(err).split())}", file=sys.stderr)
        if multi:
            distributed.exit_now(2)
        return 2
    if multi:
        distributed.finish()
    return code


if __name__ == "__main__":
    sys.exit(main())
