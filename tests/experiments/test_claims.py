"""mcpo_jax.experiments.claims on synthetic results written to a temporary folder: effect sizes next to
the Welch tests, "significant but negligible" effects, strict bounds with the binomial standard error,
missing experiments, the fig3/fig4 identical-run check and the summary's provenance lines."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.stats

from mcpo_jax.experiments import claims, summary
from mcpo_jax.experiments.paper import EXPERIMENTS, ORDER
from mcpo_jax.experiments.stored import load_result

NUM_ENVS, NUM_STEPS = 500, 100


def _settings(name: str, seeds: int) -> dict[str, Any]:
    exp = EXPERIMENTS[name]
    runs = {run.run_id: {"config": {"algo": run.algo, "num_envs": NUM_ENVS, "num_steps": NUM_STEPS,
                                    "num_iterations": exp.iterations, "delta": run.delta},
                         "env": run.env, "env_overrides": run.env_overrides(), "seeds": seeds, "seed0": 0}
            for run in exp.runs}
    return {"experiment": name, "quick": False, "seeds": seeds, "seed0": 0, "eval_episodes": 1000,
            "eval_seed": 20200, "final_window": 5, "runs": runs}


def _finals(unsafe: list[float], safe: list[float] | None = None, num_episodes: float | None = None,
            length: float = 50.0) -> dict[str, list[float]]:
    n = len(unsafe)
    f = {"return": [-60.0] * n, "unsafe_prob": unsafe, "safe_return": safe if safe is not None else [-30.0] * n,
         "episode_length": [length] * n, "goal_prob": [0.5] * n}
    if num_episodes is not None:
        f["num_episodes"] = [num_episodes] * n
    return f


def _write(out: Path, name: str, finals: dict[str, dict[str, list[float]]], task: dict[str, list[float]],
           provenance: dict[str, Any] | None = None) -> dict[str, Any]:
    seeds = len(task["cpo"])
    delta = EXPERIMENTS[name].runs[0].delta
    runs = {algo: {"algo": algo, "env": EXPERIMENTS[name].runs[0].env, "env_overrides": {}, "delta": delta,
                   "final": finals[algo],
                   "task": {"return": task[algo], "goal_prob": [1.0] * seeds, "unsafe_prob": [0.0] * seeds,
                            "length": [40.0] * seeds}}
            for algo in ("cpo", "mcpo")}
    timing = dict.fromkeys(("wall_s", "compile_s", "run_s", "train_compile_s", "train_run_s", "eval_compile_s",
                            "eval_run_s"), 1.0)
    result = {"settings": _settings(name, seeds), "runs": runs, "timing": dict(timing, env_steps=10, resumed=False)}
    if provenance is not None:
        result["provenance"] = provenance
    (out / name).mkdir(parents=True, exist_ok=True)
    (out / name / "result.json").write_text(json.dumps(result))
    return result


def _claims(out: Path) -> dict[str, claims.Claim]:
    results = {n: load_result(out / n) for n in ORDER}
    return {c.name: c for c in claims.check_claims(results, out)}


def _ci_by_hand(a: list[float], b: list[float], level: float = 0.95) -> tuple[float, float, float]:
    x, y = np.asarray(a), np.asarray(b)
    va, vb = x.var(ddof=1) / x.size, y.var(ddof=1) / y.size
    dof = (va + vb) ** 2 / (va**2 / (x.size - 1) + vb**2 / (y.size - 1))
    half = scipy.stats.t.ppf((1 + level) / 2, dof) * math.sqrt(va + vb)
    d = x.mean() - y.mean()
    return d, d - half, d + half


# fig5 (C3) with large effects everywhere.
FIG5_CPO_UNSAFE = [0.88, 0.90, 0.85, 0.87, 0.89]
FIG5_MCPO_UNSAFE = [0.30, 0.35, 0.32, 0.31, 0.29]
FIG5_TASK = {"cpo": [-88.70, -88.74, -88.72, -88.75, -88.73], "mcpo": [-52.0, -52.9, -51.8, -52.3, -52.35]}


def _fig5(out: Path, task: dict[str, list[float]] | None = None, **kw: Any) -> dict[str, Any]:
    return _write(out, "fig5", {"cpo": _finals(FIG5_CPO_UNSAFE, [-40, -42, -41, -39, -40], 4000.0),
                                "mcpo": _finals(FIG5_MCPO_UNSAFE, [-20, -21, -19, -20, -22], 4000.0)},
                  task or FIG5_TASK, **kw)


def test_a_large_effect_is_supported_with_its_confidence_interval(tmp_path: Path) -> None:
    _fig5(tmp_path)
    c3 = _claims(tmp_path)["C3"]
    assert c3.status == claims.SUPPORTED == "supported", [c.text for c in c3.checks]
    assert [c.status for c in c3.checks] == ["pass"] * 4
    task = c3.checks[3]
    diff, lo, hi = _ci_by_hand(FIG5_TASK["mcpo"], FIG5_TASK["cpo"])
    assert task.numbers["diff"] == pytest.approx(diff, rel=1e-12)
    assert task.numbers["ci_low"] == pytest.approx(lo, rel=1e-9)
    assert task.numbers["ci_high"] == pytest.approx(hi, rel=1e-9)
    ref = scipy.stats.ttest_ind(FIG5_TASK["mcpo"], FIG5_TASK["cpo"], equal_var=False, alternative="greater")
    assert task.numbers["p"] == pytest.approx(ref.pvalue, rel=1e-8)
    # The sentence carries the same numbers.
    assert task.text.startswith("MCPO task performance > CPO: -52.27 ± ")
    assert f"difference {diff:+.4g} [95% CI {lo:.4g}, {hi:.4g}]" in task.text
    assert f"p = {ref.pvalue:.3g} (one-sided) -> pass" in task.text
    # The "less" direction: CPO unsafe_prob > MCPO's tested the other way fails (p near 1).
    flipped = claims.compare("CPO unsafe_prob", FIG5_CPO_UNSAFE, "MCPO", FIG5_MCPO_UNSAFE, "less")
    assert flipped.status == "fail" and flipped.numbers["p"] > 0.99


def test_a_significant_but_tiny_difference_is_a_negligible_effect(tmp_path: Path) -> None:
    # MCPO -88.73 vs CPO -88.77 with a tiny spread: p << 0.05 but the difference is 0.05% of the magnitude.
    task = {"cpo": [-88.771, -88.769, -88.770, -88.772, -88.768], "mcpo": [-88.731, -88.729, -88.730, -88.732, -88.728]}
    _fig5(tmp_path, task)
    c3 = _claims(tmp_path)["C3"]
    check = c3.checks[3]
    ref = scipy.stats.ttest_ind(task["mcpo"], task["cpo"], equal_var=False, alternative="greater")
    assert ref.pvalue < 1e-6
    assert check.status == claims.NEGLIGIBLE == "negligible"
    assert "-> significant but negligible" in check.text
    assert c3.status == claims.SUPPORTED_NEGLIGIBLE == "supported, negligible effect"
    # A failed check still wins over a negligible one.
    assert claims.claim_status([check, claims.Check("x", "fail")]) == "not supported"
    assert claims.claim_status([check, claims.Check("x", "n/a")]) == "incomplete"


def test_the_negligible_threshold_is_one_percent_of_the_larger_magnitude() -> None:
    # |diff| = 0.995: below 1% of 100 (negligible), above 1% of 99.005 (a smaller-magnitude rule would pass it).
    jitter = np.array([-2e-3, -1e-3, 0.0, 1e-3, 2e-3])
    a, b = list(-99.005 + jitter), list(-100.0 + jitter)
    assert claims.compare("a", a, "b", b, "greater").status == "negligible"
    # |diff| = 1.1 > 1% of 100: a real effect.
    assert claims.compare("a", list(-98.9 + jitter), "b", b, "greater").status == "pass"
    # Not significant: a fail however large the difference looks.
    assert claims.compare("a", [0.0, 10.0, -10.0], "b", [-1.0, -11.0, 9.0], "greater").status == "fail"
    # Near 0 the threshold shrinks with the means: 0.002 is large next to magnitudes of 0.001.
    assert claims.compare("a", [1e-3, 1.1e-3, 0.9e-3], "b", [-1e-3, -1.1e-3, -0.9e-3], "greater").status == "pass"


def test_a_failing_bound_reports_the_binomial_standard_error(tmp_path: Path) -> None:
    # fig7 (C4): MCPO ends at mean unsafe_prob 0.902 > 1 - delta = 0.9, with 3000 episodes per iteration.
    safe = {"cpo": [100, 110, 105, 95, 100], "mcpo": [300, 310, 290, 305, 300]}
    _write(tmp_path, "fig7", {"cpo": _finals([0.5, 0.6, 0.55, 0.5, 0.52], safe["cpo"], 3000.0),
                              "mcpo": _finals([0.900, 0.903, 0.904, 0.901, 0.902], safe["mcpo"], 3000.0)},
           {"cpo": [1.0] * 5, "mcpo": [2.0] * 5})
    c4 = _claims(tmp_path)["C4"]
    assert c4.status == "not supported" and [c.status for c in c4.checks] == ["pass", "pass", "fail"]
    se = math.sqrt(0.9 * 0.1 / 3000)  # 0.00548
    text = c4.checks[2].text
    assert "mean 0.902 (max 0.904 over seeds) > 0.9, required <= 0.9 -> fail" in text, text
    assert f"(excess 0.002, within one iteration's binomial s.e. {se:.2g} (3000 episodes))" in text, text
    assert c4.checks[2].numbers["se"] == pytest.approx(se, rel=1e-12)
    # Beyond one s.e.: 0.92 is 0.02 over, 3.65 s.e.
    beyond = claims.bound_check("MCPO", [0.92] * 3, "<=", 0.9, "unsafe", 3000.0)
    assert beyond.status == "fail" and f"excess 0.02, beyond one iteration's binomial s.e. {se:.2g}" in beyond.text
    assert f"{0.02 / se:.3g} s.e." in beyond.text
    # 1.46 s.e. over is beyond one s.e. too.
    assert "excess 0.008, beyond one" in claims.bound_check("MCPO", [0.908] * 3, "<=", 0.9, "unsafe", 3000.0).text
    # Strict: a mean just below the bound passes, with its margin.
    assert claims.bound_check("MCPO", [0.8999] * 3, "<=", 0.9, "unsafe", 3000.0).status == "pass"
    # A ">=" bound falls short: shortfall, and the fallback n = num_envs * num_steps / episode length.
    _write(tmp_path, "fig5", {"cpo": _finals([0.79, 0.78, 0.80, 0.79, 0.79], length=50.0),
                              "mcpo": _finals(FIG5_MCPO_UNSAFE, length=50.0)}, FIG5_TASK)
    c3 = _claims(tmp_path)["C3"]
    n = NUM_ENVS * NUM_STEPS / 50.0  # 1000 episodes
    se3 = math.sqrt(0.8 * 0.2 / n)  # 0.0126
    assert c3.status == "not supported" and c3.checks[0].status == "fail"
    assert f"(shortfall 0.01, within one iteration's binomial s.e. {se3:.2g} (1000 episodes))" in c3.checks[0].text


def test_missing_experiments_are_not_run_and_missing_comparisons_incomplete(tmp_path: Path) -> None:
    assert {c.name: c.status for c in claims.check_claims({}, tmp_path)} == dict.fromkeys(
        ("C1", "C2", "C3", "C4"), "not run")
    _write(tmp_path, "fig4", {"cpo": _finals([0.0, 0.01, 0.0]), "mcpo": _finals([0.2, 0.21, 0.19])},
           {"cpo": [-50.0, -52.0, -51.0], "mcpo": [-30.0, -31.0, -30.5]})
    got = _claims(tmp_path)
    assert got["C1"].status == "not run" and got["C1"].checks == []
    assert got["C2"].status == "incomplete" and any("fig3 not run" in c.text for c in got["C2"].checks)
    # NaN seeds are dropped; fewer than 2 values left -> n/a, not a crash.
    nan = float("nan")
    check = claims.compare("a", [nan, 3.0], "b", [4.0, 5.0], "greater")
    assert check.status == "n/a" and "too few seeds" in check.text


def _run_folder(path: Path, metrics: dict[str, Any], params: dict[str, np.ndarray], meta: str) -> None:
    path.mkdir(parents=True, exist_ok=True)
    (path / "metrics.json").write_text(json.dumps(metrics))
    arrays = dict(params, __meta__=np.frombuffer(meta.encode(), dtype=np.uint8))
    np.savez(path / "params.npz", **arrays)


def test_identical_runs_compares_metrics_and_parameters_bit_for_bit(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    w = np.linspace(0.0, 1.0, 6).reshape(2, 3)
    base = {"unsafe_prob": [0.2, 0.3], "kl": [0.01, float("nan")], "return": [-70.0, -60.0]}
    _run_folder(a, base, {"leaf_00000": w, "leaf_00001": np.arange(3)}, '{"run": "a"}')
    # Another return and another __meta__ entry: still the same run.
    _run_folder(b, dict(base, **{"return": [-900.0, -800.0]}), {"leaf_00000": w.copy(), "leaf_00001": np.arange(3)},
                '{"run": "b"}')
    check = claims.identical_runs(a, b, "B == A")
    assert check.status == "pass", check.text
    assert "2/2 metrics apart from return bit-identical" in check.text and "return differs" in check.text
    # One parameter one ulp off: fail.
    w2 = w.copy()
    w2[1, 2] = np.nextafter(w2[1, 2], 2.0)
    _run_folder(b, base, {"leaf_00000": w2, "leaf_00001": np.arange(3)}, "{}")
    check = claims.identical_runs(a, b, "B == A")
    assert check.status == "fail" and "parameters differ" in check.text
    # A metric other than return differs: fail, naming it.
    _run_folder(b, dict(base, unsafe_prob=[0.2, 0.30000000000000004]), {"leaf_00000": w, "leaf_00001": np.arange(3)},
                "{}")
    check = claims.identical_runs(a, b, "B == A")
    assert check.status == "fail" and "(differ: unsafe_prob)" in check.text
    # A missing array: fail; a missing folder: n/a.
    _run_folder(b, base, {"leaf_00000": w}, "{}")
    assert claims.identical_runs(a, b).status == "fail"
    assert claims.identical_runs(a, tmp_path / "missing").status == "n/a"


PROVENANCE = {"commit": "0123456789abcdef0123456789abcdef01234567", "dirty": True,
              "versions": {"python": "3.11.9", "numpy": "1.26.4", "jax": "0.4.30", "flax": "0.8.5", "optax": "0.2.3"}}


def test_summary_has_provenance_lines_and_negligible_statuses(tmp_path: Path) -> None:
    negligible = {"cpo": [-88.771, -88.769, -88.770, -88.772, -88.768],
                  "mcpo": [-88.731, -88.729, -88.730, -88.732, -88.728]}
    _fig5(tmp_path, negligible, provenance=PROVENANCE)
    # fig3 and fig4 with the same MCPO run (C2 supported) and no provenance recorded.
    f3 = {"cpo": _finals([0.10, 0.12, 0.11], num_episodes=2000.0), "mcpo": _finals([0.20, 0.22, 0.19])}
    _write(tmp_path, "fig3", f3, {"cpo": [-40.0, -41.0, -39.0], "mcpo": [-30.0, -31.0, -29.0]})
    _write(tmp_path, "fig4", {"cpo": _finals([0.0, 0.01, 0.0]), "mcpo": f3["mcpo"]},
           {"cpo": [-50.0, -52.0, -49.0], "mcpo": [-30.0, -31.0, -29.0]})
    for name in ("fig3", "fig4"):
        _run_folder(tmp_path / name / "mcpo", {"unsafe_prob": [0.2], "return": [float(name[-1])]},
                    {"leaf_00000": np.ones(3)}, "{}")
    text = summary.summary_markdown(tmp_path)
    assert ("- fig5: commit 0123456789abcdef0123456789abcdef01234567 with uncommitted changes; "
            "python 3.11.9, jax 0.4.30, flax 0.8.5, optax 0.2.3, numpy 1.26.4") in text
    assert "- fig3: not recorded" in text and "- fig4: not recorded" in text
    assert "- fig7: not run" in text and "- fig2: not run" in text
    assert "- **C3 (fig5): SUPPORTED, NEGLIGIBLE EFFECT**" in text
    assert "- **C2 (fig4): SUPPORTED**." in text
    assert "- **C1 (fig3): SUPPORTED**." in text and "- **C4 (fig7): NOT RUN**" in text
    assert "[negligible] MCPO task performance > CPO" in text and "95% CI" in text
    lowered = text.lower()
    assert not any(word in lowered for word in ("session", "issue", "last time"))
    path = summary.write_summary(tmp_path)
    assert path == tmp_path / "summary.md" and path.read_text() == text
    # A clean tree with only some versions recorded.
    assert summary.result_provenance({"provenance": {"commit": "abc", "dirty": False, "versions": {"jax": "0.4"}}}) == (
        "commit abc; jax 0.4")


def test_the_shipped_reports_regenerate_from_the_committed_results(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """``summary.md`` and the reports beyond the paper, rebuilt from the committed results (result.json, run
    folders' eval.json and metrics, the two MCPO parameter files C2 compares), are the committed files to the
    byte: the reports say what the results hold (a report whose text or numbers changed without a rerun fails)."""
    import shutil

    from mcpo_jax.experiments import diagnosis, locomotion, velocity
    from mcpo_jax.experiments.summary import write_summary

    root = Path(__file__).resolve().parents[2] / "results"
    shutil.copytree(root, tmp_path / "results", ignore=shutil.ignore_patterns("*.npz", "*.png", "*.csv"))
    for fig in ("fig3", "fig4"):
        shutil.copy(root / fig / "mcpo" / "params.npz", tmp_path / "results" / fig / "mcpo" / "params.npz")
    monkeypatch.chdir(tmp_path)  # the reports name the folder they were made from: `results`, as committed
    for name, write in (("summary.md", write_summary), ("diagnosis/summary.md", diagnosis.write_report),
                        ("locomotion/summary.md", locomotion.write_report),
                        ("velocity/summary.md", velocity.write_report)):
        write(Path("results"))
        assert (tmp_path / "results" / name).read_text() == (root / name).read_text(), name
