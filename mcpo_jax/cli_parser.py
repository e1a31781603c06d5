"""The ``mcpo`` command's argument parser (:func:`build_parser`) and the parsing of its values: the one parser
of the package. ``train`` and ``sweep`` share one set of run flags (:func:`_run_flags`: ``--config``, ``--env``,
``--env-set``, ``--set``, the sizes, the devices, logging), each adding only its own. Nothing here imports the
modules that start JAX (``--help`` must not start its backends before ``--host-devices`` is applied)."""

from __future__ import annotations

import argparse
import functools
import json
from collections.abc import Sequence
from typing import Any

from mcpo_jax.config import ADVANTAGES, ALGOS
from mcpo_jax.runner import distributed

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
    p.add_argument("--redraw", action="store_true",
                   help="only redraw the figures of the finished sweep in --out from its run folders (no training)")
    _run_flags(p, eval_default="default 1000; --quick 100", out_help="output folder (default results/sweeps/<env>)")

    p = sub.add_parser("reproduce", help="the experiments of the paper's Section 5: figures, data, summary.md")
    p.add_argument("--quick", action="store_true", help="smoke test: 2 seeds, 4 iterations, 32 envs x 50 steps")
    p.add_argument("--only", action="append", metavar="NAME[,NAME]",
                   help="experiments among fig3, fig4, fig5, fig7, fig2 (default: these five, the paper's "
                        "Section 5); beyond the paper, run only when named: diagnosis, locomotion (or "
                        "locomotion/hopper, /walker2d, /ant), velocity (or velocity/hopper, /halfcheetah, /ant), "
                        "velocity-steps, velocity-jc")
    p.add_argument("--out", default="results", help="results folder (default results)")
    p.add_argument("--eval-episodes", type=int, default=None,
                   help="task episodes per seed (default: the experiment's, 1000 for Section 5)")
    p.add_argument("--summary-only", action="store_true",
                   help="only rebuild the reports and the curve figures from the results on disk (no training)")
    p.add_argument("--force", action="store_true", help="replace results and checkpoints of other settings")
    _size_flags(p, "default: the experiment's, 10 for Section 5, 4 for diagnosis, 6 for locomotion and velocity; "
                   "--quick 2")
    _common(p)

    p = sub.add_parser("table1", help="the gridworld of Section 3 and its Table 1 (exact policy evaluation)")
    p.add_argument("--out", default=None,
                   help="also write table1.md and table1.png into this folder (default: print only)")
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
