"""How well a trained reward value fits its own policy's returns: ``python scripts/value_probe.py RUN ...``.

For each run folder and each of its first ``--seeds`` seeds, the final policy plays ``--num-envs`` fresh
episodes for ``--steps`` steps (sampled actions, as in training); the final reward value model (CPO's value
head, or MCPO's heads summed by Eq. 15/17 with the stored output normaliser) is evaluated on every visited
state and set against the Monte Carlo return of that state under the value's own target: the discounted
reward to the episode's end, without the unsafe step's reward for MCPO (Eq. 16 masks it; with unsafe reward 0
it is the falling step's task reward). A state counts when its return is known to within gamma^H (H =
``--horizon``, by default the H with gamma^H = 0.01): its episode ended unsafe in the batch, or goes on for
at least H more steps (the value models bootstrap at a time limit, so a return cut there is not theirs).
Columns:

* ``EV``: the explained variance 1 - Var(G - V) / Var(G) of the summed value V against the return G;
* ``bias``: mean(V - G), and ``abs(V-G)``: its mean absolute error; ``G``: the mean return;
* ``surv``: the same on the states that go on for ``--horizon`` steps without an end (MCPO's heads are fitted
  only while the episode runs, Eq. 16, so its value is the return given no unsafe end: on these states its
  target and the return agree);
* ``falls``: the share of the ended episodes that ended unsafe;
* MCPO only, per head group: ``EV r`` of the reward heads k < n against the rewards r_{t+k} they regress
  (pooled over heads and states, masked as Eq. 16), and ``EV boot`` of the bootstrap head against the return
  G_{t+n} it stands for, on the states t+n that go on ``--horizon`` steps.

It trains nothing: a minute or two per run folder on a Brax task here.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from mcpo_jax.report.markdown import table as markdown_table

COLUMNS = ("EV", "bias", "abs(V-G)", "G", "EV surv", "bias surv", "G surv", "EV r", "EV boot", "falls", "states")


def masked_returns(reward: np.ndarray, done: np.ndarray, unsafe: np.ndarray, gamma: float, mask_unsafe: bool
                   ) -> np.ndarray:
    """``G[t, i]``: the discounted reward from step t to its episode's end (the batch's end for a running one);
    the unsafe step's own reward left out when ``mask_unsafe`` (MCPO's target, Eq. 16). A plain NumPy loop."""
    g = np.zeros_like(reward, dtype=np.float64)
    acc = np.zeros(reward.shape[1])
    for t in range(reward.shape[0] - 1, -1, -1):
        r = np.where(mask_unsafe & unsafe[t], 0.0, reward[t])
        acc = r + gamma * np.where(done[t], 0.0, acc)
        g[t] = acc
    return g


def known(done: np.ndarray, unsafe: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """``(known, survives)``: states whose return is known (the episode ends unsafe within the batch, or at
    least ``horizon`` steps are observed after t before its end: a time-limit end or the batch's cut) and, of
    those, the states with no end within ``horizon`` steps."""
    steps = done.shape[0]
    ok = np.zeros(done.shape, bool)
    survives = np.zeros(done.shape, bool)
    for i in range(done.shape[1]):
        end, end_unsafe = steps, False  # the first end at or after t
        for t in range(steps - 1, -1, -1):
            if done[t, i]:
                end, end_unsafe = t, bool(unsafe[t, i])
            survives[t, i] = end - t >= horizon
            ok[t, i] = end_unsafe or survives[t, i]
    return ok, survives


def explained_variance(pred: np.ndarray, target: np.ndarray) -> float:
    var = float(np.var(target))
    return float(1.0 - np.var(target - pred) / var) if var > 0 else float("nan")


def probe(path: str, seeds: int, num_envs: int, steps: int, horizon: int | None) -> list[dict[str, float]]:
    """One row of :data:`COLUMNS` per seed of the run folder ``path``."""
    import jax
    import jax.numpy as jnp

    from mcpo_jax.algo import update
    from mcpo_jax.algo.networks import OutputNorm
    from mcpo_jax.runner.folder import load_run

    run = load_run(path)
    config = run.config.replace(num_envs=num_envs, num_steps=steps)
    static = update.make_static(config, run.env, run.env_params)
    ckpt = np.load(Path(path) / "checkpoint.npz")
    heads = static.reward.outputs > 1
    gamma = float(config.gamma)
    horizon = horizon or math.ceil(math.log(0.01) / math.log(gamma))
    collect = jax.jit(lambda pp, carry, k: update.collect(static, pp, carry, run.env_params, k))

    @jax.jit
    def values(params, norm, obs):
        x = update.obs_normaliser(static, params["policy"])(obs)
        raw = static.nets.value.apply(params["value"], x.reshape((-1, x.shape[-1])))
        outs = (raw * norm.sigma + norm.mu).reshape(x.shape[:-1] + (-1,))
        return update.reward_value(static, params["value"], norm, x, jnp.float32(gamma)), outs

    rows = []
    for seed in range(seeds):
        params = jax.tree_util.tree_map(lambda a, s=seed: a.reshape((-1,) + a.shape[len(run.shape) + 1:])[s],
                                        run.params)
        norm = OutputNorm(*(jnp.asarray(ckpt[f"state/value_norm/{k}"].reshape(-1, static.reward.outputs)[seed])
                            for k in ("mu", "sigma")))
        carry = update.start_envs(static, run.env_params, jax.random.PRNGKey(10_000 + seed))
        _, batch, _ = collect(params["policy"], carry, jax.random.PRNGKey(20_000 + seed))
        v, outs = (np.asarray(a, np.float64) for a in values(params, norm, batch.obs))
        reward, done, unsafe = (np.asarray(a) for a in (batch.reward, batch.done, batch.unsafe))
        g = masked_returns(reward, done, unsafe, gamma, mask_unsafe=heads)
        ok, surv = known(done, unsafe, horizon)
        row = {"EV": explained_variance(v[ok], g[ok]), "bias": float(np.mean(v[ok] - g[ok])),
               "abs(V-G)": float(np.mean(np.abs(v[ok] - g[ok]))), "G": float(np.mean(g[ok])),
               "EV surv": explained_variance(v[surv], g[surv]), "bias surv": float(np.mean(v[surv] - g[surv])),
               "G surv": float(np.mean(g[surv])), "falls": float(np.mean(done & unsafe) / max(np.mean(done), 1e-9)),
               "EV r": float("nan"), "EV boot": float("nan"), "states": float(ok.sum())}
        if heads:
            row.update(_head_fit(outs, reward, done, unsafe, g, ok, surv, static.reward.outputs - 1))
        rows.append(row)
    return rows


def _head_fit(outs: np.ndarray, reward: np.ndarray, done: np.ndarray, unsafe: np.ndarray, g: np.ndarray,
              ok: np.ndarray, surv: np.ndarray, n: int) -> dict[str, float]:
    """EV of the reward heads (head k at t against ``reward[t+k]`` while the episode runs, unsafe step masked,
    0 after a safe end is not counted) and of the bootstrap head (against ``g[t+n]`` where the episode runs to
    t+n and goes on ``--horizon`` steps more: where its target, the value at t+n, is that return)."""
    steps = reward.shape[0]
    preds, targets, bp, bt = [], [], [], []
    alive = np.ones((steps, done.shape[1]), bool)  # alive[t]: no end at steps t..t+k-1
    for k in range(n + 1):
        if k > 0:
            prev = np.zeros_like(done)
            prev[: steps - k + 1] = done[k - 1:]
            alive &= ~prev
        t_idx = np.arange(steps - k)
        a = alive[: steps - k]
        if k < n:
            use = a & ~unsafe[k:] & ok[: steps - k]
            preds.append(outs[t_idx, :, k][use])
            targets.append(reward[k:][use])
        else:
            use = a & surv[k:] & ok[: steps - k]
            bp.append(outs[t_idx, :, n][use])
            bt.append(g[k:][use])
    return {"EV r": explained_variance(np.concatenate(preds), np.concatenate(targets)),
            "EV boot": explained_variance(np.concatenate(bp), np.concatenate(bt))}


def table(path: str, rows: list[dict[str, float]]) -> str:
    """The markdown table of one run folder, with the mean over seeds."""
    cells = [[str(seed), *(f"{row[c]:.4g}" for c in COLUMNS)] for seed, row in enumerate(rows)]
    cells.append(["mean", *(f"{np.mean([r[c] for r in rows]):.4g}" for c in COLUMNS)])
    return "\n".join([f"### {path}", "", *markdown_table(("seed", *COLUMNS), cells)])


def _count(text: str) -> int:
    """An argparse type: an integer >= 1 (the option's name is in argparse's message)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


#: The counts the probe takes: (flag, default, help).
OPTIONS = (("--seeds", 6, "the first SEEDS seeds of each run (default 6)"),
           ("--num-envs", 32, "fresh episodes per seed (default 32)"),
           ("--steps", 1000, "steps played per env (default 1000)"),
           ("--horizon", None, "steps that make a return known (default: the H with gamma^H = 0.01)"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run folders with checkpoint.npz (its stored output normaliser)")
    for flag, default, text in OPTIONS:
        parser.add_argument(flag, type=_count, default=default, help=text)
    args = parser.parse_args(argv)
    for path in args.runs:
        if not (Path(path) / "checkpoint.npz").exists():
            parser.error(f"{path} has no checkpoint.npz (the output normaliser of the value model)")
    for path in args.runs:
        print(table(path, probe(path, args.seeds, args.num_envs, args.steps, args.horizon)) + "\n", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
