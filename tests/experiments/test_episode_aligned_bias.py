"""``scripts/episode_aligned_bias.py``: its estimates against episodes counted by hand (the first-episode mask it
takes from training, ``rollout.first_episodes``, has its loop test in ``tests/algo/test_cost_options.py``)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("episode_aligned_bias", ROOT / "scripts" / "episode_aligned_bias.py")
bias = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bias)


def test_estimates_by_hand() -> None:
    # env 0: falls at step 1 (cost 1), then again at step 3 (cost 1), then runs to the end (cost 0 at step 5);
    # env 1: one episode to the time limit (cost 0); env 2: falls at step 4 (cost 1), the next one is cut
    done = np.zeros((6, 3), bool)
    done[[1, 3, 5], 0] = True
    done[5, 1] = True
    done[4, 2] = True
    cost = np.zeros((6, 3))
    cost[1, 0] = cost[3, 0] = cost[4, 2] = 1.0
    first = np.zeros_like(done)
    first[1, 0] = first[5, 1] = first[4, 2] = True  # each env's first end
    every, first_only, n = bias.estimates(done, first, cost)
    assert every == pytest.approx(3 / 5)  # five ended episodes, three of them falls
    assert first_only == pytest.approx(2 / 3)  # the three first episodes, two of them falls
    assert n == 5


def test_counts_must_be_positive() -> None:
    with pytest.raises(SystemExit):
        bias.main(["results/none", "--batches", "0"])
