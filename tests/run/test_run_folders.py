"""Runs you can use afterwards, and the command line around them.

* ``load_run`` of a tiny finished run equals what its files hold, read with plain ``json`` / ``np.load`` by
  the arrays' pytree names; the committed results load too.
* ``mcpo eval RUN --episodes N`` with the run's own ``eval_episodes`` gives the runner's ``eval.json``;
  ``--zero-risk`` only the task part.
* ``mcpo plot`` of two runs writes one PNG (curves and, for LakeWorld, a row of paths).
* ``mcpo train --config`` with a run's ``config.json`` (JSON or YAML) is that run (the finished run says it is
  complete); flags override the file; bad files are refused naming the field.
* ``mcpo --help`` lists the seven commands, every flag of every command has help text, and ``--env`` lists the
  registered envs without importing them.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mcpo_jax import cli, cli_parser
from mcpo_jax.algo.evaluate import EVAL_FIELDS
from mcpo_jax.algo.update import METRICS

# The commands run in this process: a RuntimeWarning (an overflow, a NaN in a mean) fails the test whose setup
# or call it comes from, as it failed the check of the subprocesses' stderr.
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

ROOT = Path(__file__).resolve().parents[2]
# The sizes and chunk of test_streaming.py: the same compiled chunk program (a cache hit for whichever is second)
EPISODES = 16
TINY = ["train", "--num-envs", "8", "--num-steps", "20", "--seeds", "2", "--set", "n_heads=4", "--chunk", "1",
        "--iterations", "3", "--eval-episodes", str(EPISODES), "--quiet"]


@pytest.fixture(scope="module")
def runs(persistent_cache: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Two tiny evaluated MCPO runs on LakeWorld with other seeds, by the command in this process with the
    session's compilation cache (the seeds' keys are arguments of the programs: the second run loads the
    first's programs, and the subprocesses below load them too)."""
    base = tmp_path_factory.mktemp("runs")
    for extra, name in (((), "mcpo"), (("--seed0", "3"), "seeds3")):
        assert cli.main([*TINY, *extra, "--out", str(base / name)]) == 0
    return base / "mcpo", base / "seeds3"


def test_load_run_returns_what_the_files_hold(runs: tuple[Path, Path]) -> None:
    from mcpo_jax import Config, load_run

    out = runs[0]
    run = load_run(out)
    spec = json.loads((out / "config.json").read_text())
    assert run.spec == spec and run.config == Config.from_dict(spec["config"])
    assert run.config.algo == "mcpo" and run.config.num_iterations == 3 and run.env_name == "LakeWorld"
    assert run.env.name == "LakeWorld" and run.seeds == 2 and run.shape == () and run.done == 3 and run.complete
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(run.metrics) == set(METRICS)
    for name in METRICS:
        assert run.metrics[name].shape == (2, 3)
        assert np.array_equal(run.metrics[name], np.asarray(metrics[name], np.float32), equal_nan=True), name
    with np.load(out / "params.npz") as z:  # the arrays by their pytree names, without the package
        names = sorted(n for n in z.files if n != "__meta__")
        assert "policy/params/mean/Dense_0/kernel" in names and "value/params/out/bias" in names
        for name in names:
            leaf = run.params
            for key in name.split("/"):
                leaf = leaf[key]
            assert leaf.dtype == z[name].dtype and np.array_equal(leaf, z[name]), name
    assert run.eval is not None and set(run.eval) >= {"task", "eval"}
    # the policy of seed 1 at the start state, through the run's own policy function
    import jax

    seed1 = jax.tree_util.tree_map(lambda x: x[1], run.params["policy"])
    mean, log_std = run.policy(seed1, np.asarray([-4.5, 4.5], np.float32))
    assert mean.shape == (2,) and np.array_equal(log_std, run.params["policy"]["params"]["log_std"][1])


def test_run_policy_works_under_jit_and_in_a_users_scan(runs: tuple[Path, Path]) -> None:
    """``Run.policy`` holds no Python branch on traced values (its static bundle is built once by load_run), so a
    user's own jitted evaluation loop can call it; the result equals the eager call."""
    import jax
    import jax.numpy as jnp

    from mcpo_jax.runner.folder import load_run

    run = load_run(runs[0])
    p = jax.tree_util.tree_map(lambda x: x[0], run.params["policy"])
    obs = jnp.asarray([[-4.5, 4.5], [0.0, 1.0]], jnp.float32)
    eager = run.policy(p, obs)

    def loop(p, obs):
        def body(o, _):
            mean, _ = run.policy(p, o)
            return jnp.clip(o + mean, -5.0, 5.0), mean
        return jax.lax.scan(body, obs, None, length=3)

    last, means = jax.jit(loop)(p, obs)
    np.testing.assert_allclose(means[0], eager[0], rtol=1e-6)
    assert last.shape == obs.shape and np.all(np.isfinite(np.asarray(means)))


def test_load_run_refuses_what_is_not_a_run(tmp_path: Path) -> None:
    from mcpo_jax import load_run

    with pytest.raises(ValueError, match="does not exist"):
        load_run(tmp_path / "missing")
    with pytest.raises(ValueError, match="neither checkpoint.npz nor config.json"):
        load_run(tmp_path)


@pytest.mark.parametrize("run_id", ["fig3/mcpo", "fig2/coast-cpo"])
def test_the_committed_results_load(run_id: str) -> None:
    from mcpo_jax import load_run

    out = ROOT / "results" / run_id
    run = load_run(out)
    assert run.complete and run.seeds == 10 and run.metrics["return"].shape == (10, 100)
    metrics = json.loads((out / "metrics.json").read_text())
    assert np.array_equal(run.metrics["unsafe_prob"], np.asarray(metrics["unsafe_prob"], np.float32), equal_nan=True)
    with np.load(out / "params.npz") as z:
        assert np.array_equal(run.params["policy"]["params"]["mean"]["out"]["kernel"],
                              z["policy/params/mean/out/kernel"])
    with np.load(out / "checkpoint.npz") as z, np.load(out / "params.npz") as p:  # final state = params.npz
        assert np.array_equal(z["state/params/policy/params/mean/out/kernel"], p["policy/params/mean/out/kernel"])
        assert np.array_equal(z["metrics/return"], np.asarray(metrics["return"], np.float32), equal_nan=True)


def test_mcpo_eval_with_the_runs_episodes_gives_the_runners_evaluation(
        runs: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The command in this process (the module's runs filled the session cache with the evaluation's program)
    out = tmp_path / "run"
    shutil.copytree(runs[0], out)
    before = json.loads((out / "eval.json").read_text())
    capsys.readouterr()
    assert cli.main(["eval", str(out), "--episodes", str(EPISODES), "--jax-cache", "none"]) == 0
    printed = capsys.readouterr().out
    assert "task (sampled actions, risks 0, 16 episodes x 2 seeds): return" in printed
    assert "mean (mean action, true risk, 16 episodes x 2 seeds): return" in printed
    after = json.loads((out / "eval.json").read_text())
    assert after["episodes"] == EPISODES == before["episodes"]
    for part in ("task", "eval", "mean"):
        for f in EVAL_FIELDS:
            np.testing.assert_allclose(after[part][f], before[part][f], rtol=1e-5, atol=1e-6, err_msg=f"{part} {f}")
    assert cli.main(["eval", str(out), "--episodes", "8", "--zero-risk", "--jax-cache", "none"]) == 0
    zero = json.loads((out / "eval.json").read_text())
    assert set(zero) == {"episodes", "task"} and zero["episodes"] == 8
    assert np.shape(zero["task"]["return"]) == (2,) and zero["task"]["return"] != after["task"]["return"]
    assert all(v == 0.0 for v in zero["task"]["unsafe_prob"])  # risks 0: nothing ends unsafe


def test_mcpo_plot_draws_two_runs_with_their_paths(runs: tuple[Path, Path], tmp_path: Path) -> None:
    from matplotlib.image import imread

    png = tmp_path / "two.png"
    assert cli.main(["plot", str(runs[0]), str(runs[1]), "--out", str(png), "--jax-cache", "none"]) == 0
    image = imread(png)
    # three curve panels (return, unsafe probability, safe return) over a row of two path panels
    assert image.shape[:2] == (round(2 * 4.2 * 120), round(3 * 4.6 * 120))
    assert image[..., :3].std() > 0.05
    assert cli.main(["plot", str(runs[0]), "--out", str(tmp_path / "x.jpg"), "--jax-cache", "none"]) == 2


def test_train_config_file_is_that_run_and_flags_override_it(runs: tuple[Path, Path], tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    # In this process (a finished run compiles nothing): the command's code, without a Python start per call.
    out = runs[0]
    assert cli.main(["train", "--config", str(out / "config.json"), "--out", str(out), "--quiet",
                     "--jax-cache", "none"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"{out} is complete (3 iterations, 2 seeds); nothing to train"
    assert lines[1].startswith(("final return", "no episode ended"))
    yaml = pytest.importorskip("yaml", reason="YAML needs PyYAML")
    spec = json.loads((out / "config.json").read_text())
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(spec))
    assert cli.main(["train", "--config", str(tmp_path / "run.yaml"), "--out", str(out), "--quiet",
                     "--jax-cache", "none"]) == 0
    assert "is complete" in capsys.readouterr().out.splitlines()[0]
    # a flag overrides the file: another run, refused in this folder naming the field
    rc = cli.main(["train", "--config", str(out / "config.json"), "--iterations", "4", "--out", str(out), "--quiet",
                   "--jax-cache", "none"])
    assert rc == 2


@pytest.mark.parametrize(("content", "name", "expected"), [
    ('{"config": {"algo": "mcpo"}, "sedes": 2}', "a.json", "unknown field 'sedes'; the fields are format, config"),
    ('{"config": {"n_head": 4}}', "a.json", "unknown Config field 'n_head'"),
    ('{"grid": {"delta": [0.1, 0.2]}}', "a.json", "has a grid (delta): train it with mcpo sweep"),
    ('{"config": ', "a.json", "is not valid JSON"),
    ("[1, 2]", "a.json", "must hold a mapping"),
    ("config: {algo: trpo}", "a.yaml", "algo must be one of cpo, mcpo"),
    ("env: LakeWrld", "a.yml", "did you mean 'LakeWorld'"),
])
def test_a_bad_config_file_is_one_line_naming_the_field(content: str, name: str, expected: str, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    if name.endswith(("yaml", "yml")):
        pytest.importorskip("yaml", reason="YAML needs PyYAML")
    (tmp_path / name).write_text(content)
    rc = cli.main(["train", "--config", str(tmp_path / name), "--out", str(tmp_path / "run"), "--quiet",
                   "--jax-cache", "none"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("mcpo: error:") and err.strip().count("\n") == 0, err
    assert expected in err, err
    assert not (tmp_path / "run").exists()


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_help_lists_every_command_and_every_flag_has_help_text() -> None:
    parser = cli_parser.build_parser()
    subs = _subparsers(parser)
    assert list(subs) == list(cli_parser.COMMANDS) == ["train", "sweep", "reproduce", "table1", "bench", "eval", "plot"]
    top = parser.format_help()
    for name in cli_parser.COMMANDS:
        assert f"    {name}" in top, name
    for name, sub in subs.items():
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help and action.help != argparse.SUPPRESS and len(action.help) > 8, (name, action.dest)
    env_help = next(a.help for a in subs["train"]._actions if a.dest == "env")
    import envs_jax

    assert list(cli_parser.ENV_NAMES) == envs_jax.registered()
    assert all(n in env_help for n in envs_jax.registered())


def test_help_starts_no_jax_backend(sub_env: dict[str, str]) -> None:
    """``mcpo train --help`` lists the envs without importing them (they create arrays, which starts JAX's
    backends before ``--host-devices`` could be applied)."""
    code = ("import contextlib, io, sys\nfrom mcpo_jax import cli\n"
            "with contextlib.redirect_stdout(io.StringIO()) as buf, contextlib.suppress(SystemExit):\n"
            "    cli.build_parser().parse_args(['train', '--help'])\n"
            "from jax._src import xla_bridge\n"
            "print('LakeWorld, ' in buf.getvalue() or 'LakeWorld' in buf.getvalue(), 'envs_jax' in sys.modules,"
            " bool(xla_bridge._backends))\n")
    proc = subprocess.run([sys.executable, "-c", code], env=sub_env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().splitlines()[-1] == "True False False", proc.stdout


def test_sweep_redraw_draws_the_committed_sweep_from_its_run_folders(tmp_path: Path) -> None:
    """``mcpo sweep --redraw`` redraws a finished sweep's figure from its run folders and writes nothing else."""
    from matplotlib.image import imread

    root = Path(__file__).resolve().parents[2] / "results" / "sweeps" / "lake_delta"
    out = tmp_path / "lake_delta"
    shutil.copytree(root, out)
    (out / "delta.png").unlink()
    before = {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert cli.main(["sweep", "--redraw", "--out", str(out), "--jax-cache", "none"]) == 0
    assert imread(out / "delta.png")[..., :3].std() > 0.05
    assert {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file() and p.name != "delta.png"} == before
    assert cli.main(["sweep", "--redraw", "--jax-cache", "none"]) == 2  # --redraw needs the folder
