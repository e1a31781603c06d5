"""Sweeps: sharded == single device == separate runs (3 x 2 points, 1 seed, on 4 forced host devices, so
the rows do not divide the devices), MCPO flat in the unsafe reward to the bit and CPO not, resume after
an interruption, the command's files, and bad specs rejected before anything compiles.

Compile time dominates, so the heavy work is shared: one CPO sweep family runs in a subprocess with 4
forced host devices (started first, it runs while this process compiles the MCPO sweep), and every MCPO
test reuses the same sweep shape, whose compiled programs ``mcpo_jax.sweep`` caches.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from mcpo_jax import checkpoint, cli
from mcpo_jax import sweep as sw
from mcpo_jax.config import Config
from mcpo_jax.train import METRICS

TINY = dict(num_envs=32, num_steps=32, num_iterations=3, n_heads=4, value_epochs=2, value_minibatches=2,
            cg_iters=5, line_search_steps=5)
ENV = "LakeWorld"
# Short episodes and a small delta: safe episodes end inside the 32-step segments, the estimate J_C stays
# below 1 - delta, so CPO's steps are reward-driven (in the recovery case only the cost gradient counts).
OVERRIDES = {"max_steps": 16}
GRID = {"unsafe_reward": [0.0, -500.0, -5000.0], "delta": [0.02, 0.05]}
SEEDS = 1  # 6 rows on 4 devices: padded to 8
EVAL = 32
CHUNK = 1

CHILD = r"""
import json, re, sys
import jax, numpy as np
import envs_jax
from mcpo_jax import sweep as sw
from mcpo_jax.config import Config
from mcpo_jax.train import make_trainer

spec = json.loads(sys.argv[1])
compiled = []
orig_get = sw._Programs.get
def get(self, what, args, k=0):
    c, dt = orig_get(self, what, args, k)
    compiled.append(c)
    return c, dt
sw._Programs.get = get

cfg = Config(algo="cpo", **spec["tiny"])
kw = dict(seeds=spec["seeds"], eval_episodes=spec["eval"], chunk=spec["chunk"])
out = {}
sharded = sw.sweep(cfg, spec["env"], spec["overrides"], spec["grid"], **kw)
n_sharded_programs = len(compiled)
single = sw.sweep(cfg, spec["env"], spec["overrides"], spec["grid"], devices=[jax.devices()[0]], **kw)
for name, res in (("sharded", sharded), ("single", single)):
    out[f"{name}/num_devices"] = res["num_devices"]
    out[f"{name}/padded_rows"] = res["padded_rows"]
    for m, v in res["metrics"].items():
        out[f"{name}/metrics/{m}"] = v
    for f in sw.EVAL_FIELDS:
        out[f"{name}/task/{f}"] = res["task"][f]
        out[f"{name}/eval/{f}"] = res["eval"][f]
    for i, leaf in enumerate(jax.tree_util.tree_leaves(res["params"])):
        out[f"{name}/params/{i}"] = leaf
text = "".join(c.as_text() for c in compiled[:n_sharded_programs])
out["collectives"] = len(re.findall(r"all-gather|all-reduce|collective-permute|all-to-all|reduce-scatter", text))

# Separate runs of every point: trainer.train with the point's hyperparameters and env params.
env, params = envs_jax.make(spec["env"], **spec["overrides"])
train = jax.jit(make_trainer(cfg, env, params).train)
for i, r in enumerate(spec["grid"]["unsafe_reward"]):
    for j, d in enumerate(spec["grid"]["delta"]):
        for s in range(spec["seeds"]):
            hp = cfg.replace(delta=d).hyperparams()
            _, ep = envs_jax.make(spec["env"], **dict(spec["overrides"], unsafe_reward=r))
            state, m = train(jax.random.PRNGKey(s), hp, ep)
            for name in m:
                out[f"separate/{i}/{j}/{s}/metrics/{name}"] = np.asarray(m[name])
            for k, leaf in enumerate(jax.tree_util.tree_leaves(state.params)):
                out[f"separate/{i}/{j}/{s}/params/{k}"] = np.asarray(leaf)
np.savez(spec["path"], **out)
"""


def _leaves_equal(a, b) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True))


@pytest.fixture(scope="module")
def child_proc(tmp_path_factory):
    """Start the 4-device CPO subprocess (optimisation level 0 halves XLA's compile time; every
    comparison below is between programs of that subprocess)."""
    folder = tmp_path_factory.mktemp("child")
    spec = dict(tiny=TINY, env=ENV, overrides=OVERRIDES, grid=GRID, seeds=SEEDS, eval=EVAL, chunk=CHUNK,
                path=str(folder / "result.npz"))
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS="--xla_force_host_platform_device_count=4 --xla_backend_optimization_level=0")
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
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def mcpo(child_proc) -> dict:
    return sw.sweep(Config(algo="mcpo", **TINY), ENV, OVERRIDES, GRID, SEEDS, eval_episodes=EVAL, chunk=CHUNK)


def _params(child: dict[str, np.ndarray], prefix: str) -> list[np.ndarray]:
    n = sum(1 for k in child if k.startswith(prefix + "/params/"))
    return [child[f"{prefix}/params/{i}"] for i in range(n)]


# ----------------------------------------------------------------------------------------------


def test_mcpo_is_flat_in_the_unsafe_reward_to_the_bit_and_cpo_is_not(mcpo, child):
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
        for f in sw.EVAL_FIELDS:
            assert np.array_equal(mcpo["task"][f][i], mcpo["task"][f][0]), f
    # CPO (same grid, in the subprocess): its steps are reward-driven too, and they follow the unsafe reward.
    assert np.all(child["sharded/metrics/optim_case"] >= 2)
    cpo_params = _params(child, "sharded")
    for i in (1, 2):
        assert any(not np.array_equal(leaf[i], leaf[0]) for leaf in cpo_params), i
        assert not np.array_equal(child["sharded/task/return"][i], child["sharded/task/return"][0]), i
    # The summary that the figure and sweep.json report says the same.
    inv = sw.invariance(mcpo)
    assert inv == {"params_identical": True, "identical": True, "differing": []}
    cpo = {"axes": list(GRID), "grid": GRID, "params": cpo_params,
           "metrics": {k: child[f"sharded/metrics/{k}"] for k in METRICS},
           "task": {f: child[f"sharded/task/{f}"] for f in sw.EVAL_FIELDS},
           "eval": {f: child[f"sharded/eval/{f}"] for f in sw.EVAL_FIELDS}}
    inv = sw.invariance(cpo)
    assert not inv["params_identical"] and not inv["identical"] and "task/return" in inv["differing"]
    assert sw.invariance(mcpo, "seed") is None


def test_sharded_equals_single_device_and_separate_runs(child):
    assert int(child["sharded/num_devices"]) == 4 and int(child["sharded/padded_rows"]) == 8
    assert int(child["single/num_devices"]) == 1 and int(child["single/padded_rows"]) == 6
    assert int(child["collectives"]) == 0  # the rows are independent: nothing crosses devices
    tol = dict(rtol=1e-4, atol=1e-4)
    for name in METRICS:
        np.testing.assert_allclose(child[f"sharded/metrics/{name}"], child[f"single/metrics/{name}"],
                                   err_msg=name, **tol)
    for part in ("task", "eval"):
        for f in sw.EVAL_FIELDS:
            np.testing.assert_allclose(child[f"sharded/{part}/{f}"], child[f"single/{part}/{f}"], **tol)
    for a, b in zip(_params(child, "sharded"), _params(child, "single"), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    # Each row equals a separate run of its point (so the grid order and the padding are right) ...
    for i in range(3):
        for j in range(2):
            for s in range(SEEDS):
                for name in METRICS:
                    np.testing.assert_allclose(child[f"sharded/metrics/{name}"][i, j, s],
                                               child[f"separate/{i}/{j}/{s}/metrics/{name}"],
                                               err_msg=f"{i} {j} {name}", **tol)
                for k, leaf in enumerate(_params(child, "sharded")):
                    np.testing.assert_allclose(leaf[i, j, s], child[f"separate/{i}/{j}/{s}/params/{k}"],
                                               rtol=1e-4, atol=1e-5)
    # ... and the points really differ (the comparison above is not between copies of one run).
    ret = child["sharded/metrics/return"]
    assert not np.allclose(ret[0], ret[2])


def test_resume_after_an_interruption_is_bit_identical(mcpo, tmp_path, monkeypatch):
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
    config = Config(algo="mcpo", **TINY)
    with pytest.raises(KeyboardInterrupt):
        sw.sweep(config, ENV, OVERRIDES, GRID, SEEDS, out=out, chunk=CHUNK, eval_episodes=EVAL)
    assert checkpoint.read_meta(out / "checkpoint.npz")["done"] == 1
    res = sw.sweep(config, ENV, OVERRIDES, GRID, SEEDS, out=out, chunk=CHUNK, eval_episodes=EVAL)
    assert calls == [1, 2, 3]  # resumed at iteration 1
    assert _leaves_equal(res["metrics"], mcpo["metrics"])
    assert _leaves_equal(res["params"], mcpo["params"])
    assert _leaves_equal((res["task"], res["eval"]), (mcpo["task"], mcpo["eval"]))
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.npz", "params.npz", "sweep.json"]
    data = json.loads((out / "sweep.json").read_text())
    assert data["grid"] == GRID and data["shape"] == [3, 2]
    np.testing.assert_array_equal(np.asarray(data["task"]["return"], np.float32), res["task"]["return"])
    # Another sweep in the same folder is refused before anything compiles.
    monkeypatch.setattr(jax, "jit", _no_compile)
    with pytest.raises(ValueError, match="different sweep"):
        sw.sweep(config, ENV, OVERRIDES, dict(GRID, delta=[0.03, 0.05]), SEEDS, out=out, chunk=CHUNK,
                 eval_episodes=EVAL)


def test_command_writes_csv_json_and_figures(mcpo, tmp_path, capsys):
    out = tmp_path / "sweeps" / "tiny"
    argv = ["sweep", "--env", ENV, "--algo", "mcpo", "--unsafe-rewards", "0,-500,-5000", "--deltas", "0.02,0.05",
            "--seeds", str(SEEDS), "--iterations", "3", "--num-envs", "32", "--num-steps", "32",
            "--eval-episodes", str(EVAL), "--chunk", str(CHUNK), "--env-set", "max_steps=16", "--quiet",
            "--out", str(out)]
    argv += [f"--set={k}={TINY[k]}" for k in ("n_heads", "value_epochs", "value_minibatches", "cg_iters",
                                              "line_search_steps")]
    assert cli.main(argv) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["delta.png", "mcpo", "sweep.csv", "sweep.json", "unsafe_reward.png"]
    for png in ("delta.png", "unsafe_reward.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lines = (out / "sweep.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[:4] == ["algo", "unsafe_reward", "delta", "seed"] and "task_return" in header
    assert len(lines) == 1 + 6 * SEEDS
    # The command's sweep is the API's sweep (same programs, same keys): the files hold its numbers.
    data = json.loads((out / "sweep.json").read_text())
    runs = {(r["unsafe_reward"], r["delta"], r["seed"]): r for r in data["runs"]}
    for i, r in enumerate(GRID["unsafe_reward"]):
        for j, d in enumerate(GRID["delta"]):
            assert runs[(r, d, 0)]["task_return"] == pytest.approx(
                float(mcpo["task"]["return"][i, j, 0]), rel=1e-6)
    assert "mcpo unsafe_reward=-5000" in capsys.readouterr().out
    # Both algorithms in one table and figure.
    fake_cpo = dict(mcpo, task={f: v - 1.0 for f, v in mcpo["task"].items()})
    written = sw.write_outputs(tmp_path / "both", {"cpo": fake_cpo, "mcpo": mcpo}, ENV)
    assert [p.name for p in written] == ["sweep.csv", "sweep.json", "unsafe_reward.png", "delta.png"]
    rows = (tmp_path / "both" / "sweep.csv").read_text().splitlines()[1:]
    assert sorted({r.split(",")[0] for r in rows}) == ["cpo", "mcpo"] and len(rows) == 12
    assert not [p for p in (tmp_path / "both").iterdir() if p.name.startswith(".")]  # no temp files left


def _no_compile(*args, **kwargs):
    raise AssertionError("compiled before the spec was checked")


@pytest.mark.parametrize(
    "grid,field",
    [({"unsafe_reward": []}, "unsafe_reward"), ({"num_envs": [8, 16]}, "num_envs"),
     ({"max_steps": [16]}, "max_steps"), ({"algo": [0]}, "algo"), ({"unsafe_rewards": [0.0]}, "unsafe_rewards"),
     ({"rho": [0.1, float("nan")]}, "rho"), ({"delta": [float("inf")]}, "delta"), ({"goal": [1.0]}, "goal"),
     ({"delta": [0.1, 1.5]}, "delta"), ({"rho": [2.0]}, "rho"), ({"unsafe_reward": ["-5"]}, "unsafe_reward"),
     ({"unsafe_reward": [True]}, "unsafe_reward"), ({"unsafe_reward": -5.0}, "unsafe_reward"),
     ({"delta": [0.1], "bogus": [1.0]}, "bogus")],
)
def test_bad_specs_raise_value_error_naming_the_field_before_compiling(grid, field, monkeypatch):
    monkeypatch.setattr(jax, "jit", _no_compile)
    with pytest.raises(ValueError, match=field):
        sw.sweep(Config(algo="mcpo", **TINY), ENV, OVERRIDES, grid, seeds=1)


def test_bad_counts_and_command_errors(monkeypatch, capsys):
    monkeypatch.setattr(jax, "jit", _no_compile)
    config = Config(algo="cpo", **TINY)
    for kwargs, field in ((dict(seeds=0), "seeds"), (dict(seeds=2.0), "seeds"), (dict(eval_episodes=0), "eval"),
                          (dict(chunk=0), "chunk"), (dict(devices=[]), "devices")):
        with pytest.raises(ValueError, match=field):
            sw.sweep(config, ENV, OVERRIDES, {"delta": [0.1]}, **kwargs)
    assert sw.validate_grid(config, "Foraging", {}, {"num_to_collect": [5, 6]})[0].dtype is np.int32
    with pytest.raises(ValueError, match="num_to_collect"):
        sw.validate_grid(config, "Foraging", {}, {"num_to_collect": [5.5]})
    assert cli.main(["sweep", "--grid", "num_steps=16,32", "--quick"]) == 2
    assert "num_steps" in capsys.readouterr().err
    assert cli.main(["sweep", "--env", "LakeWorld"]) == 2  # nothing to sweep
    assert "nothing to sweep" in capsys.readouterr().err
