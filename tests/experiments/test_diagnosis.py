"""The diagnosis' rerun commands: each ablation's ``mcpo train`` command, parsed by the CLI, asks the runner for
exactly the run the experiment trains (the same Config, env overrides and seeds, so the same bits), and its
report tables every ablation with the Welch p against its algorithm's defaults."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest

from mcpo_jax import cli
from mcpo_jax.experiments import diagnosis, paper
from mcpo_jax.experiments.settings import Settings, resolve, run_config, train_command

EXP = paper.DIAGNOSIS


def _settings() -> Settings:
    return resolve(EXP, Settings())


@pytest.mark.parametrize("run", EXP.runs, ids=[r.run_id for r in EXP.runs])
def test_each_command_trains_the_experiments_run(run: paper.Run) -> None:
    s = _settings()
    argv = shlex.split(train_command(EXP, run, s, f"runs/diagnosis/{run.run_id}"))
    assert argv[:2] == ["mcpo", "train"]
    args = cli.build_parser().parse_args(argv[1:])
    env, config, overrides, kwargs = cli._run_settings(args, cli.SIZES, {})
    config = config.replace(algo=args.algo)
    assert env == run.env
    assert config == run_config(EXP, run, s)
    assert overrides == run.env_overrides()
    assert (kwargs["seeds"], kwargs["seed0"], kwargs["vmap_rows"]) == (s.seeds, s.seed0, 1)


def test_report_gives_each_ablation_its_p_against_its_algorithms_defaults(tmp_path: Path) -> None:
    runs = {}
    for r in EXP.runs:
        # every CPO ablation but one falls as often as the defaults; "cpo-cost-gamma-1" falls much less
        fall = [0.2, 0.25, 0.3, 0.22] if r.run_id == "cpo-cost-gamma-1" else [0.6, 0.65, 0.7, 0.62]
        f = {m: [1.0, 2.0, 3.0, 4.0] for m in EXP.final_metrics}
        f.update(unsafe_prob=fall, progress=[100.0, 110.0, 90.0, 100.0])
        runs[r.run_id] = {"algo": r.algo, "label": r.label, "final": f, "task": {},
                          "mean": {"unsafe_prob": [0.0, 0.5, 0.5, 1.0]}}
    cfg = {"num_envs": 256, "num_steps": 100, "num_iterations": 200}
    result = {"experiment": "diagnosis", "runs": runs,
              "settings": {"quick": False, "seeds": 4, "final_window": 10, "mean_eval_episodes": 16,
                           "runs": {"cpo": {"config": cfg}}},
              "timing": {"wall_s": 60.0, "compile_s": 1.0, "run_s": 50.0, "env_steps": 1e6},
              "provenance": {"commit": "abc", "dirty": False, "versions": {}}}
    (tmp_path / EXP.path).mkdir()
    (tmp_path / EXP.path / "result.json").write_text(json.dumps(result))
    # one run evaluated afterwards (its eval.json): its sampled and mean-action columns read that file
    (tmp_path / EXP.path / "mcpo-scalar").mkdir()
    (tmp_path / EXP.path / "mcpo-scalar" / "eval.json").write_text(json.dumps(
        {"episodes": 64, "eval": {"unsafe_prob": [0.25, 0.75]}, "mean": {"unsafe_prob": [0.125, 0.125]}}))
    text = diagnosis.write_report(tmp_path).read_text()
    rows = {line.split("|")[1].strip(" `"): line.split("|") for line in text.splitlines() if line.startswith("| `")}
    assert set(rows) == {r.run_id for r in EXP.runs}
    assert rows["cpo"][4].strip() == ""  # the defaults are not tested against themselves
    assert float(rows["cpo-cost-gamma-1"][4]) < 0.001
    assert float(rows["cpo-kappa-0.02"][4]) == pytest.approx(0.5)  # the same values: p = 0.5
    assert rows["mcpo-heads-8"][5].strip() == "not evaluated"  # no eval.json: the experiment's mean action
    assert rows["mcpo-heads-8"][6].strip() == "0.5 ± 0.408"
    assert rows["mcpo-scalar"][5].strip() == "0.5 ± 0.354" and rows["mcpo-scalar"][6].strip() == "0.125 ± 0"
