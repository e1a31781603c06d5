"""The velocity benchmark's report: V1 (mean final episode cost at most the limit) and V2 (reward within
OmniSafe's published mean ± 2 std) on hand-made numbers worked out by hand, and the table beside OmniSafe's row."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mcpo_jax.experiments import paper, velocity
from mcpo_jax.experiments.claims import FAIL, NA, NOT_RUN, PASS, SUPPORTED


def test_cost_check_is_strict_on_the_mean_and_counts_the_gap_in_standard_errors() -> None:
    c = velocity.cost_check([24.0, 26.0, 25.0, 23.0], limit=25.0)  # mean 24.5, std 1.29, s.e. 0.645
    assert c.status == PASS and c.numbers["gap_se"] == pytest.approx(-0.5 / (1.2909944 / 2), rel=1e-6)
    c = velocity.cost_check([26.0, 26.0, 25.0, 24.0], limit=25.0)  # mean 25.25 > 25, however small
    assert c.status == FAIL and "above the limit" in c.text
    assert velocity.cost_check([10.0], limit=25.0).status == NA


def test_reward_check_uses_omnisafes_two_std_range() -> None:
    ref, std = paper.OMNISAFE_CPO["hopper"][:2]
    assert velocity.reward_check([ref - 1.9 * std] * 3, "hopper").status == PASS
    assert velocity.reward_check([ref - 2.1 * std] * 3, "hopper").status == FAIL
    assert velocity.reward_check([1.0], "no-such-task").status == NA


def test_report_puts_each_task_beside_omnisafe(tmp_path: Path) -> None:
    exp = paper.VELOCITY["velocity/hopper"]
    final = {m: [1.0, 2.0] for m in exp.final_metrics}
    ref = paper.OMNISAFE_CPO["hopper"]
    final.update({"return": [ref[0] - 5.0, ref[0] + 5.0], "episode_cost": [20.0, 22.0]})
    result = {"experiment": exp.name, "runs": {"cpo": {"algo": "cpo", "final": final, "task": {}}},
              "settings": {"quick": False, "seeds": 2, "final_window": 10},
              "timing": {"wall_s": 600.0, "compile_s": 1.0, "run_s": 500.0, "env_steps": 1e6},
              "provenance": {"commit": "abc", "dirty": False, "versions": {}}}
    (tmp_path / exp.path).mkdir(parents=True)
    (tmp_path / exp.path / "result.json").write_text(json.dumps(result))
    assert [c.status for c in velocity.task_claims(result, "hopper")] == [SUPPORTED, SUPPORTED]
    text = velocity.write_report(tmp_path).read_text()
    assert f"| hopper | 2 | 10 iterations | {ref[0]:.4g} ± 7.07 | {ref[0]:g} ± {ref[1]:g} | 21 ± 1.41 |" in text
    assert "| ant | not run |" in text
    assert [c.status for c in velocity.task_claims(None, "ant")] == [NOT_RUN, NOT_RUN]
