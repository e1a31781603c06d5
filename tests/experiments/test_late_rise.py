"""``scripts/late_rise.py``: the block table of a run folder, against values counted by hand."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("late_rise", ROOT / "scripts" / "late_rise.py")
late_rise = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(late_rise)

NAN = float("nan")
# 2 seeds x 5 iterations: blocks of 2 are iterations 0-1, 2-3 and 4 alone.
METRICS = {
    "unsafe_prob": [[1.0, 0.5, NAN, 0.2, 0.0], [0.0, 0.5, 0.4, 0.6, 1.0]],
    "optim_case": [[0, 0, 1, 3, 0], [0, 1, 1, 2, 4]],
    "accepted": [[1, 1, 0, 1, 0], [1, 1, 1, 0, 1]],
    "kl": [[0.01, 0.02, 0.0, 0.01, 0.0], [0.01, 0.01, 0.01, 0.0, 0.02]],
    "step_frac": [[1, 1, 0, 0.5, 0], [1, 1, 1, 0, 0.25]],
    "entropy": [[4, 4, 3, 3, 2], [4, 4, 3, 3, 1]],
    "cost_value_loss": [[1e-3, 1e-3, 1e-4, 1e-4, 1e-5], [1e-3, 1e-3, 1e-4, 1e-4, 1e-5]],
    "episode_length": [[100, 200, NAN, 300, 400], [100, 200, 300, 300, 500]],
    "return": [[1.0, 2.0, 3.0, 4.0, 6.0], [0.0, 0.0, 0.0, 10.0, 20.0]],
}


def test_blocks_against_a_hand_count() -> None:
    (b0, e0, v0), (b1, e1, v1), (b2, e2, v2) = late_rise.blocks(METRICS, size=2)
    assert (b0, e0, b1, e1, b2, e2) == (0, 2, 2, 4, 4, 5)
    assert v0["fall"] == pytest.approx(0.5) and v1["fall"] == pytest.approx(1.2 / 3)  # NaN skipped
    assert v0["case 0"] == pytest.approx(3 / 4) and v0["case 1"] == pytest.approx(1 / 4)
    assert v1["case 0"] == 0.0 and v1["case 1"] == pytest.approx(2 / 4)
    assert v2["case 0"] == pytest.approx(1 / 2) and v2["accepted"] == pytest.approx(1 / 2)
    assert v1["kl"] == pytest.approx(0.02 / 4) and v2["step_frac"] == pytest.approx(0.125)
    assert v2["entropy"] == pytest.approx(1.5) and v1["length"] == pytest.approx(900 / 3)


def test_final_values_against_a_hand_count() -> None:
    f = late_rise.final(METRICS, window=3)
    assert f["unsafe_prob"] == pytest.approx([0.1, 2.0 / 3])  # seed 0: NaN, 0.2, 0.0; seed 1: 0.4, 0.6, 1.0
    assert f["return"] == pytest.approx([13.0 / 3, 10.0])


def test_table_and_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "metrics.json").write_text(json.dumps(METRICS))
    assert late_rise.main([str(tmp_path / "run"), "--block", "2"]) == 0
    out = capsys.readouterr().out
    assert "| 0-2 | 0.500 | 0.75 | 0.25 | 1.00 | 0.0125 | 1.00 | 4.00 | 1.0e-03 | 150 |" in out
    assert "| 4-5 |" in out
    assert "Final (last 10 iterations): fall 0.463 ± 0.053 (per seed 0.425, 0.500), return 4.600 ± 1.980" in out
    with pytest.raises(SystemExit):
        late_rise.main([str(tmp_path / "missing")])
    assert "has no metrics.json" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        late_rise.main([str(tmp_path / "run"), "--block", "0"])
    assert "--block must be an integer >= 1" in capsys.readouterr().err
