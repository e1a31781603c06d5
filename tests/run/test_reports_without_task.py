"""Reports of runs whose env has no risk-free variant (no ``task`` part) and of iterations where every
episode ended unsafe (``safe_return`` NaN although episodes ended)."""

from __future__ import annotations

import math

import numpy as np

from mcpo_jax.algo.evaluate import EVAL_FIELDS
from mcpo_jax.report import sweep_report
from mcpo_jax.runner.progress import last_means


def test_last_means_reports_nan_safe_return_when_every_episode_ended_unsafe() -> None:
    m = {"return": np.array([[1.0, -5.0], [2.0, -7.0]]), "unsafe_prob": np.array([[0.5, 1.0], [0.2, 1.0]]),
         "safe_return": np.array([[1.0, np.nan], [2.0, np.nan]])}
    got = last_means(m, ("return", "unsafe_prob", "safe_return"))
    assert got["return"] == -6.0 and got["unsafe_prob"] == 1.0 and math.isnan(got["safe_return"])
    none_ended = {k: np.full((2, 2), np.nan) for k in m}
    assert last_means(none_ended, ("return", "unsafe_prob", "safe_return")) is None
    one_seed = dict(m, **{"return": np.array([[1.0, np.nan], [2.0, 4.0]])})  # NaN seeds are skipped
    assert last_means(one_seed)["return"] == 4.0


def test_sweep_reports_without_a_task_part() -> None:
    shape, seeds, iters = (2,), 3, 4
    rng = np.random.default_rng(0)
    metrics = {k: rng.normal(size=shape + (seeds, iters)) for k in
               ("return", "unsafe_prob", "safe_return", "cost_estimate", "goal_prob")}
    res = {"axes": ["unsafe_reward"], "grid": {"unsafe_reward": [0.0, -10.0]}, "shape": list(shape), "seeds": seeds,
           "spec": {"seed0": 5}, "metrics": metrics, "params": {"w": np.zeros(shape + (seeds, 2))},
           "eval": {f: rng.normal(size=shape + (seeds,)) for f in EVAL_FIELDS}}
    rows = sweep_report.summary_rows({"cpo": res})
    assert len(rows) == 6 and [r["seed"] for r in rows[:3]] == [5, 6, 7]
    assert all(math.isnan(r["task_return"]) for r in rows)
    assert rows[4]["eval_unsafe_prob"] == res["eval"]["unsafe_prob"][1, 1]
    points = sweep_report.point_summary({"cpo": res})
    assert len(points) == 2 and math.isnan(points[0]["task_return"])
    np.testing.assert_allclose(points[1]["eval_return"], res["eval"]["return"][1].mean())
