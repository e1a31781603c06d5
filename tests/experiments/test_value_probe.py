"""``scripts/value_probe.py``: its returns, known states and head fits against values counted by hand."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("value_probe", ROOT / "scripts" / "value_probe.py")
value_probe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(value_probe)

# one env, 5 steps: an episode that ends unsafe at step 1, then one cut by the batch's end
REWARD = np.array([[1.0], [2.0], [3.0], [4.0], [5.0]])
DONE = np.array([[False], [True], [False], [False], [False]])
UNSAFE = np.array([[False], [True], [False], [False], [False]])


def test_returns_by_hand() -> None:
    g = 0.5
    plain = value_probe.masked_returns(REWARD, DONE, UNSAFE, g, mask_unsafe=False)[:, 0]
    masked = value_probe.masked_returns(REWARD, DONE, UNSAFE, g, mask_unsafe=True)[:, 0]
    assert plain == pytest.approx([1 + g * 2, 2, 3 + g * 4 + g * g * 5, 4 + g * 5, 5])
    assert masked == pytest.approx([1, 0, 3 + g * 4 + g * g * 5, 4 + g * 5, 5])  # the unsafe step's reward out


def test_known_states_by_hand() -> None:
    ok, surv = value_probe.known(DONE, UNSAFE, horizon=2)
    # steps 0-1 end unsafe at step 1 (known); steps 2-4 run to the cut at 5: 3, 2, 1 steps observed
    assert ok[:, 0].tolist() == [True, True, True, True, False]
    assert surv[:, 0].tolist() == [False, False, True, True, False]


def test_head_fit_is_perfect_for_a_model_that_knows_the_rewards() -> None:
    rng = np.random.default_rng(0)
    steps, envs, n = 40, 3, 2
    reward = rng.normal(size=(steps, envs))
    done = np.zeros((steps, envs), bool)
    done[17, 0] = done[30, 1] = True
    unsafe = done.copy()
    g = value_probe.masked_returns(reward, done, unsafe, 0.9, mask_unsafe=True)
    ok, surv = value_probe.known(done, unsafe, horizon=3)
    outs = np.zeros((steps, envs, n + 1))
    for k in range(n):
        outs[: steps - k, :, k] = reward[k:]
    outs[: steps - n, :, n] = g[n:]
    fit = value_probe._head_fit(outs, reward, done, unsafe, g, ok, surv, n)
    assert fit["EV r"] == pytest.approx(1.0) and fit["EV boot"] == pytest.approx(1.0)
    outs[:, :, 0] = 0.0  # a head that predicts nothing explains nothing of its half of the pooled targets
    assert value_probe._head_fit(outs, reward, done, unsafe, g, ok, surv, n)["EV r"] < 0.9


def test_bad_input_is_refused_before_anything_runs(capsys) -> None:
    with pytest.raises(SystemExit):
        value_probe.main(["x", "--seeds", "0"])
    assert "--seeds: must be an integer >= 1, got '0'" in capsys.readouterr().err
