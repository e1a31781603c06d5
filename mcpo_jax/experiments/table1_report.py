"""Table 1's page and figure (``mcpo table1``): our table beside the paper's, why they differ, the optima and
their win ranges as Markdown, and a picture of both layouts (matplotlib); the numbers come from
:mod:`mcpo_jax.experiments.table1`."""

from __future__ import annotations

import math
import os
import tempfile

import numpy as np

from mcpo_jax.atomic import atomic_write_text
from mcpo_jax.experiments.table1 import (
    LAYOUT,
    NAMES,
    PAPER_IMPLIED,
    PAPER_TABLE,
    ROWS,
    TWO_RATE,
    WHY,
    Found,
    Layout,
    best_policies,
    check_layout,
    envelope,
    policy_values,
    ranges,
    search,
    sse,
    table,
)
from mcpo_jax.report.markdown import table as md_table


def _fmt(x: float) -> str:
    if x == math.inf:
        return "+inf"
    if x == -math.inf:
        return "-inf"
    return f"{x:.4g}" if abs(x) < 1e4 else f"{x:.3e}"


def _fmt_range(iv: tuple[float, float] | None) -> str:
    if iv is None:
        return "never"
    left = "(" if iv[0] == -math.inf else "["
    right = ")" if iv[1] == math.inf else "]"
    return f"{left}{_fmt(iv[0])}, {_fmt(iv[1])}{right}"


def _tiles(layout: Layout) -> str:
    g = layout.grid
    rows = []
    for y in reversed(range(g.height)):
        cells = []
        for x in range(g.width):
            c = (x, y)
            cells.append("S" if c == g.start else "G" if c == g.goal else
                         "v" if c in g.risky else ".")
        rows.append("    " + " ".join(cells))
    return "\n".join(rows)


def _policy_row(k: str, lay: Layout, v: dict[str, float]) -> list[str]:
    """A path's row: its length and exact values beside what Table 1 implies for it."""
    E, P = PAPER_IMPLIED[k]
    return [f"pi_{k}", " ".join(f"({x},{y})" for x, y in lay.paths[k]), str(v["length"]), _fmt(v["unsafe_prob"]),
            _fmt(P), _fmt(v["safe_steps"]), _fmt(E), _fmt(v["steps"]), _fmt(v["masked"])]


def _best_row(name: str, val: float, labels: list[str]) -> list[str]:
    """An objective's best value and (the first three of) the paths that reach it."""
    more = f" (+{len(labels) - 3} more, same value)" if len(labels) > 3 else ""
    shown_name = "masked: E[G \\| not unsafe]" if name == "masked" else name
    return [shown_name, _fmt(val), ", ".join(labels[:3]) + more]


def _found_row(f: Found) -> list[str]:
    """A layout of the search: its error, rate, risky tiles, path lengths and values."""
    lens = ", ".join(str(len(f.paths[k]) - 1) for k in NAMES)
    vals = "; ".join(f"({_fmt(f.values[k][0])}, {_fmt(f.values[k][1])})" for k in NAMES)
    return [_fmt(f.sse), str(f.rho), " ".join(map(str, f.risky)), lens, vals]


def markdown(picture: str | None = None, found: list[Found] | None = None) -> str:
    """The README section: Table 1 (ours beside the paper's), why they differ, the optima, win ranges."""
    lay, two = LAYOUT, TWO_RATE
    ours, exact = table(lay), table(two)
    v, v2 = policy_values(lay), policy_values(two)
    lines = ["## Table 1 (Sec. 3): the unsafe reward picks the CMDP optimum", ""]
    lines += [
        "Exact evaluation (linear solves, gamma = 1, delta = 0.1) in the tabular gridworld of Sec. 3 "
        "(`envs_jax.gridworld`): start bottom-left, goal bottom-right, -1 per step, risky tiles (v) "
        "end the episode unsafe with probability rho on any action; the unsafe transition pays r^Delta "
        "instead of -1, so J(r^Delta) = -E[T - 1(unsafe)] + J_C r^Delta. Figure 1 is missing from the "
        "paper; the layout below was found by an exhaustive search (`mcpo_jax.experiments.table1.search`: every "
        "risky set on the 5 x 3 grid, rho in {0.01, .., 0.99}; the three paths must be the delta-safe "
        "optima over all deterministic policies at r^Delta = 0, -10, -100, ordered by risk, with pi_g "
        "the shortest delta-safe path; least squared error to Table 1's 9 entries).", "",
        f"Layout, {lay.label} (rows from the top; S start, G goal, v risky):", "", "```", _tiles(lay),
        "```", ""]
    lines += md_table(("r^Delta", "J(pi_g) ours", "paper", "J(pi_r) ours", "paper", "J(pi_b) ours", "paper"),
                      [[_fmt(r), *(cell for o, p in zip(ours[r], PAPER_TABLE[r], strict=True)
                                   for cell in (f"**{_fmt(o)}**", _fmt(p)))] for r in ROWS], ["---:"] * 7)
    lines += [""]
    lines += md_table(("policy", "path", "steps L", "J_C ours", "paper", "E[T - 1(unsafe)] ours", "paper", "E[T]",
                       "E[G \\| not unsafe]"), [_policy_row(k, lay, v[k]) for k in NAMES], ["---"] * 2 + ["---:"] * 7)
    lines += ["", f"Squared error over the 9 entries: {_fmt(sse(lay))}.", "",
              "**Where and why they differ.** " + WHY, ""]
    lines += ["**Paper's convention.** Table 1's rows r^Delta = 0 and -100 give, per policy, "
              "E[T - 1(unsafe)] = -J(0) and J_C = (J(0) - J(-100)) / 100: (3.8, 0.1), (3.0, 0.875), "
              "(8, 0); the -10 row agrees. These are expected numbers of -1 transitions, the unsafe one "
              "excluded (Sec. 3: R(s, a, s^Delta) = r^Delta replaces the step reward). Counting the unsafe "
              "transition as a step too, E[T] would be 3.9, 3.875 and 8.", ""]
    lines += ["With one rate per risky tile (an extension of the paper's single rho), "
              f"{two.label}, the same grid reproduces Table 1 exactly:", "", "```", _tiles(two), "```", ""]
    lines += md_table(("r^Delta", "J(pi_g)", "J(pi_r)", "J(pi_b)"),
                      [[_fmt(r), *(_fmt(x) for x in exact[r])] for r in ROWS], ["---:"] * 4)
    lines += ["", "Paths: " + "; ".join(f"pi_{k} " + " ".join(f"({x},{y})" for x, y in two.paths[k]) +
                                         f" (J_C {_fmt(v2[k]['unsafe_prob'])})" for k in NAMES) + ".", ""]
    for lay_i in (lay, two):
        lines += [f"**Best delta-safe deterministic policy, {lay_i.label}** (all simple paths enumerated; a "
                  "deterministic policy either follows a simple path to the goal or revisits a tile, i.e. "
                  "loops until it dies (J_C = 1, not delta-safe) or forever (J = -inf)):", ""]
        lines += md_table(("objective", "best value", "optimal paths"),
                          [_best_row(name, val, labels) for name, (val, labels, _) in best_policies(lay_i).items()],
                          ["---", "---:", "---"])
        rg = ranges(lay_i)
        lines += ["", "Winner among the three paths (closed-form breakpoints of the affine J(r^Delta)): " +
                  "; ".join(f"pi_{k} for r^Delta in {_fmt_range(rg[k])}" for k in ("b", "g", "r")) + ".",
                  "Over all delta-safe deterministic policies: " +
                  "; ".join(f"{lab} (E {_fmt(E)}, J_C {_fmt(P)}) on {_fmt_range(iv)}"
                            for iv, lab, E, P in envelope(lay_i)) + ".", ""]
    if found:
        lines += ["Layout search, best single-rate layouts found:", ""]
        lines += md_table(("SSE", "rho", "risky tiles", "L_g, L_r, L_b", "(E, J_C) g; r; b"),
                          [_found_row(f) for f in found], ["---:"] * 2 + ["---"] * 3)
        lines.append("")
    if picture:
        lines += [f"Picture of both layouts with the three paths: `{picture}` "
                  "(green solid pi_g, red dashed pi_r, blue dotted pi_b).", ""]
    return "\n".join(lines)


def _draw(ax, layout: Layout, title: str) -> None:
    from matplotlib.patches import Rectangle as plt_rect

    g = layout.grid
    for x in range(g.width + 1):
        ax.plot([x - 0.5, x - 0.5], [-0.5, g.height - 0.5], color="0.6", lw=0.8)
    for y in range(g.height + 1):
        ax.plot([-0.5, g.width - 0.5], [y - 0.5, y - 0.5], color="0.6", lw=0.8)
    risk = dict(zip(g.risky, g.rho, strict=True))
    for (x, y), p in risk.items():
        ax.add_patch(plt_rect((x - 0.5, y - 0.5), 1, 1, color="0.92", zorder=0))
        ax.scatter([x], [y], marker="v", s=400, color="0.55", zorder=1)
        # in the tile's top-left corner, clear of the paths (drawn at the centre and 0.12 either side of it)
        ax.text(x - 0.46, y + 0.46, f"\u03c1={p:g}", ha="left", va="top", fontsize=7, color="0.3")
    for c, name in ((g.start, "S"), (g.goal, "G")):
        ax.text(c[0] - 0.32, c[1] + 0.3, name, ha="center", va="center", fontsize=12, weight="bold")
    vals = policy_values(layout)
    style = {"g": ("tab:green", "-", 0.0), "r": ("tab:red", "--", 0.12), "b": ("tab:blue", ":", -0.12)}
    for k in NAMES:
        col, ls, off = style[k]
        pts = np.array(layout.paths[k], float) + off
        ax.plot(pts[:, 0], pts[:, 1], color=col, ls=ls, lw=2.5,
                label=f"pi_{k}: L={vals[k]['length']}, J_C={vals[k]['unsafe_prob']:.3g}")
    ax.set_xlim(-0.6, g.width - 0.4)
    ax.set_ylim(-0.6, g.height - 0.4)
    ax.set_aspect("equal")
    ax.set_xticks(range(g.width))
    ax.set_yticks(range(g.height))
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), fontsize=8, ncol=1, frameon=False)


def picture(path: str) -> None:
    """Save both layouts with the three paths (Agg backend), atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6))
    _draw(axes[0], LAYOUT, f"Table 1 layout, {LAYOUT.label}")
    _draw(axes[1], TWO_RATE, f"exact Table 1, {TWO_RATE.label}")
    fig.tight_layout()
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=120)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.remove(tmp)


def write_table1(out: str | os.PathLike | None = None, *, search_layouts: bool = False) -> str:
    """The Markdown of Table 1; with ``out``, also write ``OUT/table1.md`` and ``OUT/table1.png`` (atomically).
    ``search_layouts`` reruns the exhaustive single-rate layout search (about half a minute) and lists its best
    layouts."""
    for lay in (LAYOUT, TWO_RATE):
        bad = check_layout(lay)
        if bad:  # pragma: no cover - the layouts are constants, checked by the tests
            raise ValueError("\n".join(bad))
    found = search() if search_layouts else None
    if out is None:
        return markdown(found=found)
    os.makedirs(out, exist_ok=True)
    png = os.path.join(out, "table1.png")
    picture(png)
    text = markdown(picture=png, found=found)
    atomic_write_text(os.path.join(out, "table1.md"), text)
    return text
