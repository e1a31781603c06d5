"""``scripts/cost_value_probe.py``: a row of its table against values counted by hand, and its bad input."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("cost_value_probe", ROOT / "scripts" / "cost_value_probe.py")
cost_value_probe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cost_value_probe)


def test_summary_against_a_hand_count() -> None:
    vc = np.array([[0.2, 0.4], [0.6, 1.0], [0.8, 0.0]])  # 6 states
    done = np.array([[True, False], [False, True], [True, True]])  # 4 ended episodes
    unsafe = np.array([[True, True], [False, False], [False, True]])  # of which 2 unsafe (one flag not an end)
    row = cost_value_probe.summary(vc, done, unsafe)
    assert row["V_C mean"] == pytest.approx(0.5)
    assert (row["V_C min"], row["V_C max"]) == (0.0, 1.0)
    assert row["V_C median"] == pytest.approx(0.5)  # (0.4 + 0.6) / 2
    assert row["V_C p1"] == pytest.approx(0.01)  # numpy's linear interpolation: 0 + 0.05 * 0.2
    assert (row["ended"], row["ended unsafe"]) == (4.0, 0.5)
    assert np.isnan(cost_value_probe.summary(vc, np.zeros_like(done), unsafe)["ended unsafe"])


@pytest.mark.parametrize("argv, message", [(["x", "--seeds", "0"], "--seeds must be an integer >= 1"),
                                           (["x", "--batches", "2", "--warmup", "2"], "--warmup must be less")])
def test_bad_input_is_refused_before_anything_runs(argv, message, capsys) -> None:
    with pytest.raises(SystemExit):
        cost_value_probe.main(argv)
    assert message in capsys.readouterr().err
