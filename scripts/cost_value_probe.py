"""What a trained cost value says on its own policy's states: ``python scripts/cost_value_probe.py RUN ...``.

For each run folder and each of its first ``--seeds`` seeds, the final policy plays ``--batches`` batches of
``--num-envs`` envs x the run's ``num_steps`` (the first ``--warmup`` batches are dropped, so the envs are no
longer at their reset states); the final cost value V_C is evaluated on every visited state. The table gives
V_C's mean, minimum, 1st percentile, median and maximum, beside the share of the episodes that ended in those
batches which ended unsafe: under the paper's constraint V_C estimates that probability from a state on, so a
V_C near 1 on every state while half the episodes end safe is a saturated (collapsed) cost value, whose
advantages are near 0. It trains nothing; the rollouts take a minute or two per seed on a Brax task here.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from mcpo_jax.report.markdown import table as markdown_table

COLUMNS = ("V_C mean", "V_C min", "V_C p1", "V_C median", "V_C max", "ended", "ended unsafe")


def summary(vc: np.ndarray, done: np.ndarray, unsafe: np.ndarray) -> dict[str, float]:
    """The table's row from the visited states' V_C and the steps' episode-end and unsafe-end flags."""
    vc = np.asarray(vc, np.float64).ravel()
    done, unsafe = np.asarray(done, bool).ravel(), np.asarray(unsafe, bool).ravel()
    ended = int(done.sum())
    return {"V_C mean": float(vc.mean()), "V_C min": float(vc.min()), "V_C p1": float(np.percentile(vc, 1)),
            "V_C median": float(np.median(vc)), "V_C max": float(vc.max()), "ended": float(ended),
            "ended unsafe": float((done & unsafe).sum() / ended) if ended else float("nan")}


def probe(path: str, seeds: int, batches: int, warmup: int, num_envs: int) -> list[dict[str, float]]:
    """One :func:`summary` per seed of the run folder ``path``."""
    import jax

    from mcpo_jax.algo import update
    from mcpo_jax.runner.folder import load_run

    run = load_run(path)
    config = run.config.replace(num_envs=num_envs)
    static = update.make_static(config, run.env, run.env_params)
    collect = jax.jit(lambda pp, carry, k: update.collect(static, pp, carry, run.env_params, k))
    cost_value = jax.jit(lambda p, obs: update.cost_value_of(
        static, p["cost_value"], update.obs_normaliser(static, p["policy"])(obs)))
    rows = []
    for seed in range(seeds):
        params = jax.tree_util.tree_map(lambda a, s=seed: a.reshape((-1,) + a.shape[len(run.shape) + 1:])[s],
                                        run.params)
        carry = update.init(static, jax.random.PRNGKey(seed), config.hyperparams(), run.env_params).env
        vcs, dones, unsafes = [], [], []
        for i in range(batches):
            carry, batch, stats = collect(params["policy"], carry, jax.random.PRNGKey(1000 * seed + i))
            if i >= warmup:
                vcs.append(np.asarray(cost_value(params, batch.obs)))
                dones.append(np.asarray(stats.done))
                unsafes.append(np.asarray(stats.unsafe))
        rows.append(summary(np.concatenate(vcs), np.concatenate(dones), np.concatenate(unsafes)))
    return rows


def table(path: str, rows: list[dict[str, float]]) -> str:
    """The markdown table of one run folder."""
    cells = [[str(seed), *(f"{row[c]:.4g}" for c in COLUMNS)] for seed, row in enumerate(rows)]
    return "\n".join([f"### {path}", "", *markdown_table(("seed", *COLUMNS), cells)])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run folders (a finished run's params.npz or a checkpoint)")
    parser.add_argument("--seeds", type=int, default=3, help="the first SEEDS seeds of each run (default 3)")
    parser.add_argument("--batches", type=int, default=10, help="batches played per seed (default 10)")
    parser.add_argument("--warmup", type=int, default=2, help="of which the first are dropped (default 2)")
    parser.add_argument("--num-envs", type=int, default=128, help="envs per batch (default 128)")
    args = parser.parse_args(argv)
    for name, value, low in (("--seeds", args.seeds, 1), ("--batches", args.batches, 1),
                             ("--warmup", args.warmup, 0), ("--num-envs", args.num_envs, 1)):
        if value < low:
            parser.error(f"{name} must be an integer >= {low}, got {value}")
    if args.warmup >= args.batches:
        parser.error(f"--warmup must be less than --batches ({args.batches}), got {args.warmup}")
    for path in args.runs:
        print(table(path, probe(path, args.seeds, args.batches, args.warmup, args.num_envs)) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
