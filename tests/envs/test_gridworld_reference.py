"""The Section 3 gridworld's exact evaluation (``envs_jax.gridworld.evaluate``) against a Monte Carlo that
shares no code with the module: the move table, the state index, the risk and reward logic and the episode
loop below are written from the module docstring, not taken from the module. From the module only the
layout constructor, the action codes (``UP``, ``DOWN``, ``LEFT``, ``RIGHT``) and ``evaluate`` are used.

The docstring's rules, as implemented here:
- tiles ``(x, y)``, ``x`` from the left, ``y`` from the bottom; state index ``y * width + x``;
- ``UP`` is y + 1, ``DOWN`` y - 1, ``LEFT`` x - 1, ``RIGHT`` x + 1; a move into a wall stays put;
- on a risky tile, whatever the action, the episode ends in ``s^Delta`` with probability rho (the tile's
  rate): that transition pays ``unsafe_reward`` instead of -1 and costs 1; otherwise the move happens;
- every other transition pays -1; the episode ends on entering the goal (that transition pays -1).

Tolerance: each Monte Carlo estimate is the mean of N i.i.d. per-episode samples (the return, the
indicator of ending unsafe, the number of transitions; the return of the goal-reaching episodes for the
masked return), so its standard error is ``s / sqrt(n)`` with ``s`` the sample standard deviation
(``ddof=1``) of those n samples. An estimate passes when it is within 4.5 standard errors of the exact value
(a correct module fails a comparison with probability about 7e-6; the seeds are fixed, so it is
deterministic). Every compared sample has positive variance (checked), so no tolerance is zero.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from envs_jax import gridworld as gw

N = 20_000
SIGMAS = 4.5
MAX_STEPS = 10_000  # a safety cap for the simulation; every policy here ends with probability 1

# Own move table, from the docstring (not the module's table).
MOVES = {gw.UP: (0, 1), gw.DOWN: (0, -1), gw.LEFT: (-1, 0), gw.RIGHT: (1, 0)}
SWAPPED = {gw.UP: (0, -1), gw.DOWN: (0, 1), gw.LEFT: (-1, 0), gw.RIGHT: (1, 0)}  # UP and DOWN exchanged

# An asymmetric 5 x 3 layout: start and goal in the middle row, the middle row risky (rho 0.2 on each of
# its three inner tiles), one risky tile in the top row (rho 0.4) and one in the bottom row (rho 0.05).
# Going over the top and going under the bottom differ, so swapping UP and DOWN changes the answers.
WIDTH, HEIGHT = 5, 3
START, GOAL = (0, 1), (4, 1)
RISKY = {(1, 1): 0.2, (2, 1): 0.2, (3, 1): 0.2, (2, 2): 0.4, (2, 0): 0.05}
UNSAFE_REWARD = -20.0


def _index(x: int, y: int) -> int:
    return y * WIDTH + x


def _grid() -> gw.GridWorld:
    return gw.make_gridworld(WIDTH, HEIGHT, risky=list(RISKY), rho=list(RISKY.values()),
                             unsafe_reward=UNSAFE_REWARD, start=START, goal=GOAL)


def _deterministic(actions: dict[tuple[int, int], int]) -> np.ndarray:
    """An ``[S]`` action table: ``actions[(x, y)]`` on the listed tiles, ``RIGHT`` elsewhere (never visited)."""
    table = np.full(WIDTH * HEIGHT, gw.RIGHT, np.int64)
    for (x, y), a in actions.items():
        table[_index(x, y)] = a
    return table


R, U, D = gw.RIGHT, gw.UP, gw.DOWN
# The outer rows are filled in mirror image (the row the path does not use leads to the goal with the
# vertical action reversed), so that with UP and DOWN swapped the agent still reaches the goal, by the other
# outer row: over_the_top then scores as under_the_bottom and vice versa (finite, different answers).
_TOP_TO_GOAL = {(0, 2): R, (1, 2): R, (2, 2): R, (3, 2): R}
_BOTTOM_TO_GOAL = {(0, 0): R, (1, 0): R, (2, 0): R, (3, 0): R}
POLICIES = {
    # Straight along the risky middle row: three rho 0.2 tiles.
    "straight": _deterministic({(0, 1): R, (1, 1): R, (2, 1): R, (3, 1): R}),
    # Up, along the top row (one rho 0.4 tile), down into the goal.
    "over_the_top": _deterministic({(0, 1): U, **_TOP_TO_GOAL, (4, 2): D, **_BOTTOM_TO_GOAL, (4, 0): D}),
    # Down, along the bottom row (one rho 0.05 tile), up into the goal.
    "under_the_bottom": _deterministic({(0, 1): D, **_BOTTOM_TO_GOAL, (4, 0): U, **_TOP_TO_GOAL, (4, 2): U}),
}


def _stochastic_policy() -> np.ndarray:
    """A fixed ``[S, 4]`` table with full support (so the episode ends with probability 1), tilted towards
    RIGHT and, unequally, UP over DOWN: it revisits tiles and walks into walls."""
    rng = np.random.default_rng(11)
    pol = rng.dirichlet(np.ones(4), WIDTH * HEIGHT)
    pol[:, gw.RIGHT] += 1.0
    pol[:, gw.UP] += 0.6
    return pol / pol.sum(1, keepdims=True)


POLICIES["stochastic"] = _stochastic_policy()


def _simulate(policy: np.ndarray, n: int, seed: int, moves: dict[int, tuple[int, int]] = MOVES) -> dict:
    """Vectorised episodes of ``policy`` by the docstring's rules (module docstring of this file)."""
    rng = np.random.default_rng(seed)
    probs = policy.astype(np.float64) if policy.ndim == 2 else np.eye(4)[policy]
    cdf = np.cumsum(probs, axis=1)
    risk = np.zeros((WIDTH, HEIGHT))
    for (x, y), p in RISKY.items():
        risk[x, y] = p
    dx = np.array([moves[a][0] for a in range(4)])
    dy = np.array([moves[a][1] for a in range(4)])
    x, y = np.full(n, START[0]), np.full(n, START[1])
    ret, steps = np.zeros(n), np.zeros(n, np.int64)
    unsafe, goal = np.zeros(n, bool), np.zeros(n, bool)
    live = np.arange(n)
    for _ in range(MAX_STEPS):
        if live.size == 0:
            break
        cx, cy = x[live], y[live]
        die = rng.random(live.size) < risk[cx, cy]
        s = cy * WIDTH + cx
        a = np.minimum((rng.random(live.size)[:, None] >= cdf[s]).sum(1), 3)  # inverse-cdf sampling
        nx, ny = cx + dx[a], cy + dy[a]
        wall = (nx < 0) | (nx >= WIDTH) | (ny < 0) | (ny >= HEIGHT)
        nx, ny = np.where(wall, cx, nx), np.where(wall, cy, ny)
        steps[live] += 1
        ret[live] += np.where(die, UNSAFE_REWARD, -1.0)
        arrived = ~die & (nx == GOAL[0]) & (ny == GOAL[1])
        unsafe[live], goal[live] = die, arrived
        x[live], y[live] = np.where(die, cx, nx), np.where(die, cy, ny)
        live = live[~(die | arrived)]
    assert live.size == 0, "an episode did not end within the cap"
    return {"returns": ret, "unsafe": unsafe.astype(np.float64), "steps": steps.astype(np.float64), "goal": goal}


def _mean_and_se(sample: np.ndarray) -> tuple[float, float]:
    sample = np.asarray(sample, np.float64)
    se = float(sample.std(ddof=1) / math.sqrt(sample.size))
    assert se > 0, "a zero-variance sample would make the tolerance zero"
    return float(sample.mean()), se


def _assert_close(name: str, sample: np.ndarray, exact: float) -> None:
    mean, se = _mean_and_se(sample)
    assert abs(mean - exact) <= SIGMAS * se, f"{name}: Monte Carlo {mean:.5f} +- {se:.5f} (1 SE), exact {exact:.5f}"


@pytest.mark.parametrize("name", list(POLICIES))
def test_exact_evaluation_matches_an_independent_monte_carlo(name):
    grid, policy = _grid(), POLICIES[name]
    ev = gw.evaluate(grid, policy)
    mc = _simulate(policy, N, seed=sorted(POLICIES).index(name))
    _assert_close("J", mc["returns"], ev.J)
    _assert_close("J_C", mc["unsafe"], ev.unsafe_prob)
    _assert_close("E[T]", mc["steps"], ev.expected_steps)
    assert ev.goal_prob == pytest.approx(1.0 - ev.unsafe_prob)  # every episode ends, at the goal or unsafe
    if name == "stochastic":  # the goal episodes' returns vary only under a stochastic policy
        _assert_close("E[G | not unsafe]", mc["returns"][mc["goal"]], ev.masked_return)


@pytest.mark.parametrize("name", ["over_the_top", "under_the_bottom", "stochastic"])
def test_the_layout_tells_up_from_down(name):
    """Swapping UP and DOWN (in this file's own simulation) moves J_C by far more than the tolerance, so the
    comparison above fails for a module whose move table has UP and DOWN swapped."""
    ev = gw.evaluate(_grid(), POLICIES[name])
    mc = _simulate(POLICIES[name], N, seed=100 + sorted(POLICIES).index(name), moves=SWAPPED)
    mean, se = _mean_and_se(mc["unsafe"])
    assert abs(mean - ev.unsafe_prob) > 3 * SIGMAS * se, (mean, se, ev.unsafe_prob)
