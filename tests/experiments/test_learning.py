"""Learning runs at the paper's settings (slow: ``pytest -m slow``; ~20 min per algorithm on 2 cores).

The runs of ``mcpo reproduce``'s fig3 (``paper.EXPERIMENTS["fig3"]`` at ``PAPER``): LakeWorld,
unsafe_reward -500, delta 0.2 (bound 1 - delta = 0.8), rho 0.25, 10 seeds vmapped, 5e4 steps per iteration,
100 iterations, 1,000 evaluation episodes per seed. Set ``MCPO_SLOW_OUT=DIR`` to keep the runs
(``DIR/fig3/<algo>``: the folders and run specs ``mcpo reproduce --out DIR`` uses, so it resumes from them
instead of training again); by default they go to a temporary folder.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from mcpo_jax.experiments import paper
from mcpo_jax.experiments.settings import PAPER, Settings, run_config
from mcpo_jax.runner.loop import run

BOUND = 0.8


def _run(algo: str, tmp_path, settings: Settings = PAPER) -> dict:
    out = os.environ.get("MCPO_SLOW_OUT", str(tmp_path))
    exp = paper.EXPERIMENTS["fig3"]
    r = next(r for r in exp.runs if r.algo == algo)
    config = run_config(exp, r, settings)
    assert (config.delta, r.env_overrides()) == (0.2, {"rho": 0.25, "unsafe_reward": -500.0})
    result = run(config, r.env, r.env_overrides(), seeds=settings.seeds, seed0=settings.seed0,
                 out=os.path.join(out, exp.name, r.run_id), chunk=settings.chunk,
                 eval_episodes=settings.eval_episodes, progress=True, label=f"{exp.name} {r.run_id}")
    t = result["timing"]
    print(f"\n{algo}: compile {t['compile_s']:.1f}s, run {t['run_s']:.1f}s, "
          f"{t['env_steps'] / max(t['run_s'], 1e-9):,.0f} env steps/s")
    return result["metrics"]


def _check_safe_at_the_end(m: dict) -> None:
    # Sampling slack: 4 binomial standard deviations of the last iteration's estimate, per seed.
    p = m["unsafe_prob"][:, -1]
    n = np.maximum(m["num_episodes"][:, -1], 1.0)
    slack = 4.0 * np.sqrt(BOUND * (1 - BOUND) / n)
    assert np.all(p <= BOUND + slack), (p, slack)


def _clearly_improves(first: np.ndarray, last: np.ndarray) -> None:
    diff = last - first
    stderr = diff.std(ddof=1) / np.sqrt(len(diff))
    assert np.all(diff > 0), diff
    assert diff.mean() > 5.0 * stderr, (diff.mean(), stderr)


@pytest.mark.slow
def test_cpo_learns_lakeworld_at_paper_settings(tmp_path):
    m = _run("cpo", tmp_path)
    _clearly_improves(m["return"][:, 0], m["return"][:, -5:].mean(axis=1))
    _check_safe_at_the_end(m)


@pytest.mark.slow
def test_mcpo_learns_lakeworld_at_paper_settings(tmp_path):
    m = _run("mcpo", tmp_path)
    _clearly_improves(m["safe_return"][:, 0], m["safe_return"][:, -5:].mean(axis=1))
    _check_safe_at_the_end(m)
