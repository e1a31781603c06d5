"""``mcpo reproduce`` (``mcpo_jax.experiments.reproduce``): a tiny fig3 run writes the figure, its data, the
per-experiment result and timing and a summary with the claim lines; killed (SIGKILL) and started again, with
the final outputs of its finished run deleted (checkpoints kept), it ends with the same numbers as an
uninterrupted run; a finished experiment is not run again, one of other settings is refused; bad input names
the field; plots and evaluation on synthetic data and all three envs. (The claim checks themselves are
tested on synthetic results in test_claims.py.)

The training runs are subprocesses sharing a persistent JAX compilation cache (pytest's cache folder,
shared with the other subprocess tests) and compile with XLA's backend optimisation off; every run uses the
same flags, so the bit-for-bit comparisons compare like with like. The commands run in this process either
reuse a finished result or fail before anything compiles; they get ``--jax-cache none`` so that they leave
this process's JAX settings alone.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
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
from mcpo_jax import cli
from mcpo_jax.algo import evaluate
from mcpo_jax.algo.evaluate import EVAL_FIELDS
from mcpo_jax.experiments import paper, reproduce, stored
from mcpo_jax.experiments.settings import PAPER, QUICK, Settings, experiment_settings, resolve, run_config
from mcpo_jax.report import plots
from mcpo_jax.runner import checkpoint
from mcpo_jax.runner.devices import FAST_COMPILE

TINY = ["--quick", "--only", "fig3", "--iterations", "2", "--chunk", "1", "--num-envs", "16", "--num-steps", "20",
        "--eval-episodes", "8", "--seeds", "2", "--set", "n_heads=4", "--set", "value_epochs=1",
        "--set", "value_minibatches=2", "--set", "cg_iters=3", "--set", "line_search_steps=3"]


def _tiny_settings() -> Settings:
    """The settings ``TINY`` selects."""
    return dataclasses.replace(QUICK, iterations=2, chunk=1, num_envs=16, num_steps=20, eval_episodes=8,
                               seeds=2, config_overrides=tuple(sorted(dict(
                                   n_heads=4, value_epochs=1, value_minibatches=2, cg_iters=3,
                                   line_search_steps=3).items())))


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


@pytest.mark.slow  # kept out of the fast suite's 5 minutes; CI also runs `mcpo reproduce --quick`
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
        assert set(final) == set(stored.FINAL_METRICS)
        assert all(len(v) == 2 for v in final.values())
        task = result["runs"][run]["task"]
        assert set(task) == set(EVAL_FIELDS)
        assert len(task["return"]) == 2 and task["unsafe_prob"] == [0.0, 0.0]  # rho = 0: nothing ends unsafe
        assert all(np.isfinite(task["return"]))
    # "final" is the mean of the last iterations of each seed
    metrics = json.loads((exp / "mcpo" / "metrics.json").read_text())
    assert np.allclose(result["runs"]["mcpo"]["final"]["unsafe_prob"], np.nanmean(metrics["unsafe_prob"], axis=1))
    timing = json.loads((exp / "timing.json").read_text())
    for key in ("wall_s", "compile_s", "run_s", "eval_s", "plot_s"):
        assert timing[key] >= 0.0, key
    assert timing["wall_s"] >= timing["run_s"] and timing["env_steps"] == 2 * 2 * 16 * 20 * 2  # runs x seeds x ...
    assert not timing["resumed"] and sorted(timing["runs"]) == ["cpo", "mcpo"]
    assert all(t["resumed_from"] == 0 for t in timing["runs"].values())
    assert result["settings"] == experiment_settings(paper.EXPERIMENTS["fig3"], _tiny_settings())
    assert result["files"] and all((exp / f).exists() for f in result["files"])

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


@pytest.mark.slow  # kept out of the fast suite's 5 minutes; run with -m slow
def test_killed_then_restarted_after_deleting_outputs_gives_the_same_numbers(
        reference: Path, sub_env: dict[str, str], tmp_path: Path) -> None:
    """Killed (SIGKILL) during fig3's second run (mcpo, after its first checkpoint), with the final outputs of the
    finished first run (cpo) then deleted and its checkpoint kept: started again, the command resumes mcpo,
    rebuilds cpo's outputs from its checkpoint, and ends with the numbers of the uninterrupted run."""
    killed = None
    for attempt in range(3):  # the kill must land after mcpo's first checkpoint and before the end
        out = tmp_path / f"run{attempt}"
        proc = subprocess.Popen(_command(out), env=sub_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        first = out / "fig3" / "mcpo" / "checkpoint.npz"
        deadline = time.time() + 400
        while not first.exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.002)
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
        if proc.returncode == -signal.SIGKILL and not (out / "fig3" / "result.json").exists():
            killed = out
            break
    assert killed is not None, "could not kill the run between mcpo's first checkpoint and its end"
    assert checkpoint.read_meta(killed / "fig3" / "mcpo" / "checkpoint.npz")["done"] == 1
    assert not (killed / "summary.md").exists()

    # Delete the finished cpo run's final outputs, keep its checkpoint.
    cpo = killed / "fig3" / "cpo"
    assert (cpo / "metrics.json").exists() and checkpoint.read_meta(cpo / "checkpoint.npz")["done"] == 2
    for path in cpo.iterdir():
        if path.name != "checkpoint.npz":
            path.unlink()
    _run(sub_env, killed)
    timing = json.loads((killed / "fig3" / "timing.json").read_text())
    assert timing["resumed"]  # it continued from the checkpoints
    assert timing["runs"]["cpo"]["resumed_from"] == 2 and timing["runs"]["cpo"]["env_steps"] == 0
    assert timing["runs"]["mcpo"]["resumed_from"] == 1
    assert timing["env_steps"] == 2 * 16 * 20 * 1  # only the iteration run after the restart
    assert _numbers(killed) == _numbers(reference)
    assert (killed / "fig3" / "fig3.png").exists() and (killed / "summary.md").exists()


@pytest.mark.slow  # kept out of the fast suite's 5 minutes; CI also runs `mcpo reproduce --quick`
def test_a_finished_experiment_is_not_run_again_and_other_settings_are_refused(
        reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "copy"
    shutil.copytree(reference, out)
    before = (out / "fig3" / "result.json").read_bytes()
    ckpt = (out / "fig3" / "cpo" / "checkpoint.npz").read_bytes()
    assert cli.main(["reproduce", *TINY, "--out", str(out), "--jax-cache", "none"]) == 0
    captured = capsys.readouterr()
    assert "already done" in captured.err and "summary: " in captured.out
    assert (out / "fig3" / "result.json").read_bytes() == before
    for other in ([*TINY, "--seeds", "3"], [a for a in TINY if a != "--quick"]):
        assert cli.main(["reproduce", *other, "--out", str(out), "--jax-cache", "none", "--quiet"]) == 2
        err = capsys.readouterr().err
        assert "holds results of other settings" in err and "--force" in err, err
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
    # a run with fresh episodes every iteration needs batches as long as the env's time limit (1,000 steps)
    (["--quick", "--only", "locomotion-jc"], r"locomotion-jc's run cpo-episodes at these sizes \(--quick\): "
                                             r"reset_each_iteration needs num_steps >= the env's max_steps \(1000\)"),
    (["--only", "velocity/hopper", "--num-steps", "100"], "velocity/hopper's run cpo at these sizes"),
    # a run's own batch sizes are not overridden silently
    (["--only", "velocity-jc/hopper", "--iterations", "3"], "--iterations: velocity-jc/hopper's run cpo-episodes "
                                                            "sets its own num_iterations \\(312\\)"),
])
def test_bad_input_is_one_line_naming_the_field(args: list[str], match: str, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["reproduce", *args, "--out", str(tmp_path / "x"), "--quiet", "--jax-cache", "none"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("mcpo: error:") and err.strip().count("\n") == 0, err
    assert re.search(match, err), err
    assert not (tmp_path / "x").exists()  # nothing was run or written


def test_parse_only_orders_and_dedups() -> None:
    assert paper.parse_only(None) == ["fig3", "fig4", "fig5", "fig7", "fig2"]
    assert paper.parse_only(["fig5,fig3", "fig5"]) == ["fig3", "fig5"]
    assert paper.parse_only(["fig3,"]) == ["fig3"]
    assert paper.parse_only(["diagnosis,fig3"]) == ["fig3", "diagnosis"]  # beyond the paper only when named
    assert paper.parse_only(["locomotion"]) == list(paper.LOCOMOTION)  # a group: one experiment per task


def test_the_command_selects_the_quick_and_paper_settings(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    monkeypatch.setattr(reproduce, "reproduce", lambda names, settings, out, **kw: calls.append((names, settings)) or 0)
    base = ["reproduce", "--out", str(tmp_path), "--jax-cache", "none", "--quiet"]
    assert cli.main(base) == 0
    assert cli.main([*base, "--quick", "--seeds", "3", "--only", "fig5,fig3", "--set", "n_heads=4"]) == 0
    (names, settings), (quick_names, quick) = calls
    assert names == list(paper.ORDER) and settings == PAPER
    own = resolve(paper.EXPERIMENTS["fig3"], settings)  # PAPER is each experiment at its own size
    assert (own.seeds, own.num_envs, own.num_steps, own.eval_episodes, own.iterations) == (10, 500, 100, 1000, 100)
    hop = resolve(paper.EXPERIMENTS["locomotion/hopper"], settings)
    assert (hop.seeds, hop.eval_episodes, hop.iterations) == (6, 64, 391)
    assert quick_names == ["fig3", "fig5"]
    assert quick.quick and quick.seeds == 3 and quick.num_envs == 32 and quick.num_steps == 50 and quick.iterations == 4
    assert quick.config_overrides == (("n_heads", 4),)
    configs = {n: run_config(paper.EXPERIMENTS[n], paper.EXPERIMENTS[n].runs[1], settings) for n in paper.ORDER}
    assert configs["fig7"].num_iterations == 150 and configs["fig3"].num_iterations == 100
    assert (configs["fig3"].gamma, configs["fig3"].gae_lambda, configs["fig3"].kl_step, configs["fig3"].n_heads) == (
        0.995, 0.95, 0.01, 32)
    assert [configs[n].delta for n in ("fig3", "fig4", "fig5", "fig7")] == [0.2, 0.2, 0.1, 0.1]
    assert run_config(paper.EXPERIMENTS["fig3"], paper.EXPERIMENTS["fig3"].runs[0], quick).n_heads == 4
    # a run with its own batch sizes keeps them at paper size and takes the quick ones under --quick
    jc = paper.VELOCITY_JC["velocity-jc/hopper"]
    episodes = next(r for r in jc.runs if r.run_id == "cpo-episodes")
    c = run_config(jc, episodes, settings)
    assert (c.num_envs, c.num_steps, c.num_iterations) == (32, 1000, 312)
    c = run_config(jc, episodes, quick)
    assert (c.num_envs, c.num_steps, c.num_iterations, c.reset_each_iteration) == (32, 50, 4, True)
    fig2 = paper.EXPERIMENTS["fig2"]
    assert all(dict(r.overrides)["random_start"] for r in fig2.runs)
    assert {r.env for r in fig2.runs} == {"LakeWorld", "CoastWorld"}


def test_summary_of_an_empty_folder_lists_everything_as_not_run(tmp_path: Path) -> None:
    assert cli.main(["reproduce", "--summary-only", "--out", str(tmp_path), "--jax-cache", "none"]) == 0
    text = (tmp_path / "summary.md").read_text()
    for name in paper.ORDER:
        assert f"| {name} | not run |" in text
    assert text.count("NOT RUN**") == 4


def test_final_values_average_the_last_five_iterations_skipping_nan() -> None:
    m = {k: np.array([[1, 2, 3, 4, 5, 6, 7.0], [np.nan] * 7]) for k in stored.FINAL_METRICS}
    m["safe_return"] = np.array([[np.nan, np.nan, 1, 1, 1, 1, np.nan], [0, 0, 0, 0, 0, 0, 2.0]])
    f = stored.final_values(m)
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
def test_evaluate_with_and_without_risk_for_all_envs(name: str, direction: tuple[float, float],
                                                    persistent_cache: Path) -> None:
    """A path straight through the unsafe area ends unsafe in some episodes; with every risk at 0 (rho
    or the patch risks: ``risk_free``, what ``zero_risk=True`` evaluates) in none, and the risk-free
    returns are those of the one deterministic path. (Compiled once per env; a cache hit from the second
    session on.)"""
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
    run = jax.jit(episodes).lower(params, key).compile(FAST_COMPILE)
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
