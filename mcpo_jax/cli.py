"""The ``mcpo`` command: ``train``, ``reproduce``, ``sweep``, ``table1``, ``bench``.

Bad input is reported as one line ``mcpo: error: ...`` with exit code 2, before anything compiles.
"""

from __future__ import annotations

import argparse
import difflib
import json
import sys
from collections.abc import Sequence
from typing import Any

from mcpo_jax.config import ALGOS, Config


def _parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set expects NAME=VALUE, got {item!r}")
        name, value = item.split("=", 1)
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        # JSON has no tuples: a list (e.g. --set hidden=[64,32]) becomes the tuple Config expects.
        out[name] = tuple(parsed) if isinstance(parsed, list) else parsed
    return out


def _error(err: BaseException) -> int:
    """Report ``err`` as one line ``mcpo: error: ...`` on stderr; exit code 2."""
    print(f"mcpo: error: {' '.join(str(err).split())}", file=sys.stderr)
    return 2


def _train_parser(sub: Any) -> None:
    p = sub.add_parser("train", help="train CPO or MCPO over several seeds (vmapped)")
    p.add_argument("--env", default="LakeWorld")
    p.add_argument("--algo", default="mcpo", help=f"one of {', '.join(ALGOS)}")
    p.add_argument("--advantage", default="gae", help="gae or masked_mc (MCPO only)")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--seed0", type=int, default=0, help="seed k uses PRNGKey(seed0 + k)")
    p.add_argument("--iterations", type=int, default=100)
    p.add_argument("--num-envs", type=int, default=500)
    p.add_argument("--num-steps", type=int, default=100)
    p.add_argument("--delta", type=float, default=None, help="safety level (bound 1 - delta); default per env")
    p.add_argument("--unsafe-reward", type=float, default=None)
    p.add_argument("--random-start", action="store_true")
    p.add_argument("--chunk", type=int, default=10, help="iterations between checkpoints")
    p.add_argument("--devices", type=int, default=None,
                   help="split the seeds over this many of jax.devices() (default: as many as divide --seeds)")
    p.add_argument("--host-devices", type=int, default=None,
                   help="on the CPU, present this many devices to XLA (one per core is a good choice), so that "
                        "--devices can use every core; must be given before JAX starts, hence a flag")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="any other Config field, e.g. --set value_epochs=10")
    p.add_argument("--out", default="runs/train")
    p.add_argument("--force", action="store_true", help="overwrite a checkpoint of another config")
    p.add_argument("--quiet", action="store_true")


def host_device_flags(xla_flags: str, n: int) -> str:
    """``xla_flags`` (an ``XLA_FLAGS`` value) with its host device count, if any, replaced by ``n``."""
    kept = [f for f in xla_flags.split() if "xla_force_host_platform_device_count" not in f]
    return " ".join([*kept, f"--xla_force_host_platform_device_count={n}"])


def use_host_devices(n: int) -> None:
    """Make the CPU platform show ``n`` devices (``--xla_force_host_platform_device_count``). XLA reads the
    flag when the first computation starts JAX's backends, so this must run before any; it raises
    ``ValueError`` otherwise, and for ``n < 1``."""
    import os

    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"--host-devices must be an integer >= 1, got {n!r}")
    from jax._src import xla_bridge  # no public API tells whether the backends have started

    if xla_bridge.backends_are_initialized():
        raise ValueError("--host-devices must be set before JAX starts its backends")
    os.environ["XLA_FLAGS"] = host_device_flags(os.environ.get("XLA_FLAGS", ""), n)


ENV_DELTA = {"LakeWorld": 0.2, "CoastWorld": 0.1, "Foraging": 0.1}


def cmd_train(args: argparse.Namespace) -> int:
    """``mcpo train``: ``runs.train_seeds`` with the parsed arguments; prints the final metrics and timing."""
    if args.host_devices is not None:
        use_host_devices(args.host_devices)
    import envs_jax
    from mcpo_jax.runs import train_seeds

    if args.env not in envs_jax.registered():
        envs_jax.make(args.env)  # raises the ValueError with the valid names and a suggestion
    delta = args.delta if args.delta is not None else ENV_DELTA.get(args.env, 0.2)
    config = Config(algo=args.algo, advantage=args.advantage, num_envs=args.num_envs,
                    num_steps=args.num_steps, num_iterations=args.iterations, delta=delta)
    config = config.replace(**_parse_overrides(args.set))
    overrides: dict[str, Any] = {}
    if args.unsafe_reward is not None:
        overrides["unsafe_reward"] = args.unsafe_reward
    if args.random_start:
        overrides["random_start"] = True
    result = train_seeds(config, args.env, overrides, seeds=args.seeds, seed0=args.seed0, out=args.out,
                         chunk=args.chunk, force=args.force, progress=not args.quiet, devices=args.devices)
    t = result["timing"]
    m = result["metrics"]
    import numpy as np

    print(f"final return {np.nanmean(m['return'][:, -1]):.2f}  unsafe_prob {np.nanmean(m['unsafe_prob'][:, -1]):.3f}"
          f"  safe_return {np.nanmean(m['safe_return'][:, -1]):.2f}")
    print(f"compile {t['compile_s']:.1f}s  run {t['run_s']:.1f}s  "
          f"({t['env_steps'] / max(t['run_s'], 1e-9):,.0f} env steps/s)  -> {args.out}")
    return 0


def cmd_table1(argv: list[str]) -> int:
    """``mcpo table1``: the gridworld of Section 3 and its Table 1 (``mcpo_jax.table1``)."""
    from mcpo_jax import table1

    return int(table1.main(argv) or 0)


def cmd_bench(argv: list[str]) -> int:
    """``mcpo bench``: env and training throughput (``mcpo_jax.bench``)."""
    from mcpo_jax import bench

    bench.main(argv)
    return 0


COMMANDS = ("train", "reproduce", "sweep", "table1", "bench")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mcpo``; returns the exit code (2 with a one-line message for bad input)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("table1", "bench", "reproduce", "sweep"):
        # These own their argument parsing.
        try:
            if argv[0] == "table1":
                return cmd_table1(argv[1:])
            if argv[0] == "bench":
                return cmd_bench(argv[1:])
            if argv[0] == "reproduce":
                from mcpo_jax import reproduce

                return int(reproduce.main(argv[1:]) or 0)
            from mcpo_jax import sweep

            return int(sweep.main(argv[1:]) or 0)
        except ValueError as err:
            return _error(err)
    parser = argparse.ArgumentParser(prog="mcpo", description=__doc__)
    sub = parser.add_subparsers(dest="command")
    _train_parser(sub)
    if argv and argv[0] not in COMMANDS and not argv[0].startswith("-"):
        hint = difflib.get_close_matches(argv[0], COMMANDS, n=1)
        extra = f" (did you mean {hint[0]!r}?)" if hint else ""
        print(f"mcpo: error: unknown command {argv[0]!r}{extra}; commands: {', '.join(COMMANDS)}",
              file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return cmd_train(args)
    except ValueError as err:
        return _error(err)


if __name__ == "__main__":
    sys.exit(main())
