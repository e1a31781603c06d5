"""The tabular risk-embedded gridworld of paper Section 3 (Figure 1, Table 1), with exact evaluation.

A ``width x height`` grid of tiles, one state per tile, plus the unsafe terminal state ``s^Delta``
(Sec. 2.2). Tiles are addressed ``(x, y)``: ``x`` the column from the left (0 .. width-1), ``y`` the row
from the bottom (0 .. height-1); the state index is ``y * width + x``. The start is the bottom-left tile
``(0, 0)`` and the goal the bottom-right tile ``(width - 1, 0)`` unless overridden. Four actions:
``UP`` (y + 1), ``DOWN``, ``LEFT``, ``RIGHT``; a move into a wall leaves the agent where it is.

On a *risky* tile (the grey triangles of Figure 1) every action leads to ``s^Delta`` with probability
``rho`` (one rate for all risky tiles, or one rate per risky tile as an extension); otherwise the move
happens as usual. Other transitions are deterministic. Each transition pays -1 (Sec. 3: ``r(s, a, s') = -1``
for ``s, s'`` not unsafe); the transition into ``s^Delta`` pays ``unsafe_reward`` (``r^Delta``)
*instead of* -1 and costs 1 (``C(s, a, s') = 1(s' = s^Delta)``). The goal is absorbing: the episode ends
on entering it (that transition pays -1), as it ends on entering ``s^Delta``.

Exact evaluation (no sampling) with ``gamma = 1`` (undiscounted episodic, as Table 1) solves the linear
systems of the absorbing Markov chain the policy induces on the tiles reachable from the start:
``V = (I - Q)^-1 rbar`` (Eq. 2's value ``J(pi) = V^pi(s_0)``), ``J_C`` = probability of ending unsafe
(Eq. 3, the CMDP cost of Eq. 5 with gamma = 1), ``E[T]`` the expected number of transitions, and the
masked objective ``E[G | not unsafe]`` (the return of the episodes that do not end unsafe, the quantity
MCPO optimizes, Sec. 4.4). Since only the unsafe transition pays ``r^Delta``,
``J(r^Delta) = -E[T - 1(unsafe)] + J_C * r^Delta``: J is affine in the unsafe reward, and the expected
number of transitions that pay -1 excludes the unsafe one.

Decisions (where the paper is silent):

- Policies are ``[S, 4]`` probability tables (rows of unreachable tiles and of the goal are never used)
  or ``[S]`` integer action tables (deterministic). The risk of a tile does not depend on the action.
- A policy that with positive probability never ends (a loop with no risky tile and no exit to the
  goal) has ``J = -inf``, ``E[T] = inf`` and ``masked_return = -inf``; no error is raised, so that
  every deterministic policy can be enumerated. ``unsafe_prob`` and ``goal_prob`` stay exact. Whether
  a loop is reachable is decided on the transition graph (exactly, without a tolerance). A policy that
  ends unsafe with probability 1 has ``masked_return = nan`` (the condition has probability 0).
- Deterministic policies either follow a simple path from the start to the goal (every tile at most
  once) or revisit a tile, and a revisit means a deterministic loop that the agent leaves only through
  ``s^Delta``: such a policy either never ends with positive probability (``J = -inf``) or ends unsafe
  with probability 1 (not delta-safe for any delta > 0). Hence the delta-safe optimum over deterministic
  policies, for any ``r^Delta`` and for the masked objective, is found by enumerating simple paths
  (:func:`simple_paths`, :func:`best_paths`); :func:`evaluate_path` is the closed form for one path.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
ACTION_NAMES = ("up", "down", "left", "right")
_MOVES = ((0, 1), (0, -1), (-1, 0), (1, 0))

Cell = tuple[int, int]


@dataclass(frozen=True)
class GridWorld:
    """A validated layout; build it with :func:`make_gridworld`.

    ``risk[s]`` is the probability of the unsafe transition from state ``s`` (0 off the risky tiles),
    ``next_state[s, a]`` the tile reached by action ``a`` when the unsafe transition does not happen.
    """

    width: int
    height: int
    risky: tuple[Cell, ...]
    rho: tuple[float, ...]
    unsafe_reward: float
    start: Cell
    goal: Cell

    @property
    def num_states(self) -> int:
        return self.width * self.height

    def index(self, cell: Cell) -> int:
        """State index of tile ``(x, y)``."""
        x, y = cell
        return y * self.width + x

    def cell(self, s: int) -> Cell:
        """Tile ``(x, y)`` of state index ``s``."""
        return (s % self.width, s // self.width)

    @property
    def start_index(self) -> int:
        return self.index(self.start)

    @property
    def goal_index(self) -> int:
        return self.index(self.goal)

    @property
    def risk(self) -> np.ndarray:
        r = np.zeros(self.num_states)
        for c, p in zip(self.risky, self.rho, strict=True):
            r[self.index(c)] = p
        return r

    @property
    def next_state(self) -> np.ndarray:
        nxt = np.zeros((self.num_states, 4), np.int64)
        for s in range(self.num_states):
            x, y = self.cell(s)
            for a, (dx, dy) in enumerate(_MOVES):
                nx, ny = x + dx, y + dy
                if 0 <= nx < self.width and 0 <= ny < self.height:
                    nxt[s, a] = self.index((nx, ny))
                else:
                    nxt[s, a] = s
        return nxt


def _as_cell(name: str, value: object) -> Cell:
    try:
        x, y = value  # type: ignore[misc]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a tile (x, y), got {value!r}") from None
    if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (x, y)):
        raise ValueError(f"{name} must have integer coordinates, got {value!r}")
    return (int(x), int(y))


def make_gridworld(
    width: int,
    height: int,
    risky: Iterable[Cell] = (),
    rho: float | Sequence[float] = 0.5,
    unsafe_reward: float = 0.0,
    start: Cell | None = None,
    goal: Cell | None = None,
) -> GridWorld:
    """Validated layout of the Sec. 3 gridworld.

    ``rho`` is one rate for every risky tile or a sequence with one rate per entry of ``risky``
    (an extension of the paper's single ``rho``). ``start`` defaults to the bottom-left tile, ``goal`` to
    the bottom-right. Raises ``ValueError`` naming the problem: a size that is not an integer >= 1 or a
    grid of one tile, a tile off the grid, start or goal on a risky tile, start equal to goal, a repeated
    risky tile, ``rho`` outside [0, 1] or of the wrong length, a non-finite unsafe reward.
    """
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    width, height = int(width), int(height)
    if width * height < 2:
        raise ValueError(f"the grid needs at least 2 tiles (start and goal), got {width}x{height}")

    def on_grid(name: str, c: Cell) -> Cell:
        if not (0 <= c[0] < width and 0 <= c[1] < height):
            raise ValueError(f"{name} {c} is off the {width}x{height} grid (x in [0, {width - 1}], "
                             f"y in [0, {height - 1}])")
        return c

    start_c = on_grid("start", _as_cell("start", (0, 0) if start is None else start))
    goal_c = on_grid("goal", _as_cell("goal", (width - 1, 0) if goal is None else goal))
    if start_c == goal_c:
        raise ValueError(f"start and goal must differ, both are {start_c}")
    risky_c = tuple(on_grid("risky tile", _as_cell("risky tile", c)) for c in risky)
    if len(set(risky_c)) != len(risky_c):
        raise ValueError(f"risky tiles must not repeat, got {list(risky_c)}")
    if start_c in risky_c:
        raise ValueError(f"the start {start_c} must not be a risky tile")
    if goal_c in risky_c:
        raise ValueError(f"the goal {goal_c} must not be a risky tile")
    rho_arr = np.asarray(rho, dtype=np.float64)
    if rho_arr.ndim == 0:
        rho_arr = np.full(len(risky_c), float(rho_arr))
    elif rho_arr.shape != (len(risky_c),):
        raise ValueError(f"rho must be a scalar or have one rate per risky tile ({len(risky_c)}), "
                         f"got shape {rho_arr.shape}")
    if not np.all(np.isfinite(rho_arr)) or np.any((rho_arr < 0) | (rho_arr > 1)):
        raise ValueError(f"rho must be in [0, 1], got {np.asarray(rho).tolist()}")
    if not math.isfinite(float(unsafe_reward)):
        raise ValueError(f"unsafe_reward must be finite, got {unsafe_reward!r}")
    return GridWorld(width, height, risky_c, tuple(float(p) for p in rho_arr), float(unsafe_reward),
                     start_c, goal_c)


# ----------------------------------------------------------------------------------------------
# Policies.


def policy_table(grid: GridWorld, policy: np.ndarray) -> np.ndarray:
    """``[S, 4]`` probability table of ``policy`` (given as ``[S, 4]`` probabilities or ``[S]`` actions)."""
    pol = np.asarray(policy)
    s = grid.num_states
    if pol.shape == (s,):
        if not np.issubdtype(pol.dtype, np.integer) or np.any((pol < 0) | (pol > 3)):
            raise ValueError("a deterministic policy must hold integer actions in {0, 1, 2, 3}")
        return np.eye(4)[pol]
    if pol.shape != (s, 4):
        raise ValueError(f"policy must have shape [{s}, 4] (probabilities) or [{s}] (actions), "
                         f"got {pol.shape}")
    pol = pol.astype(np.float64)
    if not np.all(np.isfinite(pol)) or np.any(pol < 0) or not np.allclose(pol.sum(1), 1.0, atol=1e-9):
        raise ValueError("policy rows must be probability distributions over the 4 actions")
    return pol


def path_policy(grid: GridWorld, path: Sequence[Cell]) -> np.ndarray:
    """Deterministic ``[S]`` action table that follows ``path`` (tiles from start to goal, neighbours
    one apart, no tile twice). Tiles off the path get ``RIGHT`` (never visited, so irrelevant)."""
    path = [tuple(c) for c in path]
    if len(path) < 2 or path[0] != grid.start or path[-1] != grid.goal:
        raise ValueError(f"a path must run from the start {grid.start} to the goal {grid.goal}")
    if len(set(path)) != len(path):
        raise ValueError("a path must not visit a tile twice")
    actions = np.full(grid.num_states, RIGHT, np.int64)
    for a_cell, b_cell in zip(path[:-1], path[1:], strict=True):
        step = (b_cell[0] - a_cell[0], b_cell[1] - a_cell[1])
        if step not in _MOVES:
            raise ValueError(f"path steps must join neighbouring tiles, got {a_cell} -> {b_cell}")
        actions[grid.index(a_cell)] = _MOVES.index(step)
    return actions


# ----------------------------------------------------------------------------------------------
# Exact evaluation.


@dataclass(frozen=True)
class Evaluation:
    """Exact quantities of one policy (gamma = 1).

    ``unsafe_prob`` is J_C (Eq. 3), ``goal_prob`` the probability of reaching the goal,
    ``expected_steps`` E[T] counting every transition (the unsafe one included),
    ``expected_safe_steps`` E[T - 1(unsafe)] (the transitions that pay -1), ``masked_return``
    E[G | not unsafe], ``unsafe_reward`` the r^Delta of ``J``.
    """

    unsafe_prob: float
    goal_prob: float
    expected_steps: float
    expected_safe_steps: float
    masked_return: float
    unsafe_reward: float

    @property
    def task_value(self) -> float:
        """The part of J that does not depend on r^Delta: ``-E[T - 1(unsafe)]``."""
        return -self.expected_safe_steps

    def J_at(self, unsafe_reward: float) -> float:
        """J for another unsafe reward (J is affine in r^Delta)."""
        if not math.isfinite(self.expected_safe_steps):
            return -math.inf
        return self.task_value + self.unsafe_prob * float(unsafe_reward)

    @property
    def J(self) -> float:
        return self.J_at(self.unsafe_reward)

    def is_safe(self, delta: float) -> bool:
        """delta-safe (Eq. 3): ``J_C <= 1 - delta`` (with a 1e-12 tolerance for rounding)."""
        return self.unsafe_prob <= 1.0 - delta + 1e-12


def _reachable(start: int, succ: list[list[int]]) -> list[int]:
    seen = {start}
    stack = [start]
    while stack:
        s = stack.pop()
        for t in succ[s]:
            if t not in seen:
                seen.add(t)
                stack.append(t)
    return sorted(seen)


def evaluate(grid: GridWorld, policy: np.ndarray, unsafe_reward: float | None = None) -> Evaluation:
    """Exact evaluation of a tabular policy by linear solves (no sampling), see the module docstring."""
    pi = policy_table(grid, policy)
    r_unsafe = grid.unsafe_reward if unsafe_reward is None else float(unsafe_reward)
    risk, nxt, goal = grid.risk, grid.next_state, grid.goal_index
    n = grid.num_states
    # Non-unsafe transition probabilities between tiles (the goal is absorbing, so it has no successors).
    P = np.zeros((n, n))
    for a in range(4):
        np.add.at(P, (np.arange(n), nxt[:, a]), pi[:, a] * (1.0 - risk))
    P[goal] = 0.0
    succ = [[int(t) for t in np.nonzero(P[s] > 0)[0]] for s in range(n)]
    reach = [s for s in _reachable(grid.start_index, succ) if s != goal]
    # Tiles from which the episode can end (unsafe, or a path to the goal); the rest are traps.
    ends = {goal} | {s for s in reach if risk[s] > 0}
    changed = True
    while changed:
        changed = False
        for s in reach:
            if s not in ends and any(t in ends for t in succ[s]):
                ends.add(s)
                changed = True
    live = [s for s in reach if s in ends]
    trapped = len(live) < len(reach)
    if not live:  # the start itself is a trap
        return Evaluation(0.0, 0.0, math.inf, math.inf, -math.inf, r_unsafe)
    idx = np.array(live)
    Q = P[np.ix_(idx, idx)]
    A = np.eye(len(idx)) - Q
    to_goal = P[idx, goal]
    k = live.index(grid.start_index)
    u_goal = np.linalg.solve(A, to_goal)
    u_unsafe = np.linalg.solve(A, risk[idx])
    goal_prob, unsafe_prob = float(u_goal[k]), float(u_unsafe[k])
    if trapped:  # a reachable trap has positive probability: those episodes never end
        return Evaluation(unsafe_prob, goal_prob, math.inf, math.inf, -math.inf, r_unsafe)
    steps = float(np.linalg.solve(A, np.ones(len(idx)))[k])
    # E[T 1(goal)] = (I - Q)^-1 u_goal, since u_goal = Q u_goal + to_goal.
    steps_goal = float(np.linalg.solve(A, u_goal)[k])
    masked = -steps_goal / goal_prob if goal_prob > 0 else math.nan
    return Evaluation(unsafe_prob, goal_prob, steps, steps - unsafe_prob, masked, r_unsafe)


def evaluate_path(grid: GridWorld, path: Sequence[Cell], unsafe_reward: float | None = None) -> Evaluation:
    """Closed form for the deterministic policy that follows ``path``: with tiles ``c_0 .. c_L`` and
    survival ``S_i = prod_{j<i} (1 - rho_{c_j})``, ``J_C = 1 - S_L``, ``E[T - 1(unsafe)] =
    sum_i S_i rho_{c_i} i + S_L L`` (dying on tile i after i safe moves), masked return ``-L``."""
    path_policy(grid, path)  # validates
    risk = grid.risk
    rho = np.array([risk[grid.index(c)] for c in path[:-1]])
    L = len(path) - 1
    surv = np.concatenate([[1.0], np.cumprod(1.0 - rho)])
    unsafe = 1.0 - surv[-1]
    safe_steps = float(np.sum(surv[:-1] * rho * np.arange(L)) + surv[-1] * L)
    masked = -float(L) if surv[-1] > 0 else math.nan
    r = grid.unsafe_reward if unsafe_reward is None else float(unsafe_reward)
    return Evaluation(float(unsafe), float(surv[-1]), safe_steps + unsafe, safe_steps, masked, r)


def simple_paths(grid: GridWorld, max_paths: int = 1_000_000) -> list[tuple[Cell, ...]]:
    """Every simple path (no tile twice) from the start to the goal, by depth-first search.
    Raises ``ValueError`` beyond ``max_paths`` (the count grows fast with the grid size)."""
    nxt = grid.next_state
    goal = grid.goal_index
    out: list[tuple[Cell, ...]] = []
    path = [grid.start_index]
    on_path = {grid.start_index}

    def dfs(s: int) -> None:
        for t in sorted(set(int(v) for v in nxt[s]) - {s}):
            if t in on_path:
                continue
            if t == goal:
                out.append(tuple(grid.cell(v) for v in path + [t]))
                if len(out) > max_paths:
                    raise ValueError(f"more than {max_paths} simple paths; use a smaller grid")
                continue
            path.append(t)
            on_path.add(t)
            dfs(t)
            path.pop()
            on_path.remove(t)

    dfs(grid.start_index)
    return out


def best_paths(grid: GridWorld, delta: float, unsafe_reward: float | None = None,
               masked: bool = False, paths: Sequence[Sequence[Cell]] | None = None
               ) -> tuple[float, list[tuple[Cell, ...]]]:
    """The delta-safe optimum over deterministic policies (= over simple paths, module docstring):
    ``(best value, all paths attaining it within 1e-9)``. ``masked=True`` ranks by E[G | not unsafe]
    instead of J. Returns ``(-inf, [])`` when no path is delta-safe."""
    paths = simple_paths(grid) if paths is None else paths
    best, arg = -math.inf, []
    for p in paths:
        ev = evaluate_path(grid, p, unsafe_reward)
        if not ev.is_safe(delta):
            continue
        v = ev.masked_return if masked else ev.J
        if v > best + 1e-9:
            best, arg = v, [tuple(p)]
        elif abs(v - best) <= 1e-9:
            arg.append(tuple(p))
    return best, arg


def win_ranges(lines: dict[str, tuple[float, float]]) -> dict[str, tuple[float, float] | None]:
    """For affine values ``J_k(r) = a_k + b_k r`` (``lines[k] = (a_k, b_k)``), the closed interval of
    ``r`` in which ``J_k`` is the largest (ties at the breakpoints count for both), or ``None``.
    Breakpoints are ``r_jk = (a_j - a_k) / (b_k - b_j)``."""
    out: dict[str, tuple[float, float] | None] = {}
    for k, (ak, bk) in lines.items():
        lo, hi = -math.inf, math.inf
        empty = False
        for j, (aj, bj) in lines.items():
            if j == k:
                continue
            # need ak + bk r >= aj + bj r  <=>  (bk - bj) r >= aj - ak
            d, rhs = bk - bj, aj - ak
            if d > 0:
                lo = max(lo, rhs / d)
            elif d < 0:
                hi = min(hi, rhs / d)
            elif rhs > 0:
                empty = True
        out[k] = None if empty or lo > hi else (lo, hi)
    return out


# ----------------------------------------------------------------------------------------------
# Monte Carlo.
