"""What a training run does block by block: ``python scripts/late_rise.py results/locomotion/hopper/mcpo ...``.

For each run folder (its ``metrics.json``, ``[seeds, iterations]`` per metric) one table of 50-iteration blocks,
each the mean over seeds and iterations: the fall probability (``unsafe_prob``), the share of iterations in each
case of the CPO step (``optim_case`` 0: no feasible point, the recovery step of Eq. 12; 1: feasible, the
constraint active), the share of accepted line searches, the KL of the step taken, the step fraction, the policy
entropy, the cost value's loss and the episode length; then the final values (each seed's mean over its last
``--final`` iterations, NaN skipped; mean ± std over seeds) of the fall probability and the return. It reads only
the files: nothing is trained.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mcpo_jax.experiments.claims import mean_std
from mcpo_jax.experiments.stored import final_values
from mcpo_jax.report.markdown import table as markdown_table

COLUMNS = ("fall", "case 0", "case 1", "accepted", "kl", "step_frac", "entropy", "cost value loss", "length")


def blocks(metrics: dict[str, list], size: int = 50) -> list[tuple[int, int, dict[str, float]]]:
    """``(first, end, values)`` per block of ``size`` iterations (the last may be shorter)."""
    a = {k: np.asarray(v, np.float64) for k, v in metrics.items()}
    n = a["unsafe_prob"].shape[1]
    out = []
    for b in range(0, n, size):
        sl = slice(b, min(b + size, n))
        case = a["optim_case"][:, sl]
        mean = lambda k, sl=sl: float(np.nanmean(a[k][:, sl]))  # noqa: E731 - a table's columns
        out.append((b, min(b + size, n), {
            "fall": mean("unsafe_prob"), "case 0": float(np.mean(case == 0)), "case 1": float(np.mean(case == 1)),
            "accepted": mean("accepted"), "kl": mean("kl"), "step_frac": mean("step_frac"),
            "entropy": mean("entropy"), "cost value loss": mean("cost_value_loss"),
            "length": mean("episode_length")}))
    return out


def final(metrics: dict[str, list], window: int = 10) -> dict[str, list[float]]:
    """Each seed's mean over its last ``window`` iterations of the fall probability and the return
    (``stored.final_values``, the experiments' own final rule)."""
    return final_values({k: np.asarray(v, np.float64) for k, v in metrics.items()}, window=window,
                        names=("unsafe_prob", "return"))


def _ms(values: list[float]) -> str:
    return "{:.3f} ± {:.3f}".format(*mean_std(values))


def table(run: Path, size: int = 50, window: int = 10) -> str:
    """The markdown table of one run folder, and its final values."""
    metrics = json.loads((run / "metrics.json").read_text())
    rows = blocks(metrics, size)
    cells = [[f"{b}-{e}", f"{v['fall']:.3f}", f"{v['case 0']:.2f}", f"{v['case 1']:.2f}", f"{v['accepted']:.2f}",
              f"{v['kl']:.4f}", f"{v['step_frac']:.2f}", f"{v['entropy']:.2f}", f"{v['cost value loss']:.1e}",
              f"{v['length']:.0f}"] for b, e, v in rows]
    lines = [f"`{run}`", "", *markdown_table(("iterations", *COLUMNS), cells)]
    f = final(metrics, window)
    lines += ["", f"Final (last {window} iterations): fall {_ms(f['unsafe_prob'])} (per seed "
              + ", ".join(f"{x:.3f}" for x in f["unsafe_prob"]) + f"), return {_ms(f['return'])}"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run folders (each with metrics.json)")
    p.add_argument("--block", type=int, default=50, help="iterations per block (default 50)")
    p.add_argument("--final", type=int, default=10, help="the final window in iterations (default 10)")
    args = p.parse_args(argv)
    for run in args.runs:
        if not (run / "metrics.json").exists():
            p.error(f"{run} has no metrics.json (a finished run folder is needed)")
    for name, value in (("--block", args.block), ("--final", args.final)):
        if value < 1:
            p.error(f"{name} must be an integer >= 1, got {value}")
    print("\n\n".join(table(r, args.block, args.final) for r in args.runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
