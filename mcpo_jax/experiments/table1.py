"""Table 1 of the paper (Sec. 3, Figure 1): how the unsafe reward r^Delta picks the CMDP optimum; the data
and the layout search (the page and figure: :mod:`mcpo_jax.experiments.table1_report`).

The paper's Figure 1 is missing, so the layout is designed here. Everything is computed exactly with
:mod:`envs_jax.gridworld` (linear solves / closed forms, gamma = 1, delta = 0.1).

Convention. With ``R(s, a, s^Delta) = r^Delta`` in place of the step reward -1 (Sec. 3), every policy has
``J(r^Delta) = -E[T - 1(unsafe)] + J_C * r^Delta``: affine in r^Delta, where ``E[T - 1(unsafe)]`` counts the
transitions that pay -1 (the unsafe transition excluded) and ``J_C = P(unsafe)`` (Eq. 3). The rows
``r^Delta = 0`` and ``-100`` of Table 1 fix both numbers of each policy, and the ``-10`` row checks them:
``(E, P) = (3.8, 0.1), (3.0, 0.875), (8, 0)`` for pi_g, pi_r, pi_b. (Counting the unsafe transition as a
step too would give ``E[T] = 3.9, 3.875, 8``; both readings have integer path realizations, so only the
paper's text decides; we follow the text.)

One rate cannot reproduce Table 1 (shown in :data:`WHY`): ``P_g = 1 - q^a = 0.1`` and
``P_r = 1 - q^b = 0.875`` with ``q = 1 - rho`` need ``0.9^b = 0.125^a``, i.e.
``3^(2b) 2^(3a) = 2^b 5^b``, impossible for integers ``a, b >= 1``. More strongly, for pi_r to beat
pi_g at r^Delta = 0 its expected number of safe steps must be below ``E_g``; a path whose m risky tiles
are entered after at least 1, 2, .., m moves has ``E >= sum_{j=0}^{m} q^j = (1 - q (1 - P_r)) / rho``,
so ``rho > P_r / (E_g - 1 + P_r) = 0.238`` for the paper's ``E_g = 3.8, P_r = 0.875``, while
``P_g >= rho`` (pi_g has at least one risky tile, as P_g > P_b). With one rate per risky tile (two
rates: 0.1 on pi_g's tile, 0.5 on pi_r's three) Table 1 is reproduced exactly (:data:`TWO_RATE`): one
realization consistent with every entry, not a claim about what the missing figure showed.

The single-rate layout (:data:`LAYOUT`) is the result of :func:`search`: every risky set on the 5 x 3 grid
(start bottom-left, goal bottom-right; 2^13 sets) and ``rho in {0.01, .., 0.99}``; for each, pi_r, pi_g
and pi_b are the delta-safe optima over all deterministic policies (= simple paths, see
:mod:`envs_jax.gridworld`) at r^Delta = 0, -10 and -100 (Table 1's winners), it must hold that
``J_C(pi_b) < J_C(pi_g) < J_C(pi_r) <= 1 - delta`` and that pi_g is the masked optimum (the shortest
delta-safe path, Sec. 3's pi*); among those the layout minimizes the squared error over the 9 entries of
Table 1 (ties: fewest risky tiles, then the lowest rho).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from envs_jax.gridworld import (
    GridWorld,
    best_paths,
    evaluate,
    evaluate_path,
    make_gridworld,
    path_policy,
    simple_paths,
    win_ranges,
)

DELTA = 0.1
ROWS = (0.0, -100.0, -10.0)  # Table 1's r^Delta, in the paper's order
NAMES = ("g", "r", "b")
#: Table 1 as printed: r^Delta -> (J(pi_g), J(pi_r), J(pi_b)).
PAPER_TABLE = {0.0: (-3.8, -3.0, -8.0), -100.0: (-13.8, -90.5, -8.0), -10.0: (-4.8, -11.75, -8.0)}
#: (E[T - 1(unsafe)], J_C) implied by Table 1 (rows 0 and -100; row -10 agrees).
PAPER_IMPLIED = {"g": (3.8, 0.1), "r": (3.0, 0.875), "b": (8.0, 0.0)}

Path = tuple[tuple[int, int], ...]


@dataclass(frozen=True)
class Layout:
    """A grid and the three paths of Figure 1."""

    grid: GridWorld
    paths: dict[str, Path]
    label: str


_G: Path = ((0, 0), (1, 0), (2, 0), (3, 0), (4, 0))

#: The single-rate layout found by :func:`search` (rho = 0.3).
LAYOUT = Layout(
    make_gridworld(5, 3, risky=[(0, 1), (0, 2), (1, 2), (3, 0), (3, 1)], rho=0.3),
    {"g": _G,
     "r": ((0, 0), (0, 1), (0, 2), (1, 2), (1, 1), (2, 1), (3, 1), (3, 0), (4, 0)),
     "b": ((0, 0), (1, 0), (2, 0), (2, 1), (2, 2), (3, 2), (4, 2), (4, 1), (4, 0))},
    "one rate (rho = 0.3)")

#: Two rates (an extension of the paper's single rho) reproduce Table 1 exactly.
TWO_RATE = Layout(
    make_gridworld(5, 3, risky=[(2, 0), (1, 1), (2, 1), (3, 1)], rho=[0.1, 0.5, 0.5, 0.5]),
    {"g": _G,
     "r": ((0, 0), (0, 1), (1, 1), (2, 1), (3, 1), (4, 1), (4, 0)),
     "b": ((0, 0), (0, 1), (0, 2), (1, 2), (2, 2), (3, 2), (4, 2), (4, 1), (4, 0))},
    "two rates (0.1 on (2,0); 0.5 on (1,1), (2,1), (3,1))")

WHY = (
    "One risk rate cannot give Table 1. (i) Exactly: P_g = 1 - (1 - rho)^a = 0.1 and P_r = 1 - (1 - rho)^b "
    "= 0.875 need 0.9^b = 0.125^a, i.e. 3^(2b) 2^(3a) = 2^b 5^b, impossible for integers a, b >= 1. "
    "(ii) Approximately: pi_r wins at r = 0 only if its expected number of safe steps is below E_g; with "
    "its m risky tiles entered after at least 1, 2, .., m moves, E_r >= sum_{j=0..m} (1 - rho)^j = "
    "(1 - (1 - rho)(1 - P_r)) / rho, so rho > P_r / (E_g - 1 + P_r) = 0.238 for E_g = 3.8, P_r = 0.875, "
    "and then P_g >= rho > 0.238 instead of 0.1 (pi_g needs at least one risky tile since P_g > P_b). "
    "On the 5 x 3 grid the best single rate is 0.3: pi_g's risk is 0.3, so J(pi_g) at -100 is -33.7 "
    "instead of -13.8 (almost all of the error), and pi_r (P = 0.832, E = 3.63) reaches 5 risky tiles "
    "in an 8-step path so as to die early. Two rates (0.1 on pi_g's tile, 0.5 on pi_r's three) "
    "reproduce every entry exactly.")


def policy_values(layout: Layout) -> dict[str, dict[str, float]]:
    """Exact (linear-solve) evaluation of the three paths: J_C, E[T], E[T - 1(unsafe)], masked return."""
    out = {}
    for k, p in layout.paths.items():
        ev = evaluate(layout.grid, path_policy(layout.grid, p))
        closed = evaluate_path(layout.grid, p)
        assert math.isclose(ev.unsafe_prob, closed.unsafe_prob, abs_tol=1e-12)
        assert math.isclose(ev.expected_safe_steps, closed.expected_safe_steps, abs_tol=1e-9)
        out[k] = {"length": len(p) - 1, "unsafe_prob": ev.unsafe_prob, "steps": ev.expected_steps,
                  "safe_steps": ev.expected_safe_steps, "masked": ev.masked_return}
    return out


def table(layout: Layout, rows: Sequence[float] = ROWS) -> dict[float, tuple[float, float, float]]:
    """``r^Delta -> (J(pi_g), J(pi_r), J(pi_b))``."""
    vals = policy_values(layout)
    return {r: tuple(-vals[k]["safe_steps"] + vals[k]["unsafe_prob"] * r for k in NAMES) for r in rows}


def check_layout(layout: Layout, tuned: float = -10.0) -> list[str]:
    """Table 1's requirements; returns the list of violations (empty when the layout is valid)."""
    v = policy_values(layout)
    bad = []
    pb, pg, pr = (v[k]["unsafe_prob"] for k in "bgr")
    if not pb < pg < pr <= 1 - DELTA + 1e-12:
        bad.append(f"risk order J_C(b) < J_C(g) < J_C(r) <= {1 - DELTA} fails: {pb}, {pg}, {pr}")
    for r, want in ((0.0, "r"), (tuned, "g"), (-100.0, "b")):
        J = {k: -v[k]["safe_steps"] + v[k]["unsafe_prob"] * r for k in NAMES}
        if max(J, key=J.get) != want:
            bad.append(f"at r = {r} pi_{want} is not the best of the three: {J}")
    return bad


def label_of(layout: Layout, path: Sequence[tuple[int, int]]) -> str:
    for k, p in layout.paths.items():
        if tuple(path) == p:
            return f"pi_{k}"
    return "->".join(f"({x},{y})" for x, y in path)


def best_policies(layout: Layout) -> dict[str, tuple[float, list[str], list[Path]]]:
    """Delta-safe optimum over all deterministic policies (simple paths) for r^Delta = 0, -10, -100 and the
    masked objective: ``name -> (value, labels of the optimal paths, the paths)``."""
    paths = simple_paths(layout.grid)
    out = {}
    for name, r, masked in (("r = 0", 0.0, False), ("r = -10", -10.0, False), ("r = -100", -100.0, False),
                            ("masked", None, True)):
        val, arg = best_paths(layout.grid, DELTA, r, masked=masked, paths=paths)
        # Named paths first, then the others with the same value.
        arg = sorted(arg, key=lambda p: (not label_of(layout, p).startswith("pi_"), p))
        out[name] = (val, [label_of(layout, p) for p in arg], arg)
    return out


def ranges(layout: Layout) -> dict[str, tuple[float, float] | None]:
    """Closed-form r^Delta intervals in which each of the three paths is the best of the three."""
    v = policy_values(layout)
    return win_ranges({k: (-v[k]["safe_steps"], v[k]["unsafe_prob"]) for k in NAMES})


def envelope(layout: Layout) -> list[tuple[tuple[float, float], str, float, float]]:
    """Over all delta-safe simple paths: the r^Delta intervals and the optimal (E, P) profile in each,
    ``[(interval, label, E[T - 1(unsafe)], J_C)]`` from the lowest r^Delta up."""
    prof: dict[tuple[float, float], Path] = {}
    for p in simple_paths(layout.grid):
        ev = evaluate_path(layout.grid, p)
        if ev.is_safe(DELTA):
            key = (round(ev.expected_safe_steps, 12), round(ev.unsafe_prob, 12))
            if key not in prof or label_of(layout, p).startswith("pi_"):
                prof[key] = tuple(p)
    lines = {key: (-key[0], key[1]) for key in prof}
    won = [(iv, key) for key, iv in win_ranges(lines).items() if iv is not None and iv[0] < iv[1]]
    won.sort(key=lambda t: t[0][0])
    return [(iv, label_of(layout, prof[key]), key[0], key[1]) for iv, key in won]


# ----------------------------------------------------------------------------------------------
# Layout search (single rate).


@dataclass(frozen=True)
class Found:
    sse: float
    rho: float
    risky: tuple[tuple[int, int], ...]
    paths: dict[str, Path]
    values: dict[str, tuple[float, float]]  # name -> (E[T - 1(unsafe)], J_C)


def search(width: int = 5, height: int = 3, rhos: Sequence[float] | None = None, tuned: float = -10.0,
           top: int = 5, chunk: int = 256) -> list[Found]:
    """Exhaustive single-rate layout search (module docstring), vectorized over risky sets in chunks.

    For a path with risky tiles at positions ``k_1 < .. < k_m`` (moves made before entering them) and
    length L: ``E = sum_j rho q^(j-1) k_j + q^m L``, ``P = 1 - q^m``. Returns the ``top`` feasible
    layouts, best first."""
    rhos = np.round(np.arange(0.01, 1.0, 0.01), 2) if rhos is None else np.asarray(rhos, float)
    base = make_gridworld(width, height)
    paths = simple_paths(base)
    free = [c for c in itertools.product(range(width), range(height)) if c not in (base.start, base.goal)]
    fidx = {c: i for i, c in enumerate(free)}
    n_p, n_f = len(paths), len(free)
    L = np.array([len(p) - 1 for p in paths], float)
    pos = np.full((n_p, n_f), -1)
    for i, p in enumerate(paths):
        for k, c in enumerate(p[:-1]):
            if c in fidx:
                pos[i, fidx[c]] = k
    q = 1.0 - rhos
    coef = rhos[:, None] * q[:, None] ** np.arange(n_f)[None, :]  # [nr, j]
    target = {k: np.array([-E + P * r for r in ROWS]) for k, (E, P) in PAPER_IMPLIED.items()}
    rows = np.array(ROWS)
    cands: list[tuple[float, int, float, int, int, int, int]] = []
    for start in range(1, 1 << n_f, chunk):
        masks = np.arange(start, min(start + chunk, 1 << n_f))
        sel = ((masks[:, None] >> np.arange(n_f)[None, :]) & 1).astype(bool)  # [B, f]
        on = sel[:, None, :] & (pos[None] >= 0)  # [B, p, f]
        ks = np.sort(np.where(on, pos[None], n_f + 10**6), axis=-1)
        m = on.sum(-1)  # [B, p]
        ks = np.where(np.arange(n_f)[None, None, :] < m[..., None], ks, 0)
        E = np.einsum("rj,bpj->brp", coef, ks) + q[None, :, None] ** m[:, None, :] * L
        P = 1.0 - q[None, :, None] ** m[:, None, :]
        safe = P <= 1.0 - DELTA + 1e-12
        pick = {k: np.argmax(np.where(safe, -E + P * r, -np.inf), axis=-1) for k, r in
                (("r", 0.0), ("g", tuned), ("b", -100.0))}
        Lmin = np.where(safe, L, np.inf).min(-1)

        def at(arr, idx):
            return np.take_along_axis(arr, idx[..., None], -1)[..., 0]

        Pk = {k: at(P, pick[k]) for k in NAMES}
        Ek = {k: at(E, pick[k]) for k in NAMES}
        ok = (safe.any(-1) & (Pk["b"] < Pk["g"] - 1e-12) & (Pk["g"] < Pk["r"] - 1e-12)
              & (L[pick["g"]] == Lmin))
        sse = sum((((-Ek[k][..., None] + Pk[k][..., None] * rows) - target[k]) ** 2).sum(-1) for k in NAMES)
        for bi, ri in zip(*np.nonzero(ok), strict=True):
            cands.append((float(sse[bi, ri]), int(sel[bi].sum()), float(rhos[ri]), int(masks[bi]),
                          int(pick["g"][bi, ri]), int(pick["r"][bi, ri]), int(pick["b"][bi, ri])))
    cands.sort(key=lambda c: (round(c[0], 9), c[1], c[2], c[3]))
    out: list[Found] = []
    for sse_v, _, rho, mask, ig, ir, ib in cands[:top]:
        risky = tuple(free[j] for j in range(n_f) if (mask >> j) & 1)
        grid = make_gridworld(width, height, risky=risky, rho=rho)
        chosen = {"g": paths[ig], "r": paths[ir], "b": paths[ib]}
        values = {}
        for k, p in chosen.items():
            ev = evaluate_path(grid, p)
            values[k] = (ev.expected_safe_steps, ev.unsafe_prob)
        out.append(Found(sse_v, rho, risky, chosen, values))
    return out


def sse(layout: Layout) -> float:
    """Squared error over the 9 entries of Table 1."""
    ours = table(layout)
    return float(sum((a - b) ** 2 for r in ROWS for a, b in zip(ours[r], PAPER_TABLE[r], strict=True)))
