"""The ``mcpo`` command: ``train``, ``sweep``, ``reproduce``, ``table1``, ``bench``, ``eval``, ``plot``.

This is the only argument parser of the package; it parses and dispatches. ``train`` and ``sweep`` share
one set of run flags (:func:`_run_flags`: ``--config``, ``--env``, ``--env-set``, ``--set``, the sizes, the
devices, logging), each adding only its own. Bad input is reported as one line ``mcpo: error: ...`` with exit
code 2, before anything compiles. Ctrl-C ends a run with one line (where it stopped, what was saved, how to
resume) and exit code 130; SIGTERM (a scheduler's preemption) ends it at the end of the current chunk, after
its checkpoint, with such a line and exit code 143. Every command uses JAX's persistent compilation cache
(``mcpo_jax.runner.compile_cache``: ``--jax-cache DIR``, ``MCPO_JAX_CACHE`` or ``~/.cache/mcpo-jax/jax``).
The modules that start JAX are imported inside the commands, after ``--host-devices`` is applied: XLA reads
the host device count when its backends start.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mcpo_jax.atomic import atomic_write_text
from mcpo_jax.config import ADVANTAGES, ALGOS, Config, check_int
from mcpo_jax.runner import compile_cache, distributed
from mcpo_jax.runner.devices import use_host_devices

COMMANDS = ("train", "sweep", "reproduce", "table1", "bench", "eval", "plot")
#: ``envs_jax.registered()``, spelled out so that ``--help`` does not import the envs (which create arrays, and so
#: start JAX's backends before ``--host-devices`` is applied); a test checks that the two agree.
ENV_NAMES = ("CoastWorld", "Foraging", "LakeWorld")
ENV_HELP = (f"environment: one of {', '.join(ENV_NAMES)}; gymnax/<id> (e.g. gymnax/CartPole-v1) or brax/<name> "
            f"(e.g. brax/hopper) with the gymnax or brax extra; or your own, module.path:factory (docs/envs.md)")
#: The default sizes of ``mcpo train`` and ``mcpo sweep`` (the paper's), and of ``mcpo sweep --quick``.
SIZES = dict(seeds=10, iterations=100, num_envs=500, num_steps=100, config={})
QUICK_SWEEP = dict(seeds=2, iterations=5, num_envs=32, num_steps=50, eval_episodes=100,
                   config=dict(n_heads=8, value_epochs=2, value_minibatches=4, cg_iters=5, line_search_steps=5))
PAPER_UNSAFE_REWARDS = (0.0, -10.0, -100.0, -500.0, -1000.0, -5000.0)


# ------------------------------------------------------------------------------------------------
# Value parsing


def _value(text: str) -> Any:
    """A JSON value (``[64,32]`` becomes the tuple Config expects), else the string itself."""
    try:
        parsed = json.loads(text)
    except json.JSONDecodeError:
        return text
    return tuple(parsed) if isinstance(parsed, list) else parsed


def _assignments(items: Sequence[str], option: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"{option} expects FIELD=VALUE, got {item!r}")
        name, value = item.split("=", 1)
        out[name.strip()] = _value(value)
    return out


def _floats(text: str, option: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{option} expects comma-separated numbers, got {text!r}") from None


def _names(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


def _ints(text: str, option: str) -> list[int]:
    try:
        return [int(v) for v in _names(text)]
    except ValueError:
        raise ValueError(f"{option} expects comma-separated integers, got {text!r}") from None


@functools.cache  # a name that built once builds again (a bad one raises, and is not cached)
def _check_env(name: str) -> None:
    import envs_jax

    if name not in envs_jax.registered():
        envs_jax.make(name)  # raises the ValueError with the valid names and a suggestion


def _env_delta(env: str) -> float:
    from mcpo_jax.experiments.paper import ENV_DELTA

    return ENV_DELTA.get(env, Config().delta)


def _pick(given: Any, default: Any) -> Any:
    return default if given is None else given


# ------------------------------------------------------------------------------------------------
# Parsers


def _common(p: argparse.ArgumentParser, host_devices: bool = True) -> None:
    p.add_argument("--jax-cache", default=None, metavar="DIR",
                   help="persistent compilation cache folder (default: $MCPO_JAX_CACHE or ~/.cache/mcpo-jax/jax; "
                        "'none' disables it)")
    if host_devices:
        p.add_argument("--host-devices", type=int, default=None, metavar="N",
                       help="on the CPU, show XLA N devices (one per core is a good choice) so that the runs can be "
                            "split over every core")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    _distributed_flags(p)


def _distributed_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("several processes (jax.distributed; docs/scaling.md)")
    g.add_argument("--distributed", action="store_true",
                   help="run as one process of several; alone, JAX finds the others under SLURM, Open MPI or "
                        "Kubernetes")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="address of process 0 and a free port (implies --distributed)")
    g.add_argument("--num-processes", type=int, default=None, metavar="N", help="number of processes")
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="this process, in [0, N-1]")
    g.add_argument("--heartbeat-timeout", type=int, default=distributed.DEFAULT_TIMEOUT_S, metavar="SECONDS",
                   help=f"when a process dies, the others stop within this many seconds "
                        f"(default {distributed.DEFAULT_TIMEOUT_S})")


def _wants_distributed(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "distributed", False)) or any(
        getattr(args, k, None) is not None for k in ("coordinator", "num_processes", "process_id"))


def _size_flags(p: argparse.ArgumentParser, defaults: str) -> None:
    """The sizes of every command that trains (``train``, ``sweep``, ``reproduce``), and ``--set``."""
    p.add_argument("--seeds", type=int, default=None, help=f"seeds per run ({defaults})")
    p.add_argument("--seed0", type=int, default=None, help="seed k uses PRNGKey(seed0 + k) (default 0)")
    p.add_argument("--iterations", type=int, default=None, help="training iterations")
    p.add_argument("--num-envs", type=int, default=None, help="parallel envs per seed (paper: 500)")
    p.add_argument("--num-steps", type=int, default=None, help="steps per env and iteration (paper: 100)")
    p.add_argument("--chunk", type=int, default=None, help="iterations between checkpoints (default 10)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="any other Config field, e.g. --set n_heads=16")


def _run_flags(p: argparse.ArgumentParser, *, eval_default: str, out_help: str) -> None:
    """The run flags ``train`` and ``sweep`` share (each adds only its own, such as ``--algo``)."""
    p.add_argument("--config", default=None, metavar="FILE",
                   help="a run's config.json (or the same fields in YAML); the flags given override it")
    p.add_argument("--env", default=None, help=f"{ENV_HELP} (default LakeWorld)")
    p.add_argument("--advantage", default=None, help=f"MCPO's estimator: one of {', '.join(ADVANTAGES)} "
                                                     f"(default gae; CPO uses gae)")
    p.add_argument("--delta", type=float, default=None, help="safety level (bound 1 - delta); default per env")
    p.add_argument("--unsafe-reward", type=float, default=None, help="reward of the unsafe transition")
    p.add_argument("--random-start", action="store_true", default=None, help="navigation envs: random start states")
    p.add_argument("--env-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="any env option or param, e.g. --env-set rho=0.1, --env-set max_steps=50 or, for Brax, "
                        "--env-set healthy_reward=0")
    _size_flags(p, "default 10")
    p.add_argument("--eval-episodes", type=int, default=None,
                   help=f"after training, evaluate each run's final policy on this many episodes ({eval_default})")
    p.add_argument("--fast-compile", action="store_true", default=None,
                   help="compile with XLA's backend optimisation off: faster compiles, slower runs (smoke runs)")
    p.add_argument("--devices", type=int, default=None,
                   help="split the runs over this many of jax.devices() (default: as many as divide them); the "
                        "results do not depend on it")
    p.add_argument("--vmap-rows", type=int, default=None, metavar="W",
                   help="a speed option for GPUs: each device vmaps blocks of W runs (seeds x grid points) instead of "
                        "running them one after another (default 1). With W > 1 the results depend on W: a run's "
                        "bits are then those of runs with the same W")
    p.add_argument("--out", default=None, help=out_help)
    p.add_argument("--force", action="store_true", help="replace a run folder of another run")
    p.add_argument("--log", default=None, metavar="tensorboard,wandb",
                   help="also stream the metrics to TensorBoard (OUT/tensorboard) and/or W&B (OUT/wandb)")
    _common(p)


def build_parser() -> argparse.ArgumentParser:
    """The ``mcpo`` parser with one subcommand per entry of :data:`COMMANDS`."""
    parser = argparse.ArgumentParser(prog="mcpo", description="CPO and MCPO for safe RL in JAX.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("train", help="train CPO or MCPO on one env over several seeds (resumable)")
    p.add_argument("--algo", default=None, help=f"one of {', '.join(ALGOS)} (default mcpo)")
    _run_flags(p, eval_default="default 0: no", out_help="run folder (checkpoint, metrics, params; default runs/train)")

    p = sub.add_parser("sweep", help="a grid of unsafe rewards, deltas or other traceable fields x seeds, "
                                     "one compiled program per algorithm")
    p.add_argument("--algo", default="cpo,mcpo", help="comma-separated algorithms (default cpo,mcpo)")
    p.add_argument("--unsafe-rewards", default=None, metavar="R1,R2,...", help="unsafe rewards to sweep")
    p.add_argument("--deltas", default=None, metavar="D1,D2,...",
                   help="safety levels to sweep (bound 1 - delta); default: the env's delta, not swept")
    p.add_argument("--grid", action="append", default=[], metavar="FIELD=V1,V2",
                   help="any other traceable field, e.g. --grid rho=0.1,0.25")
    p.add_argument("--quick", action="store_true", help="tiny sizes (a minute or two on a CPU)")
    _run_flags(p, eval_default="default 1000; --quick 100", out_help="output folder (default results/sweeps/<env>)")

    p = sub.add_parser("reproduce", help="the experiments of the paper's Section 5: figures, data, summary.md")
    p.add_argument("--quick", action="store_true", help="smoke test: 2 seeds, 4 iterations, 32 envs x 50 steps")
    p.add_argument("--only", action="append", metavar="NAME[,NAME]",
                   help="experiments among fig3, fig4, fig5, fig7, fig2 (default: these five, the paper's "
                        "Section 5); beyond the paper, run only when named: diagnosis, locomotion (or "
                        "locomotion/hopper, /walker2d, /ant), velocity (or velocity/hopper, /halfcheetah, /ant)")
    p.add_argument("--out", default="results", help="results folder (default results)")
    p.add_argument("--eval-episodes", type=int, default=None,
                   help="task episodes per seed (default: the experiment's, 1000 for Section 5)")
    p.add_argument("--summary-only", action="store_true", help="only rebuild summary.md from the results on disk")
    p.add_argument("--force", action="store_true", help="replace results and checkpoints of other settings")
    _size_flags(p, "default: the experiment's, 10 for Section 5, 4 for diagnosis, 6 for locomotion and velocity; "
                   "--quick 2")
    _common(p)

    p = sub.add_parser("table1", help="the gridworld of Section 3 and its Table 1 (exact policy evaluation)")
    p.add_argument("--out", default="results/table1", help="output folder (default results/table1)")
    p.add_argument("--search", action="store_true",
                   help="rerun the exhaustive single-rate layout search (about half a minute)")

    p = sub.add_parser("bench", help="env and training throughput, compile time, memory, FLOP/s")
    p.add_argument("--what", default="env", help="sections among env, train, sweep, matmul, distributed (default env)")
    p.add_argument("--envs", default="LakeWorld,CoastWorld", help="env names (the train section uses the first)")
    p.add_argument("--num-envs", default="1,16,256,4096,65536", help="env section: vmapped env counts")
    p.add_argument("--num-steps", type=int, default=1000, help="env section: scan length per call")
    p.add_argument("--max-env-steps", type=int, default=2**24, help="env section: cap on envs x steps per call")
    p.add_argument("--repeats", type=int, default=3, help="steady repeats per row (median)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed")
    p.add_argument("--algos", default="cpo,mcpo", help="train section: algorithms")
    p.add_argument("--seeds", default="1,10", help="train section: vmapped seed counts")
    p.add_argument("--train-envs", type=int, default=500, help="train section: envs per seed (paper 500)")
    p.add_argument("--train-steps", type=int, default=100, help="train section: steps per env and iteration")
    p.add_argument("--host-devices", default="1", help="train section: host device counts (one row each)")
    p.add_argument("--no-phases", action="store_true", help="train section: skip the per-phase timings")
    p.add_argument("--out", default="bench.json", help="JSON output (default bench.json)")
    p.add_argument("--jax-cache", default=None, metavar="DIR", help="persistent compilation cache (see train)")

    p = sub.add_parser("eval", help="evaluate the final policies of a run folder on fresh episodes; writes "
                                    "RUN/eval.json")
    p.add_argument("run", metavar="RUN", help="a run folder (of mcpo train, sweep or reproduce)")
    p.add_argument("--episodes", type=int, default=1000, help="episodes per seed and grid point (default 1000)")
    p.add_argument("--zero-risk", action="store_true",
                   help="only the task performance: every risk set to 0 (default: also with the true risk)")
    _common(p)

    p = sub.add_parser("plot", help="learning curves of run folders side by side (and the paths of the final "
                                    "policies for navigation envs)")
    p.add_argument("runs", nargs="+", metavar="RUN", help="run folders")
    p.add_argument("--out", required=True, metavar="FILE.png", help="the PNG to write")
    p.add_argument("--title", default=None, help="figure title (default: the runs and their envs)")
    _common(p)
    return parser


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


def cmd_sweep(args: argparse.Namespace) -> int:
    """``mcpo sweep``: ``runner.sweep.sweep``, one run per algorithm over the grid, then its tables."""
    file = _config_of(args, allow_grid=True)
    algos = _names(args.algo)
    env_name, config, overrides, kwargs = _run_settings(args, QUICK_SWEEP if args.quick else
                                                        dict(SIZES, eval_episodes=1000), file,
                                                        algos[0] if len(algos) == 1 else None)
    if not algos:
        raise ValueError(f"--algo needs at least one of {', '.join(ALGOS)}")
    configs = {a: config.replace(algo=a, advantage=config.advantage if a == "mcpo" else "gae") for a in algos}
    grid = _sweep_grid(args, file)
    from mcpo_jax.runner.grid import validate_grid

    for c in configs.values():  # everything validated before the first compilation
        validate_grid(c, env_name, overrides, grid)
    out = Path(args.out) if args.out else Path("results/sweeps") / env_name
    log_names = _log_names(args)
    from mcpo_jax.report import sweep_report
    from mcpo_jax.runner import distributed as dist
    from mcpo_jax.runner.sweep import sweep

    results, written = sweep(configs, env_name, grid, overrides, out, log_names=log_names,
                             say=lambda line: print(line, flush=True), **kwargs)
    if dist.is_writer():
        for row in sweep_report.point_summary(results):
            vals = "  ".join(f"{n}={row[n]:g}" for n in grid)
            print(f"{row['algo']:>5} {vals}  task return {row['task_return']:9.2f}  "
                  f"unsafe prob {row['eval_unsafe_prob']:.3f}")
        print("wrote " + ", ".join(str(p) for p in written))
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    """``mcpo reproduce``: the selected experiments of Section 5, then ``summary.md``."""
    import dataclasses

    from mcpo_jax.experiments import paper

    names = paper.parse_only(args.only)
    out = Path(args.out)
    if args.summary_only:
        from mcpo_jax.experiments.reproduce import REPORTS
        from mcpo_jax.experiments.summary import write_summary

        print(f"summary: {write_summary(out)}")
        written = set()
        for name, write_report in REPORTS.items():  # the experiments beyond the paper that have run
            if paper.load_result(out / paper.EXPERIMENTS[name].path) is not None and write_report not in written:
                written.add(write_report)
                print(f"{name}: {write_report(out)}")
        return 0
    changes: dict[str, Any] = {}
    for field, option in (("seeds", "--seeds"), ("iterations", "--iterations"), ("num_envs", "--num-envs"),
                          ("num_steps", "--num-steps"), ("chunk", "--chunk"), ("eval_episodes", "--eval-episodes")):
        value = getattr(args, field)
        if value is not None:
            changes[field] = check_int(option, value, 1)
    sets = _assignments(args.set, "--set")
    for name in sets:
        if name in paper.DEDICATED:
            raise ValueError(f"--set {name}: this field is set by {paper.DEDICATED[name]}")
    Config().replace(**sets)  # unknown field -> ValueError naming it
    changes["config_overrides"] = tuple(sorted(sets.items()))
    if args.seed0:
        changes["seed0"] = args.seed0
    settings = dataclasses.replace(paper.QUICK if args.quick else paper.PAPER, **changes)
    for name in names:  # validate every configuration before anything compiles
        exp = paper.EXPERIMENTS[name]
        for r in exp.runs:
            paper.run_config(exp, r, settings)
    from mcpo_jax.experiments import reproduce

    return reproduce.reproduce(names, settings, out, force=args.force, progress=not args.quiet)


def cmd_table1(args: argparse.Namespace) -> int:
    """``mcpo table1``: Table 1 as Markdown on stdout, ``OUT/table1.md`` and ``OUT/table1.png``."""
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
    for part, what in (("task", "risks 0"), ("eval", "true risk")):
        if part in res:
            r = {f: float(np.mean(v)) for f, v in res[part].items()}
            print(f"{part} ({what}, {args.episodes} episodes x {run.seeds} seeds): return {r['return']:.2f}  "
                  f"unsafe_prob {r['unsafe_prob']:.3f}  goal_prob {r['goal_prob']:.3f}  length {r['length']:.1f}")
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
