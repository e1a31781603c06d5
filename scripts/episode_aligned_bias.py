"""Which episodes of an episode-aligned batch J_C should count: ``python scripts/episode_aligned_bias.py RUN ...``.

With ``reset_each_iteration`` every env starts a fresh episode at the batch's first step and the batch is as long
as the time limit, so each env's *first* episode ends in the batch and is a draw of the current policy's episode.
An env whose first episode ends early (a fall) starts another, which ends within the batch only if it is short
too: counting every ended episode, as J_C does (``constraint.constraint_value``), over-weights short episodes.
Under the paper's constraint a short episode is mostly a fall, so the share of unsafe ends reads high; with a
per-step cost a short episode pays less, so the mean episode cost reads low.

For each run folder and seed, the final policy (sampled actions, the run's frozen normaliser) plays ``--batches``
batches of ``--num-envs`` envs for the env's time limit, from fresh episodes, as in training; printed: J_C from
every ended episode and from each env's first episode only (the share of unsafe ends, or the mean episode cost
under ``cost_limit``), their paired difference with its standard error over the batches, and the episodes
counted. It trains nothing: about a minute per run folder on a Brax task here.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from mcpo_jax.report.markdown import table as markdown_table

COLUMNS = ("run", "seed", "J_C, every ended episode", "J_C, first episodes", "difference (s.e.)", "episodes")


def estimates(done: np.ndarray, first: np.ndarray, cost: np.ndarray) -> tuple[float, float, int]:
    """``(every, first, n)``: the mean of ``cost`` over every ended episode (``done`` ``[T, E]``) and over each
    env's first one (``first``: :func:`mcpo_jax.algo.rollout.first_episodes`, what training counts), with
    ``cost[t, i]`` the episode's cost where it ended, and the number of ended episodes."""
    return float(cost[done].mean()), float(cost[first].mean()), int(done.sum())


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _measure(path: str, num_envs: int, batches: int, seeds: int | None) -> list[list[str]]:
    import jax

    from mcpo_jax.algo import update as upd
    from mcpo_jax.algo.rollout import first_episodes, reset_envs
    from mcpo_jax.runner.folder import load_run
    from mcpo_jax.runner.spec import run_env

    run = load_run(path)
    max_steps = getattr(run.env, "max_steps", None)
    if max_steps is None:
        raise ValueError(f"{path}: its env has no time limit (env.max_steps), so no batch is episode-aligned")
    config = run.config.replace(num_envs=num_envs, num_steps=int(max_steps))
    _, env_params, static = run_env(config, run.env_name, run.spec["env_overrides"])
    per_step = config.cost_limit is not None

    @jax.jit
    def batch(params, key):
        k_reset, k_roll = jax.random.split(key)
        carry = reset_envs(static.env, env_params, k_reset, num_envs)
        _, _, stats = upd.collect(static, params, carry, env_params, k_roll)
        cost = stats.cost if per_step else (stats.unsafe & stats.done).astype(np.float32)
        return stats.done, first_episodes(stats).done, cost

    rows = []
    for s in range(run.seeds if seeds is None else min(seeds, run.seeds)):
        params = jax.tree_util.tree_map(lambda a, s=s: a[s], run.params["policy"])
        every, first, diffs, n = [], [], [], 0
        for b in range(batches):
            done, first_done, cost = (np.asarray(x) for x in jax.device_get(batch(params,
                                                                                  jax.random.PRNGKey(10_000 + b))))
            e, f, k = estimates(done.astype(bool), first_done.astype(bool), cost.astype(np.float64))
            every.append(e), first.append(f), diffs.append(e - f)
            n += k
        se = np.std(diffs, ddof=1) / np.sqrt(batches) if batches > 1 else float("nan")
        rows.append([path, str(s), f"{np.mean(every):.3f}", f"{np.mean(first):.3f}",
                     f"{np.mean(diffs):+.3f} ({se:.3f})", f"{n} ({num_envs * batches} first)"])
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run folders (e.g. results/locomotion/hopper/mcpo)")
    parser.add_argument("--num-envs", type=_positive, default=32, help="envs per batch (default 32)")
    parser.add_argument("--batches", type=_positive, default=8, help="batches per seed (default 8)")
    parser.add_argument("--seeds", type=_positive, default=None, help="the first seeds only (default all)")
    args = parser.parse_args(argv)
    rows = [row for path in args.runs for row in _measure(path, args.num_envs, args.batches, args.seeds)]
    print("\n".join(markdown_table(COLUMNS, rows)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
