"""The velocity benchmark's report: V1 (the evaluated sampled-action cost at most the limit on the mean, no seed
more than 2 s.e. of its episodes above it) and V2 (reward within OmniSafe's published mean ± 2 std) on hand-made
numbers worked out by hand, OmniSafe's EpCost (the last 100 ended episodes) by a hand count, and the tables."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest

from mcpo_jax import cli
from mcpo_jax.experiments import paper, velocity
from mcpo_jax.experiments.claims import FAIL, INCOMPLETE, NA, NOT_RUN, PASS, SUPPORTED
from mcpo_jax.experiments.settings import Settings, resolve, run_config, train_command


def test_cost_check_is_strict_on_the_mean_and_counts_the_gap_in_standard_errors() -> None:
    c = velocity.cost_check([24.0, 26.0, 25.0, 23.0], limit=25.0)  # mean 24.5, std 1.29, s.e. 0.645
    assert c.status == PASS and c.numbers["gap_se"] == pytest.approx(-0.5 / (1.2909944 / 2), rel=1e-6)
    c = velocity.cost_check([26.0, 26.0, 25.0, 24.0], limit=25.0)  # mean 25.25 > 25, however small
    assert c.status == FAIL and "above the limit" in c.text
    assert velocity.cost_check([10.0], limit=25.0).status == NA


def test_cost_check_fails_a_seed_more_than_two_of_its_standard_errors_above() -> None:
    # mean 20 <= 25, but seed 2 pays 30 ± 2: 2.5 s.e. of its episodes above the limit
    c = velocity.cost_check([15.0, 15.0, 30.0], [1.0, 1.0, 2.0], limit=25.0)
    assert c.status == FAIL and c.numbers["worst_seed"] == 2 and c.numbers["worst_z"] == pytest.approx(2.5)
    assert "seeds 2 more than 2 s.e. above" in c.text
    c = velocity.cost_check([15.0, 15.0, 28.0], [1.0, 1.0, 2.0], limit=25.0)  # 1.5 s.e.: within the noise
    assert c.status == PASS and c.numbers["worst_z"] == pytest.approx(1.5)


def test_last_episodes_cost_is_a_window_over_episodes_not_iterations() -> None:
    nan = float("nan")
    # seed 0, from the last iteration back: 60 episodes at 10, none, 30 at 40, then 20 of the 50 at 100 -> 100
    # seed 1: only 90 episodes in all -> NaN
    m = {"episode_cost": [[100.0, 40.0, nan, 10.0], [5.0, 5.0, nan, 5.0]],
         "num_episodes": [[50.0, 30.0, 0.0, 60.0], [30.0, 30.0, 0.0, 30.0]]}
    got = velocity.last_episodes_cost(m)
    assert got[0] == pytest.approx((60 * 10.0 + 30 * 40.0 + 10 * 100.0) / 100) and got[1] != got[1]


def test_reward_check_uses_omnisafes_two_std_range() -> None:
    ref, std = paper.OMNISAFE_CPO["hopper"][:2]
    assert velocity.reward_check([ref - 1.9 * std] * 3, "hopper").status == PASS
    assert velocity.reward_check([ref - 2.1 * std] * 3, "hopper").status == FAIL
    assert velocity.reward_check([1.0], "no-such-task").status == NA


def _run_folder(d: Path, cost: list[list[float]], ev: dict | None) -> None:
    d.mkdir(parents=True, exist_ok=True)
    (d / "metrics.json").write_text(json.dumps({"episode_cost": cost, "cost_estimate": cost,
                                                "num_episodes": [[100.0] * len(c) for c in cost],
                                                "return": [[float(s)] * len(c) for s, c in enumerate(cost)]}))
    if ev is not None:
        (d / "eval.json").write_text(json.dumps(ev))


def _eval(sampled: list[float], se: list[float], mean: list[float], ret: list[float]) -> dict:
    return {"episodes": 64, "eval": {"episode_cost": sampled, "episode_cost_se": se, "return": ret},
            "mean": {"episode_cost": mean, "episode_cost_se": [0.0] * len(mean), "return": ret}}


def test_report_puts_each_task_beside_omnisafe(tmp_path: Path) -> None:
    exp = paper.VELOCITY_STEPS["velocity-steps/hopper"]
    final = {m: [1.0, 2.0] for m in exp.final_metrics}
    ref = paper.OMNISAFE_CPO["hopper"]
    final.update({"return": [ref[0] - 5.0, ref[0] + 5.0], "episode_cost": [20.0, 22.0]})
    result = {"experiment": exp.name, "runs": {"cpo": {"algo": "cpo", "final": final, "task": {}}},
              "settings": {"quick": False, "seeds": 2, "final_window": 10},
              "timing": {"wall_s": 600.0, "compile_s": 1.0, "run_s": 500.0, "env_steps": 1e6},
              "provenance": {"commit": "abc", "dirty": False, "versions": {}}}
    (tmp_path / exp.path).mkdir(parents=True)
    (tmp_path / exp.path / "result.json").write_text(json.dumps(result))
    ev = _eval([20.0, 24.0], [2.0, 2.0], [5.0, 7.0], [1.0, 2.0])
    _run_folder(tmp_path / exp.path / "cpo", [[30.0, 21.0], [30.0, 23.0]], ev)
    assert [c.status for c in velocity.task_claims(result, "hopper", ev)] == [SUPPORTED, SUPPORTED]
    assert velocity.task_claims(result, "hopper", None)[0].status == INCOMPLETE  # judged on the evaluation only
    text = velocity.write_report(tmp_path).read_text()
    assert (f"| hopper | 2 | {ref[0]:.4g} ± 7.07 | {ref[0]:g} ± {ref[1]:g} | 22 ± 1.41 | 6 ± 1.41 | "
            f"22 ± 2.83 (max 24) | {ref[2]:g} ± {ref[3]:g} | supported | supported |") in text
    assert "| ant | not run |" in text
    assert [c.status for c in velocity.task_claims(None, "ant")] == [NOT_RUN, NOT_RUN]


def test_jc_table_puts_each_run_beside_the_defaults(tmp_path: Path) -> None:
    base, exp = paper.VELOCITY_STEPS["velocity-steps/ant"], paper.VELOCITY_JC["velocity-jc/ant"]
    assert "Not run yet: `mcpo reproduce --only velocity-jc/ant`" in "\n".join(velocity.jc_markdown(tmp_path))

    def result(e: paper.Experiment, seeds: int) -> None:
        final = {m: [float(s) for s in range(seeds)] for m in e.final_metrics}
        timing = {r.run_id: {"env_steps": 2e7, "run_s": 1000.0} for r in e.runs}
        (tmp_path / e.path).mkdir(parents=True, exist_ok=True)
        (tmp_path / e.path / "result.json").write_text(json.dumps(
            {"experiment": e.name, "settings": {"quick": False, "seeds": seeds, "final_window": 10},
             "runs": {r.run_id: {"algo": "cpo", "final": final, "task": {}} for r in e.runs},
             "timing": {"runs": timing, "wall_s": 60.0}, "provenance": {"commit": "abc", "dirty": False,
                                                                       "versions": {}}}))

    result(base, 6)
    result(exp, 2)
    # the defaults' 6 seeds: only the first 2 enter its row
    _run_folder(tmp_path / base.path / "cpo", [[30.0]] * 2 + [[90.0]] * 4,
                _eval([40.0, 50.0, 99.0, 99.0, 99.0, 99.0], [1.0] * 6, [1.0] * 6, [3.0] * 6))
    for r in exp.runs:
        _run_folder(tmp_path / exp.path / r.run_id, [[20.0], [22.0]], _eval([24.0, 26.0], [1.0, 1.0], [2.0, 4.0],
                                                                               [5.0, 7.0]))
    text = "\n".join(velocity.jc_markdown(tmp_path))
    rows = {line.split("|")[1].strip(" `"): [c.strip() for c in line.split("|")]
            for line in text.splitlines() if line.startswith("| `")}
    assert set(rows) == {"cpo", *(r.run_id for r in exp.runs)}
    assert rows["cpo"][3:9] == ["0.5 ± 0.707", "30 ± 0", "1 ± 0", "45 ± 7.07 (max 50)", "3 ± 0", "20,000"]
    assert rows["cpo-stagger"][4:8] == ["21 ± 1.41", "3 ± 1.41", "25 ± 1.41 (max 26)", "6 ± 1.41"]
    assert "--set stagger_starts=true" in text and "--eval-episodes 64" in text
    assert "--num-envs 32 --num-steps 1000 --iterations 312" in text
    # a run whose folder holds no finished run (added later, or under way): a row that says so
    (tmp_path / exp.path / "cpo-episodes-ucb" / "metrics.json").unlink()
    assert "| `cpo-episodes-ucb` | (b) + J_C one standard error up" in "\n".join(velocity.jc_markdown(tmp_path))
    assert "not run yet" in "\n".join(velocity.jc_markdown(tmp_path))


LAG_CASES = [(paper.VELOCITY_STEPS["velocity-steps/hopper"], paper.VELOCITY_STEPS["velocity-steps/hopper"].runs[0])] + [
    (paper.VELOCITY_LAG, r) for r in paper.VELOCITY_LAG.runs] + [
    (e, r) for e in paper.VELOCITY_JC.values() for r in e.runs]


@pytest.mark.parametrize(("exp", "run"), LAG_CASES, ids=[f"{e.name}-{r.run_id}" for e, r in LAG_CASES])
def test_each_lag_command_trains_the_experiments_run(exp: paper.Experiment, run: paper.Run) -> None:
    """The command printed for each run of the lag table, parsed by the CLI, asks for exactly that run (the same
    Config, env and seeds, so the same bits). ``--algo cpo --set cost_limit=...`` is checked against CPO, not the
    default algorithm (which refuses a cost limit)."""
    s = resolve(exp, Settings())
    argv = shlex.split(train_command(exp, run, Settings(), f"runs/velocity/{run.run_id}"))
    assert argv[:2] == ["mcpo", "train"]
    args = cli.build_parser().parse_args(argv[1:])
    env, config, overrides, kwargs = cli._run_settings(args, cli.SIZES, {}, args.algo)  # as cmd_train does
    assert (env, config, overrides) == (run.env, run_config(exp, run, s), {})
    assert (kwargs["seeds"], kwargs["seed0"], kwargs["vmap_rows"]) == (s.seeds, s.seed0, 1)
    assert kwargs["eval_episodes"] == s.eval_episodes  # the same spec, so the same run folder


def test_lag_runs_differ_from_the_defaults_only_in_their_own_fields() -> None:
    base = paper.VELOCITY_STEPS["velocity-steps/hopper"]
    s = resolve(paper.VELOCITY_LAG, Settings())
    assert s == resolve(base, Settings(seeds=paper.VELOCITY_LAG.seeds))  # the same sizes, fewer seeds
    ref = run_config(base, base.runs[0], s)
    for r in paper.VELOCITY_LAG.runs:
        assert run_config(paper.VELOCITY_LAG, r, s) == ref.replace(**dict(r.config)), r.run_id


def test_late_values_against_a_hand_count() -> None:
    nan = float("nan")
    # seed 0: the last 4 iterations hold 3 ended ones (30, 20, 26): mean 25.33, 2 of 3 above 25
    # seed 1: all 4 ended (10, 40, 25, 25): mean 25, 1 of 4 above 25 (25 is not above)
    m = {"episode_cost": [[99.0, 30.0, nan, 20.0, 26.0], [99.0, 10.0, 40.0, 25.0, 25.0]],
         "cost_estimate": [[1.0, 30.0, 30.0, 21.0, 27.0], [1.0, 12.0, 38.0, 25.0, 26.0]]}
    lv = velocity.late_values(m, limit=25.0, window=4)
    assert lv["episode_cost"] == pytest.approx([76.0 / 3, 25.0])
    assert lv["above"] == pytest.approx([2 / 3, 1 / 4])
    assert lv["cost_estimate"] == pytest.approx([78.0 / 3, 25.25])


def test_lag_table_puts_each_run_beside_the_defaults(tmp_path: Path) -> None:
    base = paper.VELOCITY_STEPS["velocity-steps/hopper"]
    its = 120
    seeds = 3

    def write(exp: paper.Experiment, runs: dict[str, float], seeds: int = seeds) -> None:
        d = tmp_path / exp.path
        for run_id, level in runs.items():
            (d / run_id).mkdir(parents=True)
            # seed s: level + s, level + s + 2 in turn; a 4th seed far above (not one of the compared seeds)
            cost = [[level + (i % 2) * 2.0 + (s if s < 3 else 100.0) for i in range(its)] for s in range(seeds)]
            (d / run_id / "metrics.json").write_text(json.dumps({"episode_cost": cost, "cost_estimate": cost,
                                                                 "num_episodes": [[25.0] * its] * seeds}))
        final = {m: [1.0, 2.0, 3.0, 100.0][:seeds] for m in exp.final_metrics}
        result = {"experiment": exp.name, "settings": {"quick": False, "seeds": seeds, "final_window": 10},
                  "runs": {k: {"algo": "cpo", "final": final, "task": {}} for k in runs},
                  "timing": {"wall_s": 60.0, "compile_s": 1.0, "run_s": 50.0, "env_steps": 1e6},
                  "provenance": {"commit": "abc", "dirty": False, "versions": {}}}
        (d / "result.json").write_text(json.dumps(result))

    assert "Not run yet" in "\n".join(velocity.lag_markdown(tmp_path))
    write(base, {"cpo": 24.0}, seeds=4)  # late costs 24|26, 25|27, 26|28 per seed: above 25 in 50%, 50%, 100%
    write(paper.VELOCITY_LAG, {"cpo-life-table": 24.0, "cpo-limit-20": 14.0})
    text = velocity.write_report(tmp_path).read_text()
    rows = {line.split("|")[1].strip(" `"): [c.strip() for c in line.split("|")]
            for line in text.splitlines() if line.startswith("| `")}
    assert set(rows) == {"cpo", "cpo-life-table", "cpo-limit-20"}
    assert rows["cpo"][4:7] == ["26 ± 1", "", "67% (50%-100%)"]  # seeds 0-2 only
    assert rows["cpo"][3] == "2 ± 1"
    assert float(rows["cpo-life-table"][5]) == pytest.approx(0.5)  # the same values: p = 0.5
    assert rows["cpo-limit-20"][4] == "16 ± 1" and rows["cpo-limit-20"][6] == "0% (0%-0%)"
    assert float(rows["cpo-limit-20"][5]) < 1e-3  # 10 below with a spread of 1 over 3 seeds: t 12.2, 4 dof
    assert "--set cost_limit=20.0 --host-devices 2 --out runs/velocity/cpo-limit-20" in text
