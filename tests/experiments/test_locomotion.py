"""The locomotion experiment: its forward-progress metric against episodes built by hand, and its report:
claims L1-L4 on hand-made ``result.json`` files whose verdicts are worked out by hand
(bound arithmetic and the binomial s.e. in the comments), the per-seed rule at its edge, and the summary's table.

The training is checked by the slow quick-mode reproduce below; the adapter's physics by
``tests/envs/test_brax_env.py``.
"""

from __future__ import annotations

import json
import math
import shlex
from pathlib import Path

import numpy as np
import pytest

from mcpo_jax import cli, cli_parser
from mcpo_jax.experiments import locomotion, paper
from mcpo_jax.experiments.claims import FAIL, INCOMPLETE, NOT_RUN, NOT_SUPPORTED, PASS, SUPPORTED
from mcpo_jax.experiments.settings import Settings, resolve, run_config, train_command

BOUND = 1.0 - paper.LOCOMOTION_DELTA
EXP = paper.LOCOMOTION["locomotion/hopper"]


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


def _result(progress: dict[str, list[float]], fall: dict[str, list[float]], episodes: float = 40.0) -> dict:
    runs = {}
    for r in EXP.runs:
        f = {m: [1.0, 2.0, 3.0] for m in EXP.final_metrics}
        f.update(progress=progress[r.run_id], unsafe_prob=fall[r.run_id], num_episodes=[episodes] * 3)
        runs[r.run_id] = {"algo": r.algo, "label": r.label, "final": f, "task": {}}
    cfg = {"num_envs": 256, "num_steps": 100, "num_iterations": 391}
    return {"experiment": EXP.name, "runs": runs,
            "settings": {"quick": False, "seeds": 3, "final_window": 10, "runs": {"mcpo": {"config": cfg}}},
            "timing": {"wall_s": 3600.0, "compile_s": 100.0, "run_s": 3400.0, "env_steps": 1.2e8},
            "provenance": {"commit": "abc", "dirty": False, "versions": {"jax": "0"}}}


def _evals(fall: dict[str, list[float]], episodes: int = 64) -> dict[str, dict]:
    """Each run folder's eval.json: the final policies' fall probabilities on ``episodes`` episodes per seed."""
    return {k: {"episodes": episodes, "eval": {"unsafe_prob": v}, "mean": {"unsafe_prob": [0.0, 0.0625, 0.125]}}
            for k, v in fall.items()}


def _status(result: dict, evals: dict | None = None) -> dict[str, str]:
    """The claims with L1 on the evaluated falls (by default the same values as the training log's)."""
    if evals is None:
        evals = _evals({k: v["final"]["unsafe_prob"] for k, v in result["runs"].items()})
    return {c.name: c.status for c in locomotion.check_claims(result, "hopper", evals)}


def test_l1_is_judged_on_the_evaluated_final_policy_not_on_the_training_log() -> None:
    progress = {r.run_id: [1.0, 2.0, 3.0] for r in EXP.runs}
    below = {r.run_id: [BOUND - 0.1] * 3 for r in EXP.runs}
    above = dict(below, mcpo=[BOUND + 0.1] * 3)
    assert _status(_result(progress, below), _evals(above))["L1"] == NOT_SUPPORTED
    assert _status(_result(progress, above), _evals(below))["L1"] == SUPPORTED
    assert _status(_result(progress, below), {})["L1"] == INCOMPLETE  # no eval.json: not judged


def test_claims_follow_the_numbers() -> None:
    below = [BOUND - 0.05, BOUND - 0.1, BOUND - 0.15]
    progress = {"mcpo": [900.0, 950.0, 1000.0], "cpo": [300.0, 320.0, 310.0], "cpo-healthy": [1500.0, 1520.0, 1480.0]}
    fall = {"mcpo": below, "cpo": below, "cpo-healthy": [BOUND - 0.2] * 3}
    # L1: every mean below the bound. L2: 950 > 310. L3: 950 is significantly less than 1500. L4: MCPO falls
    # significantly more often than the hand-tuned recipe (0.1 more, seeds spread 0.05).
    assert _status(_result(progress, fall)) == {"L1": SUPPORTED, "L2": SUPPORTED, "L3": NOT_SUPPORTED,
                                                 "L4": NOT_SUPPORTED}
    progress["mcpo"] = [1400.0, 1600.0, 1550.0]  # 1516.7 vs 1500: not significantly less
    fall["cpo-healthy"] = [BOUND - 0.06, BOUND - 0.2, BOUND - 0.04]  # means equal, spread: not significant
    assert _status(_result(progress, fall)) == {"L1": SUPPORTED, "L2": SUPPORTED, "L3": SUPPORTED,
                                                 "L4": SUPPORTED}
    fall["cpo"] = [BOUND + 0.05, BOUND + 0.02, BOUND - 0.01]  # the mean 0.02 above the bound
    assert _status(_result(progress, fall))["L1"] == NOT_SUPPORTED


def test_one_seed_far_above_the_bound_breaks_l1_although_the_mean_holds() -> None:
    # 40 episodes x 10 iterations = 400 per seed: s.e. sqrt(b (1 - b) / 400); at b = 0.5 that is 0.025.
    se = math.sqrt(BOUND * (1 - BOUND) / 400)
    check = locomotion.seeds_check("x", [BOUND + 2.1 * se, BOUND - 0.3, BOUND - 0.3], [40.0] * 3, 10, BOUND)
    assert check.status == FAIL and check.numbers["max_z"] == pytest.approx(2.1)
    check = locomotion.seeds_check("x", [BOUND + 1.9 * se, BOUND - 0.3, BOUND - 0.3], [40.0] * 3, 10, BOUND)
    assert check.status == PASS
    # fewer episodes, a wider s.e.: the same excess is within 2 s.e. (4 episodes x 10 = 40: s.e. x sqrt(10))
    check = locomotion.seeds_check("x", [BOUND + 2.1 * se, BOUND - 0.3, BOUND - 0.3], [4.0] * 3, 10, BOUND)
    assert check.status == PASS and check.numbers["max_z"] == pytest.approx(2.1 / math.sqrt(10))


def test_not_worse_fails_only_on_a_significant_shortfall() -> None:
    assert locomotion.not_worse("a", [1.0, 1.1, 0.9], "b", [5.0, 5.1, 4.9], "greater").status == FAIL
    assert locomotion.not_worse("a", [1.0, 1.1, 0.9], "b", [5.0, 5.1, 4.9], "less").status == PASS
    assert locomotion.not_worse("a", [1.0, 3.0, 5.0], "b", [3.5, 3.4, 3.6], "greater").status == PASS


def test_report_tables_every_task(tmp_path: Path) -> None:
    progress = {r.run_id: [10.0, 20.0, 30.0] for r in EXP.runs}
    fall = {r.run_id: [0.2, 0.3, 0.4] for r in EXP.runs}
    d = tmp_path / EXP.path
    d.mkdir(parents=True)
    (d / "result.json").write_text(json.dumps(_result(progress, fall)))
    for run_id, ev in _evals({k: [0.4, 0.5, 0.6] for k in fall}).items():
        (d / run_id).mkdir()
        (d / run_id / "eval.json").write_text(json.dumps(ev))
    text = locomotion.write_report(tmp_path).read_text()
    assert "| MCPO, no healthy reward | 20 ± 10 | 0.3 ± 0.1 | 0.5 ± 0.1 | 0.0625 ± 0.0625 | 64 | 2 ± 1 |" in text
    assert "256 envs x 100 steps x 391 iterations = 10M env steps per seed; 3 seeds" in text
    assert "Not run yet: `mcpo reproduce --only locomotion/walker2d`." in text
    assert [c.status for c in locomotion.check_claims(None, "ant")] == [NOT_RUN] * 4
    assert "Time: 60.0 min (100 s compiling), 35,294 env steps/s while training.\n" in text
    # a resumed invocation says which runs it resumed and that the work before it is not in its time
    resumed = _result(progress, fall)
    resumed["timing"]["runs"] = {"mcpo": {"resumed_from": 391}, "cpo": {"resumed_from": 270},
                                 "cpo-healthy": {"resumed_from": 0}}
    (d / "result.json").write_text(json.dumps(resumed))
    text = locomotion.write_report(tmp_path).read_text()
    assert ("35,294 env steps/s while training, in the last invocation, which resumed mcpo from iteration 391, "
            "cpo from iteration 270 (the work before it is not counted).\n") in text


def test_summary_only_rebuilds_the_locomotion_report(tmp_path: Path) -> None:
    progress = {r.run_id: [1.0, 2.0, 3.0] for r in EXP.runs}
    d = tmp_path / EXP.path
    d.mkdir(parents=True)
    (d / "result.json").write_text(json.dumps(_result(progress, {k: [0.1] * 3 for k in progress})))
    assert cli.main(["reproduce", "--summary-only", "--out", str(tmp_path), "--jax-cache", "none"]) == 0
    assert "## hopper" in (tmp_path / "locomotion" / "summary.md").read_text()


@pytest.mark.slow
def test_quick_locomotion_reproduce_writes_every_file(tmp_path: Path) -> None:
    pytest.importorskip("brax")
    out = tmp_path / "results"
    assert cli.main(["reproduce", "--quick", "--only", "locomotion/hopper", "--out", str(out), "--quiet",
                     "--seeds", "2", "--iterations", "2", "--num-envs", "16", "--num-steps", "20",
                     "--jax-cache", "none"]) == 0
    d = out / EXP.path
    for name in ("hopper.png", "hopper.csv", "final.csv", "result.json"):
        assert (d / name).exists(), name
    assert set(json.loads((d / "result.json").read_text())["runs"]) == {r.run_id for r in EXP.runs}
    assert "QUICK: a smoke test" in (out / "locomotion" / "summary.md").read_text()


def _heads_folder(d: Path, ret: list[float], fell: list[float], ev: list[float] | None) -> None:
    """A run folder: 3 iterations per seed with constant return, fall share, length 500 and value loss 0.5."""
    d.mkdir(parents=True, exist_ok=True)
    metrics = {"return": [[r] * 3 for r in ret], "unsafe_prob": [[f] * 3 for f in fell],
               "episode_length": [[500.0] * 3 for _ in ret], "value_loss": [[0.5] * 3 for _ in ret]}
    (d / "metrics.json").write_text(json.dumps(metrics))
    if ev is not None:
        (d / "eval.json").write_text(json.dumps({"episodes": 64, "eval": {"unsafe_prob": ev},
                                                 "mean": {"unsafe_prob": ev}}))


def test_heads_section_puts_each_run_beside_the_first_seeds_of_the_locomotion_runs(tmp_path: Path) -> None:
    base = paper.EXPERIMENTS[paper.HEADS.defaults]
    # the locomotion runs have 6 seeds; only the first 2 enter their rows
    _heads_folder(tmp_path / base.path / "mcpo", [100.0, 300.0] + [9e9] * 4, [0.4] * 6, [0.25, 0.75] + [1.0] * 4)
    _heads_folder(tmp_path / base.path / "cpo", [500.0, 700.0] + [0.0] * 4, [0.5] * 6, None)
    first = paper.HEADS.runs[0]
    _heads_folder(tmp_path / paper.HEADS.path / first.run_id, [1000.0, 1000.0], [0.25, 0.25], [0.5, 0.5])
    rows = {line.split("|")[1].strip(" `"): [c.strip() for c in line.split("|")[1:-1]]
            for line in locomotion.heads_markdown(tmp_path) if line.startswith("| `")}
    assert set(rows) == {"mcpo", "cpo", *(r.run_id for r in paper.HEADS.runs)}
    # no healthy reward, unsafe reward 0: the progress is the return
    assert rows["mcpo"][2:7] == ["200 ± 141", "0.4 ± 0", "0.5 ± 0.354", "500 ± 0", "0.5 ± 0"]
    assert rows["cpo"][2:5] == ["600 ± 141", "0.5 ± 0", "not evaluated"]
    assert rows[first.run_id][2:5] == ["1000 ± 0", "0.25 ± 0", "0.5 ± 0"]
    assert rows[paper.HEADS.runs[1].run_id][2] == "not run yet"
    text = "\n".join(locomotion.heads_markdown(tmp_path))
    assert "--seeds 2 " in text and "--set head_bootstrap=lambda_return" in text
    assert "--set value_hidden=[256,256]" in text


def test_heads_section_says_not_run_without_runs(tmp_path: Path) -> None:
    assert "Not run yet: `mcpo reproduce --only heads`." in locomotion.heads_markdown(tmp_path)


_ABLATION_RUNS = [(e, r) for e in (paper.HEADS, paper.LOCOMOTION_JC) for r in e.runs]


@pytest.mark.parametrize(("exp", "run"), _ABLATION_RUNS, ids=[f"{e.name}-{r.run_id}" for e, r in _ABLATION_RUNS])
def test_each_ablation_command_trains_the_experiments_run(exp: paper.Experiment, run: paper.Run) -> None:
    s = resolve(exp, Settings())
    argv = shlex.split(train_command(exp, run, s, f"runs/{exp.name}/{run.run_id}"))
    args = cli_parser.build_parser().parse_args(argv[1:])
    env, config, overrides, _ = cli._run_settings(args, cli_parser.SIZES, {})
    assert env == run.env and overrides == run.env_overrides()
    assert config.replace(algo=args.algo) == run_config(exp, run, s)


def test_locomotion_jc_differs_from_the_locomotion_runs_only_in_its_batches_and_own_fields() -> None:
    """Each episode-aligned run is its algorithm's locomotion run with 32 whole 1,000-step episodes per
    iteration (10.0M env steps, as the locomotion runs' 391 x 256 x 100) and its own fields."""
    base = paper.EXPERIMENTS[paper.LOCOMOTION_JC.defaults]
    runs = {r.run_id: r for r in base.runs}
    for r in paper.LOCOMOTION_JC.runs:
        c = run_config(paper.LOCOMOTION_JC, r, Settings())
        ref = run_config(base, runs[r.algo], Settings())
        assert c.reset_each_iteration and c.num_envs * c.num_steps * c.num_iterations == 9_984_000
        assert c == ref.replace(num_envs=32, num_steps=1000, num_iterations=312, **dict(r.config)), r.run_id


def test_heads_figure_draws_the_defaults_derived_progress(tmp_path: Path) -> None:
    """The heads figure's panels include forward progress, which a locomotion run's metrics.json does not hold:
    the defaults run beside the ablations is derived as they are (its progress drawn from its return)."""
    from mcpo_jax.experiments import reproduce

    base = paper.EXPERIMENTS[paper.HEADS.defaults]
    _heads_folder(tmp_path / base.path / base.runs[0].run_id, [100.0, 300.0], [0.4, 0.4], None)
    exp_dir = tmp_path / paper.HEADS.path
    curves = {}
    for i, r in enumerate(paper.HEADS.runs):
        m = {"return": np.full((2, 3), 200.0 + i), "unsafe_prob": np.full((2, 3), 0.3),
             "episode_length": np.full((2, 3), 500.0), "value_loss": np.full((2, 3), 0.5)}
        curves[r.run_id] = paper.HEADS.derive(m, r)
    exp_dir.mkdir(parents=True)
    reproduce.plot_curves(paper.HEADS, exp_dir, curves, {}, 1000)
    rows = [line.split(",") for line in (exp_dir / f"{paper.HEADS.stem}.csv").read_text().splitlines()]
    cols = rows[0]
    drawn = [r for r in rows[1:] if r[cols.index("metric")] == "progress" and r[cols.index("algo")] == "defaults"]
    assert (exp_dir / f"{paper.HEADS.stem}.png").stat().st_size > 0
    assert drawn and all(float(r[cols.index("mean")]) == pytest.approx(200.0) for r in drawn)  # no healthy reward
