"""``mcpo_jax.runner.loop.run``, the one runner of seed runs and grids, and the device helpers it shards with.

* A grid (3 unsafe rewards x 2 deltas, 1 seed) over 4 forced host devices (6 rows padded to 8) equals separate
  ``make_train`` runs of every point, bit for bit, and its evaluation made again on 2 devices is the same.
* MCPO is flat in the unsafe reward to the bit; CPO is not.
* Common random numbers (``-m slow``; test_bits.py has it in the fast suite): a seed run equals the grid run's
  row of the same point bit for bit.
* Resume: after a partial run it is bit-identical to an uninterrupted run; a finished run is not trained
  again; ``timing["env_steps"]`` counts only the iterations run in that call.
* Run folders: the files, an old-format folder refused naming the format, a folder of another run refused
  naming the differing fields, a finished run on another device count not trained again.
* ``mcpo sweep``'s files and figures; bad grids, counts and devices rejected before anything compiles.

Several devices on a CPU need ``--xla_force_host_platform_device_count`` before JAX starts, so the 4-device
runs are one subprocess (CPO), started first so that it runs while this process trains the MCPO grid. The
runs of this process compile with XLA's backend optimisation off (``fast_compile``) and share the session's
persistent compilation cache, so a run repeated here (interrupted and resumed, the API and the command)
loads its programs instead of compiling them again.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from mcpo_jax import cli
from mcpo_jax.algo.evaluate import EVAL_FIELDS
from mcpo_jax.algo.update import METRICS
from mcpo_jax.config import Config
from mcpo_jax.report import sweep_report
from mcpo_jax.runner import checkpoint, progress
from mcpo_jax.runner import devices as devices_lib
from mcpo_jax.runner.loop import run
from mcpo_jax.runner.spec import (
    FORMAT,
    check_out,
    plan_run,
    same_run,
    seed_keys,
    spec_differences,
    validate_grid,
)

TINY = dict(num_envs=32, num_steps=32, num_iterations=3, n_heads=4, value_epochs=2, value_minibatches=2,
            cg_iters=5, line_search_steps=5)
ENV = "LakeWorld"
# Short episodes and a small delta: safe episodes end inside the 32-step segments, the estimate J_C stays
# below 1 - delta, so CPO's steps are reward-driven (in the recovery case only the cost gradient counts).
OVERRIDES = {"max_steps": 16}
GRID = {"unsafe_reward": [0.0, -500.0, -5000.0], "delta": [0.02, 0.05]}
SEEDS = 1  # 6 rows; on 4 devices padded to 8
ROWS = 6
EVAL = 32
CHUNK = 1
STEPS_PER_ITERATION = ROWS * TINY["num_envs"] * TINY["num_steps"]

CHILD = r"""
import json, sys
import jax, numpy as np
import envs_jax
from mcpo_jax.algo.update import make_train
from mcpo_jax.config import Config
from mcpo_jax.runner import devices, loop

spec = json.loads(sys.argv[1])
cfg = Config(algo="cpo", **spec["tiny"])
kw = dict(grid=spec["grid"], seeds=spec["seeds"], eval_episodes=spec["eval"], chunk=spec["chunk"], progress=False)
res = {"sharded": loop.run(cfg, spec["env"], spec["overrides"], devices=4, out=spec["out"], **kw)}
# Started again on other devices: finished, nothing is trained again.
res["again"] = loop.run(cfg, spec["env"], spec["overrides"], devices=2, out=spec["out"], **kw)
out = {"padded": devices.layout(jax.devices()[:4], 6).padded}
for name, r in res.items():
    for key in ("num_devices", "rows"):
        out[f"{name}/{key}"] = r[key]
    for key in ("env_steps", "resumed_from"):
        out[f"{name}/timing/{key}"] = r["timing"][key]
    for m, v in r["metrics"].items():
        out[f"{name}/metrics/{m}"] = v
    for part in ("task", "eval"):
        for f, v in r[part].items():
            out[f"{name}/{part}/{f}"] = v
    for i, leaf in enumerate(jax.tree_util.tree_leaves(r["params"])):
        out[f"{name}/params/{i}"] = leaf

# Separate runs of every point: make_train's train with the point's hyperparameters and env params.
env, params = envs_jax.make(spec["env"], **spec["overrides"])
train = jax.jit(make_train(cfg, env, params))
for i, r in enumerate(spec["grid"]["unsafe_reward"]):
    for j, d in enumerate(spec["grid"]["delta"]):
        for s in range(spec["seeds"]):
            _, ep = envs_jax.make(spec["env"], **dict(spec["overrides"], unsafe_reward=r))
            state, m = train(jax.random.PRNGKey(s), cfg.replace(delta=d).hyperparams(), ep)
            for name in m:
                out[f"separate/{i}/{j}/{s}/metrics/{name}"] = np.asarray(m[name])
            for k, leaf in enumerate(jax.tree_util.tree_leaves(state.params)):
                out[f"separate/{i}/{j}/{s}/params/{k}"] = np.asarray(leaf)
np.savez(spec["path"], **out)
"""


def _leaves_equal(a, b) -> bool:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
                                      for x, y in zip(la, lb, strict=True))


def _results_equal(a: dict, b: dict) -> bool:
    return all(_leaves_equal(a[k], b[k]) for k in ("metrics", "params", "task", "eval"))


def _no_compile(*args, **kwargs):
    raise AssertionError("compiled before the spec was checked")


@pytest.fixture(scope="module")
def child_proc(tmp_path_factory, bits_env):
    """Start the 4-device CPO subprocess (XLA's backend optimisation off, as in every subprocess of the tests;
    every comparison below is between programs of that subprocess)."""
    folder = tmp_path_factory.mktemp("child")
    spec = dict(tiny=TINY, env=ENV, overrides=OVERRIDES, grid=GRID, seeds=SEEDS, eval=EVAL, chunk=CHUNK,
                out=str(folder / "run"), path=str(folder / "result.npz"))
    env = dict(bits_env, JAX_PLATFORMS="cpu", XLA_FLAGS=devices_lib.host_device_flags(bits_env["XLA_FLAGS"], 4))
    log = open(folder / "log.txt", "w+")  # noqa: SIM115 - closed in the teardown
    proc = subprocess.Popen([sys.executable, "-c", CHILD, json.dumps(spec)], env=env, stdout=log,
                            stderr=subprocess.STDOUT)
    yield proc, folder
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    log.close()


@pytest.fixture(scope="module")
def child(child_proc) -> dict[str, np.ndarray]:
    proc, folder = child_proc
    rc = proc.wait(timeout=900)
    assert rc == 0, (folder / "log.txt").read_text()[-5000:]
    with np.load(folder / "result.npz") as z:
        out = {k: z[k] for k in z.files}
    out["folder"] = folder / "run"
    return out


def _child_run(child: dict, name: str) -> dict:
    n = sum(1 for k in child if k.startswith(f"{name}/params/"))
    return {"axes": list(GRID), "grid": GRID, "params": [child[f"{name}/params/{i}"] for i in range(n)],
            "metrics": {k: child[f"{name}/metrics/{k}"] for k in METRICS},
            "task": {f: child[f"{name}/task/{f}"] for f in EVAL_FIELDS},
            "eval": {f: child[f"{name}/eval/{f}"] for f in EVAL_FIELDS}}


MCPO = Config(algo="mcpo", **TINY)
RUN_KW = dict(seeds=SEEDS, eval_episodes=EVAL, chunk=CHUNK, progress=False, fast_compile=True)


@pytest.fixture(scope="module")
def mcpo_out(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("mcpo") / "run"


@pytest.fixture(scope="module")
def mcpo(persistent_cache, mcpo_out) -> dict:
    """The MCPO grid on this process's one device, saved to ``mcpo_out``."""
    return run(MCPO, ENV, OVERRIDES, grid=GRID, out=mcpo_out, **RUN_KW)


POINT = (1, 1)  # unsafe_reward -500, delta 0.05


def _seed_point() -> tuple[Config, dict]:
    """The config and env overrides of a seed run of the grid's point ``POINT``."""
    i, j = POINT
    return MCPO.replace(delta=GRID["delta"][j]), dict(OVERRIDES, unsafe_reward=GRID["unsafe_reward"][i])


@pytest.fixture(scope="module")
def seed_run(mcpo, tmp_path_factory) -> dict:
    """A seed run of the grid's point ``POINT`` with as many seeds as the grid has rows, and seed 0 is the grid's
    seed 0."""
    config, overrides = _seed_point()
    return run(config, ENV, overrides, out=tmp_path_factory.mktemp("seeds") / "run", **dict(RUN_KW, seeds=ROWS))


@pytest.fixture(scope="module")
def seed_out(tmp_path_factory) -> Path:
    """The folder of that seed run after its first chunk, as far as a new run's check sees it: a checkpoint with
    the run's spec (``plan_run``, what ``run`` saves; the check reads the spec before any array)."""
    config, overrides = _seed_point()
    plan = plan_run(config, ENV, overrides, None, seeds=ROWS, seed0=0, chunk=CHUNK, eval_episodes=EVAL,
                    vmap_rows=1, fast_compile=True)
    out = tmp_path_factory.mktemp("seeds") / "run"
    checkpoint.save(out / "checkpoint.npz", {"x": np.zeros(3)}, {"spec": plan.spec, "done": 1})
    return out


# ----------------------------------------------------------------------------------------------
# Results


@pytest.mark.slow  # the fast suite has it in test_bits.py (seed 3 alone = the point of a sweep, MCPO)
def test_a_seed_run_equals_the_grid_runs_row_of_the_same_point_bit_for_bit(mcpo, seed_run):
    """Common random numbers: seed k is PRNGKey(seed0 + k) at every point, and a swept value is data, so
    seed 0 of the seed run is the grid's row of that point in every metric, parameter and evaluation."""
    i, j = POINT
    assert seed_run["axes"] == [] and seed_run["shape"] == () and seed_run["rows"] == mcpo["rows"] == ROWS
    assert seed_run["metrics"]["return"].shape == (ROWS, TINY["num_iterations"])

    def row(res: dict, idx: tuple) -> dict:
        return {k: jax.tree_util.tree_map(lambda x: x[idx], res[k]) for k in ("metrics", "params", "task", "eval")}

    assert _results_equal(row(seed_run, (0,)), row(mcpo, (i, j, 0)))
    assert not _leaves_equal(row(seed_run, (1,))["params"], row(mcpo, (i, j, 0))["params"])  # another seed
    assert np.array_equal(seed_keys(3, seed0=5)[0], jax.random.PRNGKey(5))


@pytest.mark.slow  # kept out of the fast suite's 5 minutes; run with -m slow
def test_resume_after_a_partial_run_is_bit_identical_and_counts_only_its_own_steps(mcpo, tmp_path, monkeypatch):
    out = tmp_path / "run"
    real_save = checkpoint.save
    calls = []

    def save_then_stop(path, tree, meta):
        real_save(path, tree, meta)
        if "done" not in meta:  # params.npz
            return
        calls.append(meta["done"])
        if meta["done"] == 1:
            raise KeyboardInterrupt  # killed after the first chunk's checkpoint

    monkeypatch.setattr(checkpoint, "save", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        run(MCPO, ENV, OVERRIDES, grid=GRID, out=out, **RUN_KW)
    assert checkpoint.read_meta(out / "checkpoint.npz")["done"] == 1
    # stopped after the first chunk's checkpoint, before its metrics.csv (the lock file stays, unlocked)
    assert sorted(p.name for p in out.iterdir()) == [".lock", "checkpoint.npz"]
    chunks, csv_rows = [], []

    def callback(chunk: progress.Chunk) -> None:  # after the chunk's checkpoint and metrics.csv
        chunks.append(chunk)
        csv_rows.append(len((out / "metrics.csv").read_text().splitlines()) - 1)

    res = run(MCPO, ENV, OVERRIDES, grid=GRID, out=out, callback=callback, **RUN_KW)
    assert calls == [1, 2, 3]  # resumed at iteration 1
    assert [(c.start, c.done, c.total) for c in chunks] == [(1, 2, 3), (2, 3, 3)]
    assert csv_rows == [2 * ROWS, 3 * ROWS]  # metrics.csv grows with every chunk
    for c in chunks:
        assert c.axes == ["unsafe_reward", "delta"] and c.grid == GRID and c.seeds == SEEDS and c.spec == res["spec"]
        assert c.env_steps == STEPS_PER_ITERATION and c.run_s > 0 and c.env_steps_per_s > 0
        for name in METRICS:  # the chunk's own iterations, grid-shaped
            assert np.array_equal(c.metrics[name], mcpo["metrics"][name][..., c.start:c.done], equal_nan=True), name
    assert _results_equal(res, mcpo)
    assert res["timing"]["resumed_from"] == 1 and mcpo["timing"]["resumed_from"] == 0
    assert res["timing"]["env_steps"] == 2 * STEPS_PER_ITERATION
    assert mcpo["timing"]["env_steps"] == 3 * STEPS_PER_ITERATION


# ----------------------------------------------------------------------------------------------
# Run folders


def test_a_run_folder_holds_the_spec_metrics_params_and_evaluation(mcpo, mcpo_out):
    assert mcpo["axes"] == ["unsafe_reward", "delta"] and mcpo["shape"] == (3, 2) and mcpo["grid"] == GRID
    assert mcpo["num_devices"] == 1 and mcpo["rows"] == ROWS
    spec = mcpo["spec"]
    assert spec["format"] == FORMAT and spec["grid"] == GRID and spec["fast_compile"] is True
    assert spec["config"]["delta"] == GRID["delta"][0]  # a swept field is stored at its first value ...
    assert spec["env_overrides"] == OVERRIDES  # ... and a swept env field is dropped from the overrides
    assert "devices" not in spec  # one device

    names = sorted(p.name for p in mcpo_out.iterdir())
    assert names == [".lock", "checkpoint.npz", "config.json", "eval.json", "metrics.csv", "metrics.json",
                     "params.npz"]
    assert json.loads((mcpo_out / "config.json").read_text()) == spec
    metrics = json.loads((mcpo_out / "metrics.json").read_text())
    assert set(metrics) == set(METRICS)
    for name in METRICS:
        assert np.array_equal(np.asarray(metrics[name], np.float32), mcpo["metrics"][name], equal_nan=True), name
    lines = (mcpo_out / "metrics.csv").read_text().splitlines()
    assert lines[0].split(",") == ["unsafe_reward", "delta", "seed", "iteration", *METRICS]
    assert len(lines) == 1 + ROWS * TINY["num_iterations"]
    assert lines[1].split(",")[:4] == ["0.0", "0.02", "0", "0"]
    assert lines[-1].split(",")[:4] == ["-5000.0", "0.05", "0", "2"]
    params, meta = checkpoint.load(mcpo_out / "params.npz", mcpo["params"])
    assert _leaves_equal(params, mcpo["params"]) and meta["spec"] == spec
    ev = json.loads((mcpo_out / "eval.json").read_text())
    for part in ("task", "eval"):
        for f in EVAL_FIELDS:
            assert np.array_equal(np.asarray(ev[part][f], np.float32), mcpo[part][f]), (part, f)
    assert checkpoint.read_meta(mcpo_out / "checkpoint.npz")["done"] == TINY["num_iterations"]


def test_load_run_and_evaluate_run_of_a_grid_folder(mcpo, mcpo_out):
    """``load_run`` of the grid folder gives the run's metrics and parameters grid-shaped, and ``evaluate_run``
    with the run's episodes gives its evaluation (both from the runner's keys; another compilation, so to
    float rounding)."""
    from mcpo_jax.runner.folder import evaluate_run, load_run

    loaded = load_run(mcpo_out)
    assert loaded.axes == ["unsafe_reward", "delta"] and loaded.grid == GRID and loaded.shape == (3, 2)
    assert loaded.point_label((1, 0)) == "unsafe_reward=-500, delta=0.02"
    assert loaded.point((2, 1))[0].delta == GRID["delta"][1]
    assert float(loaded.point((2, 1))[1].unsafe_reward) == GRID["unsafe_reward"][2]
    assert _leaves_equal(loaded.metrics, mcpo["metrics"]) and _leaves_equal(loaded.params, mcpo["params"])
    ev = evaluate_run(loaded, episodes=EVAL)
    for part in ("task", "eval"):
        for f in EVAL_FIELDS:
            np.testing.assert_allclose(ev[part][f], mcpo[part][f], rtol=1e-5, atol=1e-5, err_msg=f"{part} {f}")
    # MCPO is flat in the unsafe reward, but the true-risk return is not: the grid values reach the episodes
    assert not np.allclose(np.asarray(ev["eval"]["return"])[0], np.asarray(ev["eval"]["return"])[2])


def test_an_old_format_folder_is_refused_naming_the_format(mcpo, tmp_path, monkeypatch):
    """A checkpoint of the code before the run format existed: its spec has no "format" (and other Config
    fields). Refused, not converted, before anything compiles; ``force`` starts over."""
    old = {k: v for k, v in mcpo["spec"].items() if k != "format"}
    old["config"] = dict(old["config"], fvp="hessian", kernels="legacy")
    out = tmp_path / "old"
    checkpoint.save(out / "checkpoint.npz", {"x": np.zeros(3)}, {"spec": old, "done": 1})
    monkeypatch.setattr(jax, "jit", _no_compile)
    with pytest.raises(ValueError, match=rf"run format 1 by an older mcpo-jax; this version reads format {FORMAT}"):
        run(MCPO, ENV, OVERRIDES, grid=GRID, out=out, **RUN_KW)
    plan = plan_run(MCPO, ENV, OVERRIDES, GRID, seeds=SEEDS, seed0=0, chunk=CHUNK, eval_episodes=EVAL, vmap_rows=1,
                    fast_compile=True)
    assert plan.spec == mcpo["spec"]
    assert check_out(out, plan, force=True) is False  # force: start over
    assert check_out(out / "missing", plan, force=False) is False


@pytest.mark.parametrize(("folder", "change", "fields"), [
    ("seeds", dict(config=MCPO.replace(delta=0.3)), "config.delta"),
    ("seeds", dict(config=MCPO.replace(n_heads=8, delta=0.05)), "config.n_heads"),
    ("seeds", dict(seed0=1), "seed0"),
    ("seeds", dict(seeds=3), "seeds"),
    ("grid", dict(grid=dict(GRID, delta=[0.03, 0.05])), "config.delta, grid"),
    ("grid", dict(overrides=dict(OVERRIDES, rho=0.1)), "env_overrides"),
    ("grid", dict(eval_episodes=16), "eval_episodes"),
    ("grid", dict(fast_compile=False), "fast_compile"),
])
def test_a_folder_of_another_run_is_refused_naming_the_differing_fields(mcpo, mcpo_out, seed_out, folder, change,
                                                                        fields, monkeypatch):
    out = mcpo_out if folder == "grid" else seed_out
    before = (out / "checkpoint.npz").read_bytes()
    i, j = POINT
    kw = (dict(config=MCPO, overrides=OVERRIDES, grid=GRID, **RUN_KW) if folder == "grid" else
          dict(config=MCPO.replace(delta=GRID["delta"][j]), overrides=dict(OVERRIDES, unsafe_reward=-500.0),
               grid=None, **dict(RUN_KW, seeds=ROWS)))
    kw.update(change)
    monkeypatch.setattr(jax, "jit", _no_compile)
    with pytest.raises(ValueError, match=rf"belongs to a different run \({fields} differ\); use another out, or "
                                         rf"force \(--force\)"):
        run(kw.pop("config"), ENV, kw.pop("overrides"), out=out, **kw)
    assert (out / "checkpoint.npz").read_bytes() == before


def test_the_same_run_with_equivalent_env_overrides_is_the_same_run(mcpo):
    spec = mcpo["spec"]
    # Naming an env default (rho 0.25 in LakeWorld) builds the same env: the same run.
    same = dict(spec, env_overrides=dict(spec["env_overrides"], rho=0.25))
    assert same_run(spec, same) and spec_differences(spec, same) == []
    assert spec_differences(spec, dict(spec, env_overrides=dict(spec["env_overrides"], rho=0.3))) == [
        "env_overrides"]
    assert spec_differences("garbage", spec) == ["everything (the saved spec is unreadable)"]


# ----------------------------------------------------------------------------------------------
# mcpo sweep


def test_command_writes_csv_json_and_figures(mcpo, mcpo_out, tmp_path, capsys):
    # The command's runs compile as this module's API runs do (--fast-compile), so they are the same runs.
    out = tmp_path / "sweeps" / "tiny"
    argv = ["sweep", "--env", ENV, "--algo", "mcpo", "--unsafe-rewards", "0,-500,-5000", "--deltas", "0.02,0.05",
            "--seeds", str(SEEDS), "--iterations", "3", "--num-envs", "32", "--num-steps", "32",
            "--eval-episodes", str(EVAL), "--chunk", str(CHUNK), "--env-set", "max_steps=16", "--quiet",
            "--jax-cache", "none", "--fast-compile", "--out", str(out)]
    argv += [f"--set={k}={TINY[k]}" for k in ("n_heads", "value_epochs", "value_minibatches", "cg_iters",
                                              "line_search_steps")]
    assert cli.main(argv) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == [".lock", "delta.png", "mcpo", "sweep.csv", "sweep.json", "unsafe_reward.png"]
    for png in ("delta.png", "unsafe_reward.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The command's sweep is the API's run: the same spec and the same numbers.
    for name in ("config.json", "metrics.json", "eval.json"):
        assert (out / "mcpo" / name).read_text() == (mcpo_out / name).read_text(), name
    lines = (out / "sweep.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[:4] == ["algo", "unsafe_reward", "delta", "seed"] and "task_return" in header
    assert len(lines) == 1 + ROWS
    data = json.loads((out / "sweep.json").read_text())
    assert data["invariance"]["mcpo"]["identical"] is True and data["specs"]["mcpo"] == mcpo["spec"]
    runs = {(r["unsafe_reward"], r["delta"], r["seed"]): r for r in data["runs"]}
    for i, r in enumerate(GRID["unsafe_reward"]):
        for j, d in enumerate(GRID["delta"]):
            assert runs[(r, d, 0)]["task_return"] == pytest.approx(float(mcpo["task"]["return"][i, j, 0]), rel=1e-6)
    printed = capsys.readouterr().out
    assert "mcpo: 6 runs on 1 device(s)" in printed and "mcpo unsafe_reward=-5000" in printed
    # Both algorithms in one table and figure.
    fake_cpo = dict(mcpo, task={f: v - 1.0 for f, v in mcpo["task"].items()})
    written = sweep_report.write_outputs(tmp_path / "both", {"cpo": fake_cpo, "mcpo": mcpo}, ENV)
    assert [p.name for p in written] == ["sweep.csv", "sweep.json", "unsafe_reward.png", "delta.png"]
    rows = (tmp_path / "both" / "sweep.csv").read_text().splitlines()[1:]
    assert sorted({r.split(",")[0] for r in rows}) == ["cpo", "mcpo"] and len(rows) == 2 * ROWS
    assert not [p for p in (tmp_path / "both").iterdir() if p.name.startswith(".")]  # no temp files left


# ----------------------------------------------------------------------------------------------
# Bad input, before anything compiles


@pytest.mark.parametrize(
    "grid,field",
    [({"unsafe_reward": []}, "unsafe_reward"), ({"num_envs": [8, 16]}, "num_envs"),
     ({"max_steps": [16]}, "max_steps"), ({"algo": [0]}, "algo"), ({"unsafe_rewards": [0.0]}, "unsafe_rewards"),
     ({"rho": [0.1, float("nan")]}, "rho"), ({"delta": [float("inf")]}, "delta"), ({"goal": [1.0]}, "goal"),
     ({"delta": [0.1, 1.5]}, "delta"), ({"rho": [2.0]}, "rho"), ({"unsafe_reward": ["-5"]}, "unsafe_reward"),
     ({"unsafe_reward": [True]}, "unsafe_reward"), ({"unsafe_reward": -5.0}, "unsafe_reward"),
     ({"delta": [0.1], "bogus": [1.0]}, "bogus")],
)
def test_bad_grids_raise_value_error_naming_the_field_before_compiling(grid, field, monkeypatch):
    monkeypatch.setattr(jax, "jit", _no_compile)
    with pytest.raises(ValueError, match=field):
        run(MCPO, ENV, OVERRIDES, grid=grid, seeds=1, progress=False)


def test_bad_counts_devices_and_command_errors(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(jax, "jit", _no_compile)
    config = Config(algo="cpo", **TINY)
    n = len(jax.devices())
    for kwargs, message in ((dict(seeds=0), "seeds must be an integer >= 1"), (dict(seeds=2.0), "seeds"),
                            (dict(seed0=-1), "seed0"), (dict(eval_episodes=-1), "eval_episodes"),
                            (dict(chunk=0), "chunk"), (dict(devices=[]), "devices must be a non-empty"),
                            (dict(devices=n + 1), rf"devices must be an integer in \[1, {n}\]"),
                            (dict(devices=0), "devices"), (dict(devices=True), "devices"),
                            (dict(out=tmp_path / "file"), "out must be a directory")):
        (tmp_path / "file").write_text("x")
        with pytest.raises(ValueError, match=message):
            run(config, ENV, OVERRIDES, grid={"delta": [0.1]}, progress=False, **kwargs)
    with pytest.raises(ValueError, match="config must be an mcpo_jax.config.Config"):
        run(config.to_dict(), ENV, OVERRIDES)
    with pytest.raises(ValueError, match="unknown env name"):
        run(config, "LakeWrld", {})
    assert validate_grid(config, "Foraging", {}, {"num_to_collect": [5, 6]})[0].dtype is np.int32
    with pytest.raises(ValueError, match="num_to_collect"):
        validate_grid(config, "Foraging", {}, {"num_to_collect": [5.5]})
    assert cli.main(["sweep", "--grid", "num_steps=16,32", "--quick", "--jax-cache", "none"]) == 2
    assert "num_steps" in capsys.readouterr().err
    assert cli.main(["sweep", "--env", "LakeWorld", "--jax-cache", "none"]) == 2
    assert "nothing to sweep" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# Device helpers


def test_device_helpers_validate_and_lay_out_rows():
    assert devices_lib.host_device_flags("--a --xla_force_host_platform_device_count=2 --b", 4) == (
        "--a --b --xla_force_host_platform_device_count=4")
    assert devices_lib.host_device_flags("", 3) == "--xla_force_host_platform_device_count=3"
    with pytest.raises(ValueError, match="host_devices must be an integer >= 1"):
        devices_lib.use_host_devices(0)
    jax.devices()  # the backends are running in this process
    with pytest.raises(ValueError, match="before JAX starts its backends"):
        devices_lib.use_host_devices(2)
    available = jax.devices()
    assert devices_lib.select_devices(None, 3) == tuple(available[: max(d for d in range(1, len(available) + 1)
                                                                         if 3 % d == 0)])
    assert devices_lib.select_devices(1, 5) == (available[0],)
    assert devices_lib.select_devices([available[0]], 5) == (available[0],)
    with pytest.raises(ValueError, match="distinct"):
        devices_lib.select_devices([available[0], available[0]], 5)
    lay = devices_lib.layout(available[:1], 3, vmap_rows=2)  # 3 rows in one block of 4 (vmapped pairs)
    assert (lay.per_device, lay.padded, lay.local) == (4, 4, (0,))
    assert devices_lib.layout(available[:1] * 4, 6).per_device == 2  # arithmetic only: 6 rows over 4 devices
    assert devices_lib.layout(available[:1] * 4, 6, vmap_rows=3).padded == 12
    with pytest.raises(ValueError, match="vmap_rows must be an integer >= 1"):
        devices_lib.layout(available[:1], 3, vmap_rows=0)
    x = np.arange(6.0).reshape(3, 2)
    (part,) = devices_lib.put(lay, {"x": x})  # padded with copies of the last row
    assert part["x"].shape == (4, 2) and np.array_equal(np.asarray(part["x"])[3], x[-1])
    assert np.array_equal(devices_lib.to_host(lay, [part])["x"], x)
    # one row at a time, or vmapped blocks of rows: each row gets fn of its own arguments
    fn = lambda a, b: {"y": a * b[0] + jax.numpy.sum(a)}
    b = np.asarray([[2.0], [3.0], [4.0], [5.0]])
    for width in (1, 2, 4):
        y = jax.jit(devices_lib.map_rows(fn, width))(np.asarray(part["x"]), b)["y"]
        assert np.allclose(y, [fn(r, s)["y"] for r, s in zip(np.asarray(part["x"]), b, strict=True)]), width
    run_rows = devices_lib.compile_rows(lay, fn, [part["x"]], [b])
    assert np.allclose(devices_lib.to_host(lay, run_rows([part["x"]], [b]))["y"], [r * s[0] + r.sum()
                                                                                for r, s in zip(x, b, strict=False)])


# ----------------------------------------------------------------------------------------------
# The unsafe reward; the 4-device subprocess (-m slow)


def test_mcpo_is_flat_in_the_unsafe_reward_to_the_bit(mcpo):
    m = mcpo["metrics"]
    assert m["return"].shape == (3, 2, SEEDS, TINY["num_iterations"])
    assert np.sum(m["unsafe_prob"]) > 0  # the unsafe reward was actually paid
    assert np.all(m["optim_case"] >= 2) and np.all(m["accepted"] == 1)  # reward-driven steps
    for i in (1, 2):
        for name in METRICS:
            if name != "return":
                assert np.array_equal(m[name][i], m[name][0], equal_nan=True), (i, name)
        assert not np.array_equal(m["return"][i], m["return"][0])
        assert _leaves_equal(jax.tree_util.tree_map(lambda x, i=i: x[i], mcpo["params"]),
                             jax.tree_util.tree_map(lambda x: x[0], mcpo["params"]))
        for f in EVAL_FIELDS:
            assert np.array_equal(mcpo["task"][f][i], mcpo["task"][f][0]), f
    # The summary that the figure and sweep.json report says the same.
    assert sweep_report.invariance(mcpo) == {"params_identical": True, "identical": True, "differing": []}
    assert sweep_report.invariance(mcpo, "seed") is None


# The 4-device CPO subprocess (below) is -m slow: test_bits.py has, in the fast suite, a sweep's point and a
# padded layout on 2 devices to the bits of a run alone, and a checkpoint resumed on another device count.
@pytest.mark.slow
def test_cpo_follows_the_unsafe_reward(child):
    # CPO (same grid, in the subprocess): its steps are reward-driven too, and they follow the unsafe reward.
    cpo = _child_run(child, "sharded")
    assert np.all(cpo["metrics"]["optim_case"] >= 2)
    for i in (1, 2):
        assert any(not np.array_equal(leaf[i], leaf[0]) for leaf in cpo["params"]), i
        assert not np.array_equal(cpo["task"]["return"][i], cpo["task"]["return"][0]), i
    inv = sweep_report.invariance(cpo)
    assert not inv["params_identical"] and not inv["identical"] and "task/return" in inv["differing"]


@pytest.mark.slow
def test_sharded_equals_separate_runs(child):
    """(Its evaluation on another device count: the next test, where the finished run is evaluated again on 2.)"""
    assert int(child["sharded/num_devices"]) == 4 and int(child["padded"]) == 8
    assert int(child["sharded/rows"]) == ROWS  # the padding copies are dropped
    sharded = _child_run(child, "sharded")
    for name in METRICS:
        assert sharded["metrics"][name].shape == (3, 2, SEEDS, TINY["num_iterations"])
    # Each row equals a separate make_train run of its point (so the grid order and the padding are right) ...
    for i in range(3):
        for j in range(2):
            for s in range(SEEDS):
                for name in METRICS:
                    assert np.array_equal(sharded["metrics"][name][i, j, s],
                                          child[f"separate/{i}/{j}/{s}/metrics/{name}"], equal_nan=True), (i, j, name)
                for k, leaf in enumerate(sharded["params"]):
                    assert np.array_equal(leaf[i, j, s], child[f"separate/{i}/{j}/{s}/params/{k}"]), (i, j, k)
    # ... and the points really differ (the comparison above is not between copies of one run).
    ret = sharded["metrics"]["return"]
    assert not np.allclose(ret[0], ret[2])


@pytest.mark.slow
def test_a_finished_run_started_again_on_another_device_count_trains_nothing(child):
    """Started again on 2 of the 4 devices, a finished run trains nothing (``env_steps`` 0) and returns the same
    result, its evaluation made again on 2 devices included: the device count is not part of a run's
    identity."""
    sharded, again = _child_run(child, "sharded"), _child_run(child, "again")
    assert _results_equal(again, sharded)
    assert int(child["sharded/timing/env_steps"]) == 3 * STEPS_PER_ITERATION
    assert int(child["again/timing/resumed_from"]) == 3 and int(child["again/timing/env_steps"]) == 0
    assert "devices" not in json.loads((child["folder"] / "config.json").read_text())
