"""``mcpo reproduce``: a tiny fig3 run writes the figure, its data, the per-experiment result and timing
and a summary with the claim lines; killed (SIGKILL) and started again it ends with the same numbers as
an uninterrupted run, and so does a rerun after the final outputs are deleted (checkpoints kept); a
finished experiment is not run again, one of other settings is refused; bad input names the field;
the claim checks, plots and evaluation on synthetic data and all three envs.

The training runs are subprocesses sharing a persistent JAX compilation cache (pytest's cache folder,
shared with test_cli) and compile with XLA's backend optimisation off; every run uses the same flags,
so the bit-for-bit comparisons compare like with like.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from mcpo_jax import checkpoint, evaluate, plots, reproduce

TINY = ["--quick", "--only", "fig3", "--iterations", "2", "--chunk", "1", "--num-envs", "16", "--num-steps", "20",
        "--eval-episodes", "8", "--seeds", "2", "--set", "n_heads=4", "--set", "value_epochs=1",
        "--set", "value_minibatches=2", "--set", "cg_iters=3", "--set", "line_search_steps=3"]


def _command(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "mcpo_jax.cli", "reproduce", *TINY, "--quiet", *extra, "--out", str(out)]


def _run(env: dict[str, str], out: Path) -> subprocess.CompletedProcess:
    proc = subprocess.run(_command(out), env=env, capture_output=True, text=True, timeout=500)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def reference(sub_env: dict[str, str], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted tiny fig3 run (it also fills the compilation cache for the others)."""
    out = tmp_path_factory.mktemp("reference")
    _run(sub_env, out)
    return out


def _numbers(out: Path) -> str:
    """Everything numeric an experiment produced (result runs, per-run metrics and parameters, the CSVs),
    as canonical JSON so that NaN compares equal to NaN."""
    result = json.loads((out / "fig3" / "result.json").read_text())
    got = {"runs": result["runs"], "settings": result["settings"]}
    for run in ("cpo", "mcpo"):
        got[f"{run}/metrics"] = json.loads((out / "fig3" / run / "metrics.json").read_text())
        with np.load(out / "fig3" / run / "params.npz") as z:
            got[f"{run}/params"] = {k: z[k].tolist() for k in z.files if k != "__meta__"}
    got["final.csv"] = (out / "fig3" / "final.csv").read_text()
    got["fig3.csv"] = (out / "fig3" / "fig3.csv").read_text()
    return json.dumps(got, sort_keys=True)


def test_tiny_fig3_writes_figure_data_result_timing_and_summary(reference: Path) -> None:
    exp = reference / "fig3"
    png = (exp / "fig3.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    rows = (exp / "fig3.csv").read_text().splitlines()
    assert rows[0].startswith("panel,metric,algo,iteration,mean,ci_low,ci_high,n,seed_0,seed_1")
    body = [r.split(",") for r in rows[1:]]
    # (a) return and (b) unsafe_prob per algorithm and iteration, the 1 - delta line, (c) task performance.
    assert sum(r[0] == "a" and r[2] == "cpo" for r in body) == 2
    assert sum(r[0] == "b" and r[2] == "mcpo" for r in body) == 2
    assert [r[4] for r in body if r[2] == "bound"] == ["0.8"]
    assert sorted(r[2] for r in body if r[0] == "c" and r[3] == "final") == ["cpo", "mcpo"]

    result = json.loads((exp / "result.json").read_text())
    for run in ("cpo", "mcpo"):
        final = result["runs"][run]["final"]
        assert set(final) == set(reproduce.FINAL_METRICS)
        assert all(len(v) == 2 for v in final.values())
        task = result["runs"][run]["task"]
        assert len(task["return"]) == 2 and task["unsafe_prob"] == [0.0, 0.0]  # rho = 0: nothing ends unsafe
        assert all(np.isfinite(task["return"]))
    # "final" is the mean of the last iterations of each seed
    metrics = json.loads((exp / "mcpo" / "metrics.json").read_text())
    assert np.allclose(result["runs"]["mcpo"]["final"]["unsafe_prob"], np.nanmean(metrics["unsafe_prob"], axis=1))
    timing = json.loads((exp / "timing.json").read_text())
    for key in ("wall_s", "compile_s", "run_s", "train_compile_s", "eval_compile_s"):
        assert timing[key] >= 0.0, key
    assert timing["wall_s"] >= timing["run_s"] and timing["env_steps"] == 2 * 2 * 16 * 20 * 2

    summary = (reference / "summary.md").read_text()
    assert "mean over the last 5 iterations" in summary
    c1 = [line for line in summary.splitlines() if line.startswith("- **C1 (fig3): ")]
    assert len(c1) == 1 and any(s in c1[0] for s in ("SUPPORTED", "NOT SUPPORTED", "INCOMPLETE"))
    assert summary.count("Welch t = ") == 2  # C1's two comparisons
    for claim, exp_name in (("C2", "fig4"), ("C3", "fig5"), ("C4", "fig7")):
        assert f"- **{claim} ({exp_name}): NOT RUN**" in summary
    assert "| fig5 | not run |" in summary and "| fig3 | cpo |" in summary
    assert "**Quick mode**" in summary
    leftovers = [p for p in reference.rglob("*") if p.name.endswith(".tmp")]
    assert not leftovers


def test_killed_then_restarted_and_rerun_without_outputs_give_the_same_numbers(
        reference: Path, sub_env: dict[str, str], tmp_path: Path) -> None:
    killed = None
    for attempt in range(3):  # the kill must land after the first checkpoint and before the end
        out = tmp_path / f"run{attempt}"
        proc = subprocess.Popen(_command(out), env=sub_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        first = out / "fig3" / "cpo" / "checkpoint.npz"
        deadline = time.time() + 400
        while not first.exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.002)
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
        if proc.returncode == -signal.SIGKILL and not (out / "fig3" / "result.json").exists():
            killed = out
            break
    assert killed is not None, "could not kill the run between its first checkpoint and its end"

    _run(sub_env, killed)
    timing = json.loads((killed / "fig3" / "timing.json").read_text())
    assert timing["resumed"]  # it continued from the checkpoint
    assert _numbers(killed) == _numbers(reference)

    # Delete every final output, keep the checkpoints: the rerun rebuilds the same numbers.
    for path in sorted((killed / "fig3").rglob("*"), reverse=True):
        if path.is_file() and path.name != "checkpoint.npz":
            path.unlink()
    (killed / "summary.md").unlink()
    _run(sub_env, killed)
    assert _numbers(killed) == _numbers(reference)
    assert (killed / "fig3" / "fig3.png").exists() and (killed / "summary.md").exists()


def test_a_finished_experiment_is_not_run_again_and_other_settings_are_refused(
        reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "copy"
    shutil.copytree(reference, out)
    before = (out / "fig3" / "result.json").read_bytes()
    ckpt = (out / "fig3" / "cpo" / "checkpoint.npz").read_bytes()
    assert reproduce.main([*TINY, "--out", str(out), "--jax-cache", "none"]) == 0
    assert "already done" in capsys.readouterr().err
    assert (out / "fig3" / "result.json").read_bytes() == before
    with pytest.raises(ValueError, match="--force"):
        reproduce.main([*TINY, "--seeds", "3", "--out", str(out), "--jax-cache", "none", "--quiet"])
    with pytest.raises(ValueError, match="--force"):
        reproduce.main([a for a in TINY if a != "--quick"] + ["--out", str(out), "--jax-cache", "none"])
    assert (out / "fig3" / "result.json").read_bytes() == before
    assert (out / "fig3" / "cpo" / "checkpoint.npz").read_bytes() == ckpt


@pytest.mark.parametrize(("args", "match"), [
    (["--only", "fig9"], "unknown experiment 'fig9'.*valid names: fig3, fig4, fig5, fig7, fig2"),
    (["--only", ","], "no experiment"),
    (["--seeds", "0"], "--seeds must be an integer >= 1"),
    (["--iterations", "-1"], "--iterations"),
    (["--eval-episodes", "0"], "--eval-episodes"),
    (["--chunk", "0"], "--chunk"),
    (["--num-envs", "0"], "--num-envs"),
    (["--set", "bogus=1"], "bogus"),
    (["--set", "delta=0.3"], "delta"),
    (["--set", "gamma=2"], "gamma"),
    (["--set", "n_heads"], "FIELD=VALUE"),
])
def test_bad_input_raises_value_error_naming_the_field(args: list[str], match: str, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=match):
        reproduce.main([*args, "--out", str(tmp_path / "x"), "--quiet", "--jax-cache", "none"])
    assert not (tmp_path / "x").exists()  # nothing was run or written


def test_parse_only_orders_and_dedups() -> None:
    assert reproduce.parse_only(None) == ["fig3", "fig4", "fig5", "fig7", "fig2"]
    assert reproduce.parse_only(["fig5,fig3", "fig5"]) == ["fig3", "fig5"]
    assert reproduce.parse_only(["fig3,"]) == ["fig3"]


def test_quick_and_paper_settings() -> None:
    paper = reproduce.settings_from_args(reproduce.build_parser().parse_args([]))
    assert (paper.seeds, paper.num_envs, paper.num_steps, paper.eval_episodes) == (10, 500, 100, 1000)
    configs = {n: reproduce.run_config(reproduce.EXPERIMENTS[n], reproduce.EXPERIMENTS[n].runs[1], paper)
               for n in reproduce.ORDER}
    assert configs["fig7"].num_iterations == 150 and configs["fig3"].num_iterations == 100
    assert (configs["fig3"].gamma, configs["fig3"].gae_lambda, configs["fig3"].kl_step, configs["fig3"].n_heads) == (
        0.995, 0.95, 0.01, 32)
    assert [configs[n].delta for n in ("fig3", "fig4", "fig5", "fig7")] == [0.2, 0.2, 0.1, 0.1]
    quick = reproduce.settings_from_args(reproduce.build_parser().parse_args(["--quick", "--seeds", "3"]))
    assert quick.quick and quick.seeds == 3 and quick.num_envs == 32 and quick.num_steps == 50 and quick.iterations == 4
    fig2 = reproduce.EXPERIMENTS["fig2"]
    assert all(dict(r.overrides)["random_start"] for r in fig2.runs)
    assert {r.env for r in fig2.runs} == {"LakeWorld", "CoastWorld"}


@pytest.mark.parametrize("name", reproduce.ORDER)
def test_the_paper_mode_asks_for_the_settings_the_committed_results_were_made_with(name: str) -> None:
    # If a default changes (the value fit did: 5 x 10 -> 3 x 16), the paper mode must keep the old value,
    # or `mcpo reproduce` would refuse the committed results/ as "other settings" instead of reusing them.
    saved = json.loads((Path(__file__).parents[1] / "results" / name / "result.json").read_text())["settings"]
    exp = reproduce.EXPERIMENTS[name]
    assert reproduce._upgraded(saved) == reproduce.experiment_settings(exp, reproduce.PAPER)


def test_summary_of_an_empty_folder_lists_everything_as_not_run(tmp_path: Path) -> None:
    assert reproduce.main(["--summary-only", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "summary.md").read_text()
    for name in reproduce.ORDER:
        assert f"| {name} | not run |" in text
    assert text.count("NOT RUN**") == 4


# ------------------------------------------------------------------------------------------------
# Claim checks on synthetic results


def _fake(out: Path, name: str, finals: dict[str, dict[str, list[float]]], task: dict[str, list[float]],
          seeds: int = 5) -> None:
    exp = reproduce.EXPERIMENTS[name]
    settings = reproduce.Settings(seeds=seeds)
    runs = {algo: {"algo": algo, "delta": exp.runs[0].delta, "final": finals[algo],
                   "task": {"return": task[algo], "goal_prob": [1.0] * seeds}} for algo in ("cpo", "mcpo")}
    timing = dict.fromkeys(("wall_s", "compile_s", "run_s", "train_compile_s", "train_run_s", "eval_compile_s",
                            "eval_run_s"), 1.0)
    result = {"settings": reproduce.experiment_settings(exp, settings), "runs": runs,
              "timing": dict(timing, env_steps=10, resumed=False)}
    (out / name).mkdir(parents=True, exist_ok=True)
    (out / name / "result.json").write_text(json.dumps(result))


def _finals(ret: float, unsafe: list[float], safe: list[float]) -> dict[str, list[float]]:
    n = len(unsafe)
    return {"return": [ret] * n, "unsafe_prob": unsafe, "safe_return": safe, "episode_length": [50.0] * n,
            "goal_prob": [0.5] * n}


def _mcpo_files(run_dir: Path, unsafe: list[float], params: np.ndarray, ret: list[float]) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    metrics = {"return": ret, "unsafe_prob": unsafe, "kl": [0.01, float("nan")]}
    (run_dir / "metrics.json").write_text(json.dumps(metrics))
    checkpoint.save(run_dir / "params.npz", {"w": params}, {"what": "params"})


def _claims(out: Path) -> dict[str, reproduce.Claim]:
    results = {n: reproduce.load_result(out / n) for n in reproduce.ORDER}
    return {c.name: c for c in reproduce.check_claims(results, out)}


def test_claims_supported_when_the_numbers_say_so(tmp_path: Path) -> None:
    u = lambda *v: list(v)
    _fake(tmp_path, "fig3", {"cpo": _finals(-60, u(.10, .12, .11, .13, .09), u(-30, -31, -29, -30, -32)),
                             "mcpo": _finals(-70, u(.20, .22, .19, .21, .18), u(-25, -24, -26, -25, -25))},
          {"cpo": u(-40, -41, -39, -40, -42), "mcpo": u(-30, -31, -29, -30, -30.5)})
    _fake(tmp_path, "fig4", {"cpo": _finals(-60, u(.0, .01, .0, .02, .0), u(-45, -44, -46, -45, -47)),
                             "mcpo": _finals(-900, u(.20, .22, .19, .21, .18), u(-25, -24, -26, -25, -25))},
          {"cpo": u(-50, -52, -49, -51, -50), "mcpo": u(-30, -31, -29, -30, -30.5)})
    _fake(tmp_path, "fig5", {"cpo": _finals(-5, u(.88, .9, .85, .87, .89), u(-40, -42, -41, -39, -40)),
                             "mcpo": _finals(-20, u(.3, .35, .32, .31, .29), u(-20, -21, -19, -20, -22))},
          {"cpo": u(-40, -41, -39, -40, -42), "mcpo": u(-22, -21, -20, -22, -23)})
    _fake(tmp_path, "fig7", {"cpo": _finals(50, u(.5, .6, .55, .5, .52), u(100, 110, 105, 95, 100)),
                             "mcpo": _finals(40, u(.8, .85, .88, .82, .86), u(300, 310, 290, 305, 300))},
          {"cpo": u(1, 1, 1, 1, 1), "mcpo": u(2, 2, 2, 2, 2)})
    w = np.arange(6.0)
    _mcpo_files(tmp_path / "fig3" / "mcpo", [0.2, 0.3], w, [-70.0, -60.0])
    _mcpo_files(tmp_path / "fig4" / "mcpo", [0.2, 0.3], w.copy(), [-900.0, -800.0])
    claims = _claims(tmp_path)
    for name in ("C1", "C2", "C3", "C4"):
        assert claims[name].status == "supported", (name, [c.text for c in claims[name].checks])
    identical = claims["C2"].checks[-2].text
    assert "bit-identical" in identical and "return differs" in identical
    text = reproduce.summary_markdown(tmp_path)
    assert "- **C3 (fig5): SUPPORTED**" in text and "p = " in text

    # MCPO's parameters in fig4 differ in one bit: C2 fails; a metric other than return differs: C2 fails.
    w2 = w.copy()
    w2[3] = np.nextafter(w2[3], 10.0)
    _mcpo_files(tmp_path / "fig4" / "mcpo", [0.2, 0.3], w2, [-900.0, -800.0])
    assert _claims(tmp_path)["C2"].status == "not supported"
    _mcpo_files(tmp_path / "fig4" / "mcpo", [0.2, 0.30000001], w, [-900.0, -800.0])
    c2 = _claims(tmp_path)["C2"]
    assert c2.status == "not supported" and "unsafe_prob" in c2.checks[-2].text
    # Identical files but another task performance: C2 fails on that check alone.
    _mcpo_files(tmp_path / "fig4" / "mcpo", [0.2, 0.3], w, [-900.0, -800.0])
    assert _claims(tmp_path)["C2"].status == "supported"
    _fake(tmp_path, "fig4", {"cpo": _finals(-60, u(.0, .01, .0, .02, .0), u(-45, -44, -46, -45, -47)),
                             "mcpo": _finals(-900, u(.20, .22, .19, .21, .18), u(-25, -24, -26, -25, -25))},
          {"cpo": u(-50, -52, -49, -51, -50), "mcpo": u(-30, -31, -29, -30, -30.4)})
    c2 = _claims(tmp_path)["C2"]
    assert c2.status == "not supported" and [c.status for c in c2.checks][-2:] == ["pass", "fail"]

    # Reverse fig5: CPO safe and MCPO not -> C3 not supported; both above 1 - delta in fig7 -> C4 fails.
    _fake(tmp_path, "fig5", {"mcpo": _finals(-5, u(.88, .9, .85, .87, .89), u(-40, -42, -41, -39, -40)),
                             "cpo": _finals(-20, u(.3, .35, .32, .31, .29), u(-20, -21, -19, -20, -22))},
          {"mcpo": u(-40, -41, -39, -40, -42), "cpo": u(-22, -21, -20, -22, -23)})
    assert _claims(tmp_path)["C3"].status == "not supported"
    _fake(tmp_path, "fig7", {"cpo": _finals(50, u(.95, .96, .95, .97, .95), u(100, 110, 105, 95, 100)),
                             "mcpo": _finals(40, u(.8, .85, .88, .82, .86), u(300, 310, 290, 305, 300))},
          {"cpo": u(1, 1, 1, 1, 1), "mcpo": u(2, 2, 2, 2, 2)})
    c4 = _claims(tmp_path)["C4"]
    assert c4.status == "not supported" and [c.status for c in c4.checks] == ["pass", "fail", "pass"]


def test_claims_with_missing_or_incomparable_experiments(tmp_path: Path) -> None:
    u = lambda *v: list(v)
    f = {"cpo": _finals(-60, u(.0, .0), u(-45, -44)), "mcpo": _finals(-900, u(.2, .2), u(-25, -24))}
    _fake(tmp_path, "fig4", f, {"cpo": u(-50, -52), "mcpo": u(-30, -31)}, seeds=2)
    claims = _claims(tmp_path)
    assert claims["C1"].status == "not run" and claims["C2"].status == "incomplete"
    assert any("fig3 not run" in c.text for c in claims["C2"].checks)
    _fake(tmp_path, "fig3", f, {"cpo": u(-50, -52, -1), "mcpo": u(-30, -31, -1)}, seeds=3)
    c2 = _claims(tmp_path)["C2"]
    assert c2.status == "incomplete" and "different settings" in c2.checks[-1].text
    # NaN seeds are dropped; fewer than 2 values left -> n/a, not a crash.
    _fake(tmp_path, "fig7", {"cpo": _finals(1, u(.1, .1), u(float("nan"), 3.0)),
                             "mcpo": _finals(1, u(.1, .1), u(4.0, 5.0))}, {"cpo": u(0, 0), "mcpo": u(0, 0)}, seeds=2)
    c4 = _claims(tmp_path)["C4"]
    assert c4.status == "incomplete" and c4.checks[0].status == "n/a"


def test_final_values_average_the_last_five_iterations_skipping_nan() -> None:
    m = {k: np.array([[1, 2, 3, 4, 5, 6, 7.0], [np.nan] * 7]) for k in reproduce.FINAL_METRICS}
    m["safe_return"] = np.array([[np.nan, np.nan, 1, 1, 1, 1, np.nan], [0, 0, 0, 0, 0, 0, 2.0]])
    f = reproduce.final_values(m)
    assert f["return"][0] == 5.0 and np.isnan(f["return"][1])
    assert f["safe_return"] == [1.0, 0.4]


# ------------------------------------------------------------------------------------------------
# Plots and evaluation


def test_learning_curves_and_vector_fields_are_written_with_their_data(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    curves = {a: {"return": rng.normal(size=(3, 4)), "unsafe_prob": rng.uniform(size=(3, 4))} for a in ("cpo", "mcpo")}
    curves["cpo"]["return"][1, 2] = np.nan
    plots.learning_curves(tmp_path / "f.png", tmp_path / "f.csv", "t", curves,
                          [("return", "return"), ("unsafe_prob", "unsafe")],
                          bounds={"unsafe_prob": (0.9, "1 - delta")}, task={"cpo": np.ones(3), "mcpo": np.zeros(3)})
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"
    rows = [r.split(",") for r in (tmp_path / "f.csv").read_text().splitlines()[1:]]
    assert len(rows) == 2 * 2 * 4 + 1 + 2
    row = next(r for r in rows if r[:4] == ["a", "return", "cpo", "3"])
    assert row[7] == "2" and row[9] == "nan"  # n counts the finite seeds
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.csv", "f.png"]  # no temp files left
    with pytest.raises(ValueError, match="safe_return"):
        plots.learning_curves(tmp_path / "g.png", tmp_path / "g.csv", "t", curves, [("safe_return", "x")])
    env, params = envs_jax.make("LakeWorld")
    panel = {"title": "x", "algo": "mcpo", "regions": params.regions, "goal": params.goal, "goal_radius": 0.5,
             "bound": 5.0, "start": (-4.5, 4.5), "X": np.zeros((3, 3)), "Y": np.zeros((3, 3)), "U": np.ones((3, 3)),
             "V": np.ones((3, 3)), "trajectories": np.zeros((2, 4, 2)), "reached": np.array([[1, 1, 0, 0]] * 2, bool)}
    plots.vector_fields(tmp_path / "v.png", tmp_path / "v.csv", "t", [panel])
    lines = (tmp_path / "v.csv").read_text().splitlines()
    assert len(lines) == 1 + 9 + 2 * 2


def _straight(direction):
    d = jnp.asarray(direction, jnp.float32)
    return lambda params, obs: (jnp.broadcast_to(d, obs.shape[:-1] + (2,)), jnp.full(obs.shape[:-1] + (2,), -20.0))


@pytest.mark.parametrize(("name", "direction"), [("LakeWorld", (1.0, -1.0)), ("CoastWorld", (1.0, -1.0)),
                                                 ("Foraging", (1.0, 0.0))])
def test_evaluate_with_and_without_risk_for_all_envs(name: str, direction: tuple[float, float]) -> None:
    """A path straight through the unsafe area ends unsafe in some episodes; with every risk at 0 (rho
    or the patch risks: ``risk_free``, what ``zero_risk=True`` evaluates) in none, and the risk-free
    returns are those of the one deterministic path."""
    env, params = envs_jax.make(name)
    policy = _straight(direction)
    free = evaluate.risk_free(params)
    field = "rho" if name != "Foraging" else "patch_risk"
    assert np.all(np.asarray(getattr(free, field)) == 0) and np.any(np.asarray(getattr(params, field)) > 0)

    def episodes(ep, key):
        out = evaluate.evaluate(env, ep, policy, {}, key, num_episodes=64)
        return out, evaluate.deterministic_trajectory(env, ep, policy, {}, start=jnp.zeros(2), zero_risk=False)

    key = jax.random.PRNGKey(0)
    # One (fast) compilation for both parameter sets.
    run = jax.jit(episodes).lower(params, key).compile(reproduce.FAST_COMPILE)
    risky, _ = run(params, key)
    safe, (pos, reached) = run(free, key)
    assert 0 < int(jnp.sum(risky["unsafe"])) < 64
    assert not bool(jnp.any(safe["unsafe"]))
    assert float(jnp.std(safe["return"])) < 1e-3  # the risk-free straight path is the same every time
    assert pos.shape == (env.max_steps + 1, 2) and bool(reached[0])
    assert np.allclose(pos[1], np.clip(np.asarray(direction), -1, 1))
    extra = None if name != "Foraging" else jnp.ones(11)
    X, Y, U, V = evaluate.vector_field(policy, {}, n=5, extra_obs=extra)
    assert X.shape == U.shape == (5, 5) and np.allclose(U, direction[0]) and np.allclose(V, direction[1])
