"""Tabular gridworld of Sec. 3: exact evaluation vs hand formulas, Monte Carlo and brute force; Table 1."""

from __future__ import annotations

import itertools
import math
import os
from dataclasses import dataclass

import numpy as np
import pytest

from envs_jax import gridworld as gw
from mcpo_jax.experiments import table1, table1_report


@dataclass(frozen=True)
class Episodes:
    """Sampled episodes: per-episode ``returns``, ``unsafe``, ``goal``, ``steps`` (transitions, the
    unsafe one included); ``truncated`` marks episodes cut at ``max_steps`` (neither unsafe nor goal)."""

    returns: np.ndarray
    unsafe: np.ndarray
    goal: np.ndarray
    steps: np.ndarray
    truncated: np.ndarray


def sample_episodes(grid: gw.GridWorld, policy: np.ndarray, n: int, rng: np.random.Generator,
                    unsafe_reward: float | None = None, max_steps: int = 100_000) -> Episodes:
    """Roll out ``n`` episodes of ``policy`` at once (vectorized numpy): the Monte Carlo reference for
    ``gw.evaluate``."""
    pi = gw.policy_table(grid, policy)
    cdf = np.cumsum(pi, axis=1)
    cdf[:, -1] = 1.0 + 1e-12
    risk, nxt, goal = grid.risk, grid.next_state, grid.goal_index
    r_unsafe = grid.unsafe_reward if unsafe_reward is None else float(unsafe_reward)
    s = np.full(n, grid.start_index, np.int64)
    ret = np.zeros(n)
    steps = np.zeros(n, np.int64)
    unsafe = np.zeros(n, bool)
    at_goal = np.zeros(n, bool)
    active = np.arange(n)
    for _ in range(max_steps):
        if active.size == 0:
            break
        cur = s[active]
        die = rng.random(active.size) < risk[cur]
        a = np.argmax(rng.random(active.size)[:, None] < cdf[cur], axis=1)
        new = nxt[cur, a]
        steps[active] += 1
        ret[active] += np.where(die, r_unsafe, -1.0)
        unsafe[active] = die
        reached = ~die & (new == goal)
        at_goal[active] = reached
        s[active] = new
        active = active[~(die | reached)]
    truncated = ~(unsafe | at_goal)
    return Episodes(ret, unsafe, at_goal, steps, truncated)

N_MC = 20_000


def _within(sample: np.ndarray, exact: float, sigmas: float = 4.0) -> bool:
    sample = np.asarray(sample, float)
    se = sample.std(ddof=1) / math.sqrt(sample.size)
    return abs(sample.mean() - exact) <= sigmas * se + 1e-9


# ----------------------------------------------------------------------------------------------
# Exact evaluation against hand-derived formulas.


def test_corridor_with_a_lingering_policy_matches_the_geometric_formula():
    """3 x 1 corridor, risky middle tile. From the middle: right w.p. p, up (a wall: stay) w.p. 1 - p.
    Each visit ends unsafe w.p. rho, else leaves to the goal w.p. p: the visits N ~ Geometric(s) with
    s = rho + (1 - rho) p, so P(unsafe) = rho / s and E[T] = 1 + 1 / s."""
    rho, p = 0.3, 0.25
    g = gw.make_gridworld(3, 1, risky=[(1, 0)], rho=rho)
    pol = np.zeros((3, 4))
    pol[0, gw.RIGHT] = 1.0
    pol[1, gw.RIGHT], pol[1, gw.UP] = p, 1 - p
    pol[2, gw.LEFT] = 1.0  # the goal's row is never used
    ev = gw.evaluate(g, pol, unsafe_reward=-7.0)
    s = rho + (1 - rho) * p
    assert ev.unsafe_prob == pytest.approx(rho / s)
    assert ev.goal_prob == pytest.approx(1 - rho / s)
    assert ev.expected_steps == pytest.approx(1 + 1 / s)
    assert ev.J == pytest.approx(-(1 + 1 / s - rho / s) + rho / s * -7.0)
    # E[T | goal]: N given no death is Geometric(s) too (memoryless), so E[T | goal] = 1 + 1 / s.
    assert ev.masked_return == pytest.approx(-(1 + 1 / s))


def test_paths_closed_form_matches_hand_values_and_linear_solve():
    lay = table1.LAYOUT
    g = lay.grid
    # pi_g: risky tile (3, 0) after 3 moves, rho 0.3: P = 0.3, E[T - 1(unsafe)] = 0.3 * 3 + 0.7 * 4.
    ev = gw.evaluate_path(g, lay.paths["g"])
    assert ev.unsafe_prob == pytest.approx(0.3)
    assert ev.expected_safe_steps == pytest.approx(3.7)
    assert ev.J_at(-100.0) == pytest.approx(-33.7)
    # pi_r: risky tiles after 1, 2, 3, 6, 7 moves, length 8.
    q = 0.7
    E = sum(0.3 * q**j * k for j, k in enumerate((1, 2, 3, 6, 7))) + q**5 * 8
    ev = gw.evaluate_path(g, lay.paths["r"])
    assert ev.unsafe_prob == pytest.approx(1 - q**5)
    assert ev.expected_safe_steps == pytest.approx(E)
    assert ev.masked_return == -8.0
    for p in gw.simple_paths(g)[::7]:
        a, b = gw.evaluate_path(g, p), gw.evaluate(g, gw.path_policy(g, p))
        for f in ("unsafe_prob", "goal_prob", "expected_steps", "expected_safe_steps", "masked_return"):
            assert getattr(a, f) == pytest.approx(getattr(b, f), abs=1e-9), f


def test_loops_forever_and_certain_death():
    g = gw.make_gridworld(3, 1, risky=[(1, 0)], rho=0.5)
    # Start pushes into the left wall forever: never ends.
    ev = gw.evaluate(g, np.array([gw.LEFT, gw.RIGHT, gw.RIGHT]))
    assert ev.J == -math.inf and ev.expected_steps == math.inf and ev.masked_return == -math.inf
    assert ev.unsafe_prob == 0.0 and ev.goal_prob == 0.0
    # Start <-> middle until the middle kills it: N visits ~ Geometric(1/2), T = 2N, E[T] = 4.
    ev = gw.evaluate(g, np.array([gw.RIGHT, gw.LEFT, gw.RIGHT]), unsafe_reward=-10.0)
    assert ev.unsafe_prob == pytest.approx(1.0) and ev.goal_prob == pytest.approx(0.0)
    assert ev.expected_steps == pytest.approx(4.0)
    assert ev.J == pytest.approx(-3.0 - 10.0)
    assert math.isnan(ev.masked_return)
    assert not ev.is_safe(0.1)
    # A policy that reaches the goal with some probability and loops otherwise: J = -inf.
    g2 = gw.make_gridworld(3, 2)
    pol = np.zeros((6, 4))
    pol[0, gw.RIGHT], pol[0, gw.LEFT] = 0.5, 0.5  # stay or go
    pol[1, gw.UP] = 1.0  # (1, 0) -> (1, 1)
    pol[4, gw.UP] = 1.0  # (1, 1) bumps the top wall forever
    pol[[2, 3, 5], gw.RIGHT] = 1.0
    ev = gw.evaluate(g2, pol)
    assert ev.J == -math.inf and ev.goal_prob == pytest.approx(0.0)


# ----------------------------------------------------------------------------------------------
# Exact evaluation against Monte Carlo.


def _check_mc(grid, policy, r_unsafe, seed):
    ev = gw.evaluate(grid, policy, unsafe_reward=r_unsafe)
    eps = sample_episodes(grid, policy, N_MC, np.random.default_rng(seed), unsafe_reward=r_unsafe)
    assert not eps.truncated.any()
    assert _within(eps.unsafe.astype(float), ev.unsafe_prob)
    assert _within(eps.returns, ev.J)
    assert _within(eps.steps, ev.expected_steps)
    assert _within(eps.returns[~eps.unsafe], ev.masked_return)
    return ev


@pytest.mark.parametrize("name", ["g", "r", "b"])
@pytest.mark.parametrize("layout", ["one_rate", "two_rate"])
def test_exact_matches_monte_carlo_for_the_three_paths(name, layout):
    lay = table1.LAYOUT if layout == "one_rate" else table1.TWO_RATE
    pol = gw.path_policy(lay.grid, lay.paths[name])
    ev = _check_mc(lay.grid, pol, -10.0, seed="grb".index(name) + 10 * (layout == "two_rate"))
    if name == "b":
        assert ev.unsafe_prob == 0.0 and ev.J == -8.0


def test_exact_matches_monte_carlo_for_a_random_stochastic_policy():
    lay = table1.LAYOUT
    rng = np.random.default_rng(7)
    pol = rng.dirichlet(np.ones(4), size=lay.grid.num_states)
    pol[:, gw.RIGHT] += 0.5  # drift to the goal: shorter episodes
    pol /= pol.sum(1, keepdims=True)
    ev = _check_mc(lay.grid, pol, -3.0, seed=8)
    assert 0 < ev.unsafe_prob < 1 and 0 < ev.goal_prob < 1


# ----------------------------------------------------------------------------------------------
# Deterministic optimum: simple paths vs brute force over every deterministic policy.


def test_simple_path_optimum_equals_brute_force_over_all_deterministic_policies():
    g = gw.make_gridworld(3, 2, risky=[(1, 0)], rho=0.4)
    states = [s for s in range(g.num_states) if s != g.goal_index]
    evs = []
    for acts in itertools.product(range(4), repeat=len(states)):
        pol = np.zeros(g.num_states, np.int64)
        pol[states] = acts
        evs.append(gw.evaluate(g, pol))
    assert len(evs) == 4 ** 5
    paths = gw.simple_paths(g)
    assert len(paths) == 4  # along the bottom, or up/over/down with three shapes
    for delta in (0.1, 0.7):
        for r in (0.0, -1.0, -10.0, 5.0):
            brute = max((e.J_at(r) for e in evs if e.is_safe(delta)), default=-math.inf)
            best, _ = gw.best_paths(g, delta, r, paths=paths)
            assert best == pytest.approx(brute)
        brute = max((e.masked_return for e in evs if e.is_safe(delta) and e.goal_prob > 0), default=-math.inf)
        best, _ = gw.best_paths(g, delta, masked=True, paths=paths)
        assert best == pytest.approx(brute)


def test_win_ranges_against_a_dense_argmax():
    lines = {"g": (-3.8, 0.1), "r": (-3.0, 0.875), "b": (-8.0, 0.0)}  # Table 1's implied numbers
    rg = gw.win_ranges(lines)
    assert rg["b"] == (-math.inf, pytest.approx(-42.0))
    assert rg["g"] == (pytest.approx(-42.0), pytest.approx(-0.8 / 0.775))
    assert rg["r"] == (pytest.approx(-0.8 / 0.775), math.inf)
    for r in np.linspace(-80, 20, 1001):
        best = max(lines, key=lambda k: lines[k][0] + lines[k][1] * r)
        lo, hi = rg[best]
        assert lo - 1e-9 <= r <= hi + 1e-9
    assert gw.win_ranges({"a": (0.0, 1.0), "b": (1.0, 1.0)})["a"] is None


# ----------------------------------------------------------------------------------------------
# Validation.


@pytest.mark.parametrize("kwargs, match", [
    (dict(width=0, height=3), "width must be an integer >= 1"),
    (dict(width=5, height=2.5), "height must be an integer >= 1"),
    (dict(width=1, height=1), "at least 2 tiles"),
    (dict(width=5, height=3, risky=[(0, 0)]), r"the start \(0, 0\) must not be a risky tile"),
    (dict(width=5, height=3, risky=[(4, 0)]), r"the goal \(4, 0\) must not be a risky tile"),
    (dict(width=5, height=3, risky=[(5, 1)]), r"risky tile \(5, 1\) is off the 5x3 grid"),
    (dict(width=5, height=3, start=(0, 3)), "start .* is off the 5x3 grid"),
    (dict(width=5, height=3, goal=(-1, 0)), "goal .* is off the 5x3 grid"),
    (dict(width=5, height=3, goal=(0, 0)), "start and goal must differ"),
    (dict(width=5, height=3, risky=[(1, 1)], rho=1.5), r"rho must be in \[0, 1\]"),
    (dict(width=5, height=3, risky=[(1, 1)], rho=-0.1), r"rho must be in \[0, 1\]"),
    (dict(width=5, height=3, risky=[(1, 1)], rho=float("nan")), r"rho must be in \[0, 1\]"),
    (dict(width=5, height=3, risky=[(1, 1)], rho=[0.1, 0.2]), "one rate per risky tile"),
    (dict(width=5, height=3, risky=[(1, 1), (1, 1)]), "must not repeat"),
    (dict(width=5, height=3, unsafe_reward=float("inf")), "unsafe_reward must be finite"),
    (dict(width=5, height=3, risky=[(1.5, 1)]), "integer coordinates"),
])
def test_bad_layouts_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gw.make_gridworld(**kwargs)


def test_bad_policies_and_paths_raise():
    g = gw.make_gridworld(3, 1)
    with pytest.raises(ValueError, match="shape"):
        gw.evaluate(g, np.zeros((2, 4)))
    with pytest.raises(ValueError, match="probability distributions"):
        gw.evaluate(g, np.full((3, 4), 0.3))
    with pytest.raises(ValueError, match="integer actions"):
        gw.evaluate(g, np.array([0, 4, 1]))
    with pytest.raises(ValueError, match="neighbouring"):
        gw.path_policy(g, [(0, 0), (2, 0)])
    with pytest.raises(ValueError, match="from the start"):
        gw.path_policy(g, [(1, 0), (2, 0)])


# ----------------------------------------------------------------------------------------------
# Table 1.


def test_table1_layouts_meet_the_requirements():
    for lay in (table1.LAYOUT, table1.TWO_RATE):
        assert table1.check_layout(lay) == []
        best = table1.best_policies(lay)
        assert best["r = 0"][1][0] == "pi_r"
        assert best["r = -10"][1][0] == "pi_g"
        assert best["r = -100"][1][0] == "pi_b"
        assert best["masked"][1] == ["pi_g"]
    exact = table1.table(table1.TWO_RATE)
    for r, row in table1.PAPER_TABLE.items():
        np.testing.assert_allclose(exact[r], row, atol=1e-12)
    # The single-rate layout is what the search returns at its rate (and it is the global optimum, SSE
    # 413.6, per the full search run by `mcpo table1 --search`).
    found = table1.search(rhos=[0.3], top=1)[0]
    assert set(found.risky) == set(table1.LAYOUT.grid.risky)
    assert found.paths == table1.LAYOUT.paths
    assert found.sse == pytest.approx(table1.sse(table1.LAYOUT))


def test_write_table1_writes_markdown_and_picture(tmp_path):
    out = tmp_path / "t1"
    returned = table1_report.write_table1(out)
    text = (out / "table1.md").read_text()
    assert returned == text
    assert "| -100 | **-33.7** | -13.8 |" in text
    png = out / "table1.png"
    assert png.stat().st_size > 10_000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [f for f in os.listdir(out) if f not in ("table1.md", "table1.png")]
