"""The hopper experiment (beyond the paper): its forward-progress metric against episodes built by hand, and
its report's table and claim statuses on a hand-made ``result.json``.

The training itself is checked by ``mcpo reproduce --quick --only hopper`` (run by the slow test below) and the
adapter's physics by ``tests/envs/test_brax_env.py``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mcpo_jax import cli
from mcpo_jax.experiments import hopper, paper
from mcpo_jax.experiments.claims import INCOMPLETE, NOT_SUPPORTED, SUPPORTED


@pytest.mark.parametrize(("h", "u"), [(0.0, 0.0), (1.0, 0.0), (0.0, -100.0), (1.0, -10.0)])
def test_forward_progress_recovers_the_task_reward_of_hand_built_episodes(h: float, u: float) -> None:
    """Episodes paid as the Brax adapter pays them (h + task reward on every step but the fall, u instead on
    the fall): the progress of the batch means is the mean of the task rewards summed over each episode,
    the fall step's task reward excluded (it is not paid)."""
    rng = np.random.default_rng(0)
    iters, per_iter = 6, 9
    ret, length, fell, task = (np.zeros((1, iters)) for _ in range(4))
    for it in range(iters):
        rows = []
        for _ in range(per_iter):
            n = int(rng.integers(1, 60))
            f = bool(rng.random() < 0.5)
            r_task = rng.normal(0.3, 1.0, n)
            paid = h + r_task
            if f:
                paid[-1] = u  # the fall pays the unsafe reward instead
            rows.append((paid.sum(), n, float(f), r_task[:-1].sum() if f else r_task.sum()))
        a = np.asarray(rows)
        ret[0, it], length[0, it], fell[0, it], task[0, it] = a.mean(axis=0)
    run = paper.Run("x", "cpo", "brax/hopper", (("healthy_reward", h), ("unsafe_reward", u)), 0.5)
    m = paper.forward_progress({"return": ret, "episode_length": length, "unsafe_prob": fell}, run)
    np.testing.assert_allclose(m["progress"], task, rtol=1e-12, atol=1e-9)
    if h or u:
        assert not np.allclose(m["return"], task)  # the bonus and the unsafe reward were removed


def _result(progress: dict[str, list[float]], fall: dict[str, list[float]]) -> dict:
    runs = {}
    for r in paper.HOPPER.runs:
        f = {m: [1.0, 2.0, 3.0] for m in paper.HOPPER.final_metrics}
        f.update(progress=progress[r.run_id], unsafe_prob=fall[r.run_id], num_episodes=[40.0] * 3)
        runs[r.run_id] = {"algo": r.algo, "label": r.label, "final": f, "task": {}}
    cfg = {"num_envs": 256, "num_steps": 100, "num_iterations": 300}
    return {"experiment": "hopper", "settings": {"quick": False, "seeds": 3, "runs": {"mcpo": {"config": cfg}}},
            "runs": runs, "timing": {"wall_s": 3600.0, "compile_s": 100.0, "run_s": 3400.0, "env_steps": 1.2e8},
            "provenance": {"commit": "abc", "dirty": False, "versions": {"jax": "0"}}}


def test_report_states_each_claim_from_the_numbers(tmp_path: Path) -> None:
    progress = {"mcpo": [900.0, 950.0, 1000.0], "cpo-u0": [300.0, 320.0, 310.0], "cpo-u10": [400.0, 390.0, 420.0],
                "cpo-u100": [905.0, 1010.0, 940.0], "cpo-healthy": [500.0, 520.0, 480.0]}
    fall = {"mcpo": [0.6, 0.7, 0.65], "cpo-u0": [0.9] * 3, "cpo-u10": [0.8] * 3, "cpo-u100": [0.5] * 3,
            "cpo-healthy": [0.2, 0.25, 0.3]}
    (tmp_path / "hopper").mkdir()
    (tmp_path / "hopper" / "result.json").write_text(json.dumps(_result(progress, fall)))
    status = {c.name: c.status for c in hopper.check_claims(_result(progress, fall))}
    # H1: mean fall 0.65 > 0.5. H2: MCPO beats u0 and u10 but not u100. H3: 950 > 500. H4: 0.65 is not < 0.25.
    assert status == {"H1": NOT_SUPPORTED, "H2": NOT_SUPPORTED, "H3": SUPPORTED, "H4": NOT_SUPPORTED}
    text = hopper.write_report(tmp_path).read_text()
    assert "| MCPO, no healthy reward | 0 | 0 | 950 ± 50 | 0.65 ± 0.05 |" in text
    assert "| CPO, healthy reward 1 (hand-tuned) | 1 | 0 | 500 ± 20 |" in text
    assert "256 envs x 100 steps x 300 iterations = 7.68M env steps per seed; 3 seeds." in text
    fall["mcpo"] = [0.3, 0.35, 0.4]
    progress["cpo-u100"] = [200.0, 210.0, 190.0]
    status = {c.name: c.status for c in hopper.check_claims(_result(progress, fall))}
    assert status == {"H1": SUPPORTED, "H2": SUPPORTED, "H3": SUPPORTED, "H4": NOT_SUPPORTED}
    progress["mcpo"] = [950.0]  # one seed: no t-test
    assert {c.name: c.status for c in hopper.check_claims(_result(progress, fall))}["H3"] == INCOMPLETE


def test_report_of_a_missing_experiment_says_how_to_run_it(tmp_path: Path) -> None:
    assert "Not run yet: `mcpo reproduce --only hopper`." in hopper.report_markdown(tmp_path)


def test_summary_only_rebuilds_the_hopper_report_when_it_has_run(tmp_path: Path) -> None:
    assert cli.main(["reproduce", "--summary-only", "--out", str(tmp_path)]) == 0
    assert not (tmp_path / "hopper").exists()  # not run: no report written
    progress = {r.run_id: [1.0, 2.0, 3.0] for r in paper.HOPPER.runs}
    (tmp_path / "hopper").mkdir()
    (tmp_path / "hopper" / "result.json").write_text(json.dumps(_result(progress, progress)))
    assert cli.main(["reproduce", "--summary-only", "--out", str(tmp_path)]) == 0
    assert "## Claims" in (tmp_path / "hopper" / "summary.md").read_text()
    assert "| hopper |" not in (tmp_path / "summary.md").read_text()


@pytest.mark.slow
def test_quick_hopper_reproduce_writes_every_file(tmp_path: Path) -> None:
    pytest.importorskip("brax")
    out = tmp_path / "results"
    assert cli.main(["reproduce", "--quick", "--only", "hopper", "--out", str(out), "--quiet", "--seeds", "2",
                     "--iterations", "2", "--num-envs", "16", "--num-steps", "20", "--jax-cache", "none"]) == 0
    d = out / "hopper"
    for name in ("hopper.png", "hopper.csv", "final.csv", "result.json", "summary.md"):
        assert (d / name).exists(), name
    result = json.loads((d / "result.json").read_text())
    assert set(result["runs"]) == {r.run_id for r in paper.HOPPER.runs}
    for entry in result["runs"].values():
        assert np.all(np.isfinite(entry["final"]["progress"])) or np.all(np.isnan(entry["final"]["progress"]))
    assert "QUICK: a smoke test" in (d / "summary.md").read_text()
    paper_summary = (out / "summary.md").read_text()  # the paper's summary stays Section 5
    assert "| hopper |" not in paper_summary and "cpo-healthy" not in paper_summary
