"""The benchmark (``mcpo_jax.bench``): argument checks, the JSON it writes, and its loop-corrected FLOP counts.

Tiny sizes throughout; the suite compiles with XLA's backend optimisation off (``tests/conftest.py``), which
changes run times but not the FLOP counts the tests check.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from mcpo_jax import bench
from mcpo_jax.algo import update as upd
from mcpo_jax.algo.ops.vmap_cond import run_if
from mcpo_jax.bench import env as bench_env
from mcpo_jax.bench import flops, machine
from mcpo_jax.bench import sweep as bench_sweep
from mcpo_jax.bench import train as bench_train
from mcpo_jax.config import Config
from mcpo_jax.runner import devices
from mcpo_jax.runner.spec import seed_keys

TINY_TRAIN = dict(algos=("mcpo",), seeds=(2,), train_envs=8, train_steps=10, repeats=1)


# ------------------------------------------------------------------------------------------------
# Arguments


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(what=("nonsense",)), "what"),
        (dict(what="env"), "what"),
        (dict(what=()), "what"),
        (dict(envs=("Nope",)), "envs"),
        (dict(num_envs=(0,)), "num_envs"),
        (dict(num_envs=(2.5,)), "num_envs"),
        (dict(num_steps=0), "num_steps"),
        (dict(max_env_steps=0), "max_env_steps"),
        (dict(repeats=0), "repeats"),
        (dict(seed=-1), "seed"),
        (dict(algos=("ppo",)), "algos"),
        (dict(seeds=(0,)), "seeds"),
        (dict(seeds=(True,)), "seeds"),
        (dict(train_envs=0), "train_envs"),
        (dict(train_steps=-3), "train_steps"),
        (dict(train_envs=2, train_steps=2), "train_envs x train_steps"),  # fewer samples than value minibatches
        (dict(host_devices=(0,)), "host_devices"),
        (dict(host_devices=(1, 2.0)), "host_devices"),
        (dict(phases="yes"), "phases"),
        (dict(out=3), "out"),
    ],
)
def test_bad_arguments_raise_value_error_naming_them(kwargs, name, tmp_path, monkeypatch) -> None:
    def no_compile(*args, **kwargs):
        raise AssertionError("compiled before validating")

    monkeypatch.setattr(bench, "bench_env", no_compile)
    monkeypatch.setattr(bench, "bench_matmul", no_compile)
    args = dict(what=("env",), out=str(tmp_path / "x.json"))
    args.update(kwargs)
    what = args.pop("what")
    with pytest.raises(ValueError, match=name):
        bench.run_benchmarks(what, **args)
    assert not (tmp_path / "x.json").exists()


def test_out_may_not_be_a_directory(tmp_path) -> None:
    with pytest.raises(ValueError, match="out"):
        bench.run_benchmarks(("env",), out=str(tmp_path))


def test_error_lists_the_allowed_values() -> None:
    with pytest.raises(ValueError, match="env, train, sweep, matmul"):
        bench.run_benchmarks(("envs",))
    with pytest.raises(ValueError, match="LakeWorld"):
        bench.run_benchmarks(("env",), envs=("lakeworld",))


# ------------------------------------------------------------------------------------------------
# FLOP counts: the trip-count correction


def test_scan_flops_are_trip_count_times_one_body() -> None:
    m, k, n = 48, 32, 32
    x = jnp.ones((m, k))
    w = jnp.ones((k, n))
    by_hand = 2 * m * n * k  # one [m, k] @ [k, n]
    for length in (1, 10, 100):
        def f(x, w, length=length):
            return jax.lax.scan(lambda c, _: (c @ w, None), x, None, length=length)[0]

        cost = flops.corrected_cost(f, x, w)
        assert cost["xla_flops"] == pytest.approx(by_hand, rel=1e-3)  # XLA: the body once, whatever the length
        assert cost["flops"] == pytest.approx(by_hand * length, rel=1e-3)
        assert cost["loops"] == [f"scan x{length}"] and cost["uncorrected"] == 0


def test_nested_unrolled_vmapped_and_fori_loops_are_counted_at_their_trip_counts() -> None:
    m, k = 16, 16
    x = jnp.ones((m, k))
    w = jnp.ones((k, k))
    one = 2 * m * k * k

    def nested(x, w):  # 4 x 5 products
        inner = lambda c: jax.lax.scan(lambda d, _: (d @ w, None), c, None, length=5)[0]
        return jax.lax.scan(lambda c, _: (inner(c), None), x, None, length=4)[0]

    assert flops.corrected_cost(nested, x, w)["flops"] == pytest.approx(20 * one, rel=1e-3)
    xs = jnp.ones((3, m, k))
    assert flops.corrected_cost(jax.vmap(nested, (0, None)), xs, w)["flops"] == pytest.approx(60 * one, rel=1e-3)
    for unroll in (2, 3, True):  # XLA counts the unrolled copies; the correction must not count them twice
        def unrolled(x, w, unroll=unroll):
            return jax.lax.scan(lambda c, _: (c @ w, None), x, None, length=10, unroll=unroll)[0]

        assert flops.corrected_cost(unrolled, x, w)["flops"] == pytest.approx(10 * one, rel=1e-3)
    fori = lambda x, w: jax.lax.fori_loop(0, 7, lambda i, c: c @ w, x)
    assert flops.corrected_cost(fori, x, w)["flops"] == pytest.approx(7 * one, rel=1e-3)


def test_transcendentals_are_corrected_too() -> None:
    x = jnp.ones((100, 50))
    f = lambda x: jax.lax.scan(lambda c, _: (jnp.tanh(c), None), x, None, length=30)[0]
    cost = flops.corrected_cost(f, x)
    assert cost["xla_transcendentals"] == pytest.approx(5000)
    assert cost["transcendentals"] == pytest.approx(30 * 5000)


def test_cond_branches_are_counted_as_asked() -> None:
    m = 16
    w = jnp.ones((m, m))
    one = 2 * m**3

    def g(p, x):  # a run_if holding a scan of 6 products: 2 batch members -> 12 products when taken
        return run_if(p, lambda a: jax.lax.scan(lambda d, _: (d @ w, None), a, None, length=6)[0], x)

    args = (jnp.array([True, False]), jnp.ones((2, m, m)))
    assert flops.corrected_cost(jax.vmap(g), *args)["flops"] == pytest.approx(12 * one, rel=0.01)
    assert flops.corrected_cost(jax.vmap(g), *args, conds="min")["flops"] < 0.1 * one  # the selects only


def test_while_loops_of_unknown_length_are_reported() -> None:
    x = jnp.ones((8, 8))
    f = lambda x: jax.lax.while_loop(lambda c: c[0, 0] < 100.0, lambda c: c @ c + 1.0, x)
    cost = flops.corrected_cost(f, x)
    assert cost["uncorrected"] == 1 and cost["flops"] == cost["xla_flops"]


def test_cost_analysis_as_list_or_dict() -> None:
    class Fake:
        def __init__(self, value):
            self.value = value

        def cost_analysis(self):
            return self.value

    assert flops.xla_cost(Fake({"flops": 3.0, "transcendentals": 1.0})) == (3.0, 1.0)
    assert flops.xla_cost(Fake([{"flops": 3.0}, {"flops": 2.0, "transcendentals": 4.0}])) == (5.0, 4.0)
    assert flops.xla_cost(Fake(None)) == (0.0, 0.0)


# ------------------------------------------------------------------------------------------------
# The sections


def test_env_and_matmul_sections_write_json_and_tables(tmp_path, capsys) -> None:
    out = tmp_path / "bench.json"
    result = bench.run_benchmarks(("env", "matmul"), envs=("LakeWorld",), num_envs=(3,), num_steps=5, repeats=1,
                                  out=str(out))
    data = json.loads(out.read_text())
    assert [p.name for p in tmp_path.iterdir()] == ["bench.json"]  # no temporary file left behind
    meta = data["meta"]
    for field in ("platform", "device", "backend", "provenance"):
        assert field in meta
    prov = meta["provenance"]
    assert prov["versions"]["jax"] == jax.__version__ and "jaxlib" in prov["versions"]
    assert prov["commit"] is None or len(prov["commit"]) == 40
    (row,) = data["env"]
    assert row == result["env"][0]
    assert row["env"] == "LakeWorld" and row["num_envs"] == 3 and row["num_steps"] == 5 and row["env_steps"] == 15
    assert row["compile_s"] > 0 and row["steady_s"] > 0 and row["peak_rss_mib"] > 0
    assert row["steps_per_s"] == pytest.approx(15 / row["steady_s"])
    assert [r["shape"] for r in data["matmul"]] == ["2048x2048 @ 2048x2048", "50000x64 @ 64x32", "3125x64 @ 64x32"]
    for r in data["matmul"]:
        assert r["gflops"] == pytest.approx(2 * r["m"] * r["n"] * r["k"] * r["inner"] / r["steady_s"] / 1e9)
    assert data["peak_gflops"] == data["matmul"][0]["gflops"] > 0
    printed = capsys.readouterr().out
    assert "| env | envs | steps |" in printed and "| LakeWorld | 3 | 5 |" in printed
    assert "| shape | products / call |" in printed


def test_steps_are_capped_by_max_env_steps() -> None:
    assert [bench_env.steps_for(n, 1000, 2**24, 16) for n in (1, 4096, 65536)] == [1000, 1000, 256]
    assert bench_env.steps_for(2**30, 1000, 2**24, 16) == 16  # never below min_steps ...
    assert bench_env.steps_for(2**30, 8, 2**24, 16) == 8  # ... unless num_steps itself is smaller


@pytest.fixture(scope="module")
def tiny_train(tmp_path_factory):
    """``run_benchmarks(("train",))`` for MCPO, 2 seeds of 8 envs x 10 steps: (its result, the JSON it wrote)."""
    out = tmp_path_factory.mktemp("train") / "bench.json"
    result = bench.run_benchmarks(("train",), envs=("LakeWorld",), out=str(out), **TINY_TRAIN)
    return result, json.loads(out.read_text())


@pytest.mark.slow  # kept out of the fast suite's 5 minutes; run with -m slow
def test_train_section_writes_its_rows_and_fields(tiny_train) -> None:
    result, data = tiny_train
    assert data["train_peak"]["shape"] == "2048x2048 @ 2048x2048" and data["peak_gflops"] > 0
    (row,) = data["train"]
    assert (row["algo"], row["seeds"], row["devices"], row["batch"], row["iterations"]) == ("mcpo", 2, 1, 80, 2)
    assert row["value_fit"] == "3x16" and row["compile_s"] > 0 and row["iter_s"] > 0
    assert row["steps_per_s"] == pytest.approx(2 * 80 / row["iter_s"])
    assert 2 <= row["ls_candidates"] <= 10 and row["peak_rss_mib"] > 0 and "peak_device_mib" in row
    assert [p["phase"] for p in row["phases"]] == list(bench_train.PHASES)
    for name in bench_train.PHASES:
        assert row[f"{name}_s"] > 0
    assert row["update_flops"] == pytest.approx(sum(p["flops"] for p in row["phases"]))
    assert row["update_gflops"] == pytest.approx(row["update_flops"] / row["iter_s"] / 1e9)
    assert row["update_peak_share"] == pytest.approx(row["update_gflops"] / data["peak_gflops"])
    assert "| mcpo | LakeWorld | 2 | 1 | 3x16 |" in result["tables"]["train"]
    assert "| mcpo | 2 | fit_values |" in result["tables"]["train_phases"]


@pytest.mark.slow  # kept out of the fast suite's 5 minutes; run with -m slow
def test_phase_flops_are_positive_and_loop_corrected(tiny_train) -> None:
    _, data = tiny_train
    (row,) = data["train"]
    phases = {p["phase"]: p for p in row["phases"]}
    for p in phases.values():
        assert p["s"] > 0 and p["flops"] > 0 and p["transcendentals"] > 0 and p["uncorrected"] == 0
        assert p["gflops"] == pytest.approx(p["flops"] / p["s"] / 1e9)
        assert p["peak_share"] == pytest.approx(p["gflops"] / data["peak_gflops"])
    # Loops found where the update has them, at its trip counts (10 steps, 10 CG iterations, 3 x 16 fits).
    assert "scan x10" in phases["collect"]["loops"]
    assert "2 x scan x10" in phases["conjugate_gradient"]["loops"]
    assert {"scan x3", "scan x16"} <= set(phases["fit_values"]["loops"])
    assert phases["surrogate_gradients"]["loops"] == []
    for name in ("collect", "conjugate_gradient", "fit_values"):
        assert phases[name]["flops"] > 5 * phases[name]["xla_flops"]  # the correction matters here
    ls = phases["line_search"]
    assert ls["flops_min"] <= ls["flops"] <= ls["flops_all_candidates"] and 2 <= ls["candidates"] <= 10


@pytest.mark.slow  # kept out of the fast suite's 5 minutes; run with -m slow
def test_value_fit_flops_match_a_hand_count_of_its_adam_steps(tiny_train) -> None:
    """epochs x minibatches Adam steps of both value models, counted by hand from the matrix products alone:
    per sample and weight 2 flops forward, 2 for its gradient and 2 for the gradient of the layer's input
    (not needed for the first layer). Adam and the elementwise work add less than as much again. Without the
    trip-count correction the count is epochs x minibatches = 48 times smaller."""
    _, data = tiny_train
    (row,) = data["train"]
    config = Config(algo="mcpo", num_envs=8, num_steps=10)
    env, ep = envs_jax.make("LakeWorld")
    obs_dim = env.observation_space(ep).shape[0]
    h1, h2 = config.hidden
    first = 2 * obs_dim * h1  # the first layers of the value and the cost value model
    weights = first + 2 * h1 * h2 + h2 * (config.n_heads + 1) + h2 * 1
    mb = config.batch_size // config.value_minibatches
    seeds = 2
    by_hand = seeds * config.value_epochs * config.value_minibatches * mb * (6 * weights - 2 * first)
    fit = next(p for p in row["phases"] if p["phase"] == "fit_values")
    assert by_hand < fit["flops"] < 3 * by_hand
    assert fit["xla_flops"] < 0.1 * by_hand


@pytest.mark.slow  # kept out of the fast suite's 5 minutes; run with -m slow
def test_phases_add_up_to_the_fused_update(tiny_train) -> None:
    """An independent check of the decomposition and of the nested corrections: the corrected count of the
    whole ``update.update`` (one program, every loop corrected by the same walk) is about the phases' sum
    (with the line search's optional stages not taken in both)."""
    _, data = tiny_train
    (row,) = data["train"]
    env, ep = envs_jax.make("LakeWorld")
    config = Config(algo="mcpo", num_envs=8, num_steps=10)
    static = upd.make_static(config, env, ep)
    hp = config.hyperparams()
    state = jax.jit(devices.map_rows(lambda k: upd.init(static, k, hp, ep)))(seed_keys(2))
    fused = flops.corrected_cost(devices.map_rows(lambda s: upd.update(static, hp, ep, s)), state, conds="min")
    phases_min = sum(p["flops_min"] if p["phase"] == "line_search" else p["flops"] for p in row["phases"])
    assert fused["flops"] == pytest.approx(phases_min, rel=0.05)
    assert fused["xla_flops"] < 0.5 * fused["flops"]


def test_line_search_evaluations_counts_the_stages_each_seed_needs() -> None:
    # Two seeds, three iterations. Seed 0 takes j = 0, 1, 6; seed 1 takes j = 0, 0 and then nothing passes.
    # Stages for 10 candidates, first 2: [0, 2), [2, 4), [4, 8), [8, 10): j = 0, 1 need 2 candidates,
    # j = 6 needs 8, "none" needs all 10. Each seed runs its own line search.
    step_frac = np.array([[1.0, 0.8, 0.8**6], [1.0, 1.0, 0.0]])
    accepted = np.array([[1, 1, 1], [1, 1, 0]])
    assert bench_train.line_search_evaluations(step_frac, accepted, 10, first=2) == pytest.approx(
        ((2 + 2 + 8) / 3 + (2 + 2 + 10) / 3) / 2)
    assert bench_train.line_search_evaluations(step_frac[:, 2], accepted[:, 2], 10, first=2) == 9.0


def test_subprocess_rows_see_the_forced_host_devices() -> None:
    info = machine.subprocess_row(machine.machine_info, {}, 2)
    assert info["device"].endswith("x2") and info["backend"] == "cpu"


@pytest.mark.slow  # kept out of the fast suite's 5 minutes; run with -m slow
def test_sweep_runs_the_runner_on_two_host_devices() -> None:
    spec = dict(bench_sweep.SWEEP_BENCH, env="LakeWorld", repeats=1, seeds=1, unsafe_rewards=(0.0, -100.0), num_envs=8,
                num_steps=10, iterations=1, eval_episodes=2, fast_compile=True,
                config=dict(n_heads=4, value_epochs=1, value_minibatches=2, cg_iters=2, line_search_steps=2))
    spec.pop("host_devices")
    row = machine.subprocess_row(bench_sweep.sweep_throughput, {"spec": spec}, 2)
    assert row["devices"] == 2 and row["rows"] == 2 and row["env_steps"] == 2 * 80
    assert row["steps_per_s"] == pytest.approx(row["env_steps"] / row["run_s"])
    assert row["compile_s"] > 0
