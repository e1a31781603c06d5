"""A run's numbers depend only on its config and seed.

Seed 3 of CPO and of MCPO (LakeWorld, tiny sizes) trained alone is compared, every parameter and every
metric to the bit, with seed 3 of

* a 2-seed run (seeds 2-3) on one device,
* a 3-seed run (seeds 1-3) on 2 host devices (2 rows on each, the last a padding copy that is dropped),
* the matching point of a 2-point sweep over the unsafe reward on 2 host devices (one point on each),
* a 4-seed run in 2 processes (``jax.distributed`` on 127.0.0.1, one device each),

and a checkpoint written on 2 devices (after the first chunk) resumes on 1 device, and one written on 1 device
resumes on 2, each to the bits of the uninterrupted run. The comparisons can fail: the seeds differ from each
other, and before the rows were mapped one by one a vmapped batch rounded its gradient sums differently for
another batch size (up to 5e-4 in MCPO's parameters after 3 iterations).

The 2-device runs are one subprocess with 2 forced host devices (XLA reads the flag when it starts), the
2-process run two more; all share the session's compilation cache. The fast suite checks MCPO (its value fit is
where one program over a device mesh changed the bits) on 1 and 2 devices; ``-m slow`` checks CPO on them and in
2 processes (``test_distributed.py`` compares whole 2-process runs' files with one process's under ``-m slow``).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mcpo_jax.algo.update import METRICS
from mcpo_jax.runner import devices as devices_lib

TINY = dict(num_envs=8, num_steps=20, num_iterations=3, n_heads=4, cg_iters=2, line_search_steps=3,
            value_epochs=1, value_minibatches=2, hidden=[16])
ENV = "LakeWorld"
UNSAFE = -500.0
SWEEP = [0.0, UNSAFE]  # the seed runs' unsafe reward is the sweep's second point
# MCPO in the fast suite (its value fit is where a device mesh changed the bits), CPO too under -m slow.
ALGOS = ("cpo", "mcpo")
TIMEOUT_S = 600

CHILD = r"""
import json, sys
spec = json.loads(sys.argv[1])
if spec.get("coordinator"):
    from mcpo_jax.runner import distributed
    distributed.initialize(spec["coordinator"], 2, spec["process_id"])
import jax, numpy as np
from mcpo_jax import Config, run
from mcpo_jax.runner.stopping import Interrupted

def stop_after_first_chunk(chunk):
    if chunk.done == 1:
        raise KeyboardInterrupt

out = {}
for algo in spec["algos"]:
    config = Config(algo=algo, **dict(spec["tiny"], hidden=tuple(spec["tiny"]["hidden"])))
    for name, kw in spec["runs"].items():
        kw = dict(kw)
        if "out" in kw:
            kw["out"] = f"{kw['out']}-{algo}"
        partial = kw.pop("partial_devices", None)
        if partial is not None:  # a first run on other devices stops after its first chunk's checkpoint
            try:
                run(config, spec["env"], spec["overrides"], progress=False, chunk=1,
                    callback=stop_after_first_chunk, **dict(kw, devices=partial))
                raise AssertionError("not interrupted")
            except Interrupted as err:
                assert err.done == 1
        r = run(config, spec["env"], spec["overrides"], progress=False, chunk=1, **kw)
        out[f"{algo}/{name}/resumed_from"] = r["timing"]["resumed_from"]
        out[f"{algo}/{name}/num_devices"] = r["num_devices"]
        out[f"{algo}/{name}/rows"] = r["rows"]
        for i, leaf in enumerate(jax.tree_util.tree_leaves(r["params"])):
            out[f"{algo}/{name}/params/{i}"] = leaf
        for m, v in r["metrics"].items():
            out[f"{algo}/{name}/metrics/{m}"] = v
if jax.process_index() == 0:
    np.savez(spec["path"], **out)
"""


def _spec(tmp: Path, runs: dict, path: str, algos: tuple[str, ...], **extra) -> dict:
    return dict(tiny=TINY, env=ENV, overrides={"unsafe_reward": UNSAFE}, algos=algos, runs=runs,
                path=str(tmp / path), **extra)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _slow(request: pytest.FixtureRequest) -> bool:
    marks = request.config.getoption("markexpr", "") or ""
    return "slow" in marks and "not slow" not in marks


PARAMS = [pytest.param("cpo", marks=pytest.mark.slow), "mcpo"]


@pytest.fixture(scope="module")
def results(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory,
            bits_env: dict[str, str]) -> dict[str, np.ndarray]:
    tmp = tmp_path_factory.mktemp("bits")
    env2 = dict(bits_env, JAX_PLATFORMS="cpu", XLA_FLAGS=devices_lib.host_device_flags(bits_env["XLA_FLAGS"], 2))
    env1 = dict(bits_env, JAX_PLATFORMS="cpu", XLA_FLAGS=devices_lib.host_device_flags(bits_env["XLA_FLAGS"], 1))
    # Every device's program maps 1 row (alone, the sweep, the 2-device half of a resume) or 2 rows (the others),
    # so the child compiles two programs and loads the rest from the compilation cache.
    runs = {"alone": dict(seeds=1, seed0=3, devices=1),
            "two": dict(seeds=2, seed0=2, devices=1),
            "three_2dev": dict(seeds=3, seed0=1, devices=2),
            "sweep_2dev": dict(seeds=1, seed0=3, devices=2, grid={"unsafe_reward": SWEEP}),
            "resumed_on_1": dict(seeds=2, seed0=2, devices=1, out=str(tmp / "from2"), partial_devices=2),
            "resumed_on_2": dict(seeds=2, seed0=2, devices=2, out=str(tmp / "from1"), partial_devices=1)}
    port = _free_port()
    slow = _slow(request)
    algos = ALGOS if slow else ("mcpo",)
    procs = [subprocess.Popen([sys.executable, "-c", CHILD, json.dumps(_spec(tmp, runs, "one.npz", algos))], env=env2,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)]
    two = {"four_2proc": dict(seeds=4)}
    for i in range(2 if slow else 0):
        spec = _spec(tmp, two, "two.npz", algos, coordinator=f"127.0.0.1:{port}", process_id=i)
        procs.append(subprocess.Popen([sys.executable, "-c", CHILD, json.dumps(spec)], env=env1,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    try:
        logs = [p.communicate(timeout=TIMEOUT_S)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert [p.returncode for p in procs] == [0] * len(procs), "\n\n".join(log[-3000:] for log in logs)
    out = {}
    for name in ("one.npz", "two.npz") if slow else ("one.npz",):
        with np.load(tmp / name) as z:
            out.update({k: z[k] for k in z.files})
    return out


def _row(results: dict[str, np.ndarray], algo: str, name: str, index: tuple[int, ...]) -> dict[str, np.ndarray]:
    prefix = f"{algo}/{name}/"
    return {k[len(prefix):]: v[index] for k, v in results.items()
            if k.startswith(prefix) and ("/params/" in k or "/metrics/" in k)}


def _same_bits(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(
        a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k], equal_nan=True) for k in a)


@pytest.mark.parametrize("algo", PARAMS)
def test_seed_3_alone_has_the_bits_of_seed_3_beside_other_seeds_devices_sweeps_and_processes(results, algo, request):
    alone = _row(results, algo, "alone", (0,))
    # 13 parameter leaves (policy: 2 layers and the log-std; value and cost value: 2 layers), every metric
    assert sum(k.startswith("params/") for k in alone) == 13
    assert sorted(k[len("metrics/"):] for k in alone if k.startswith("metrics/")) == sorted(METRICS)
    assert alone["metrics/return"].shape == (TINY["num_iterations"],)
    assert int(results[f"{algo}/three_2dev/num_devices"]) == 2 and int(results[f"{algo}/three_2dev/rows"]) == 3
    assert results[f"{algo}/three_2dev/metrics/return"].shape[0] == 3  # the padding row is dropped
    beside = [("two", (1,)), ("three_2dev", (2,)), ("sweep_2dev", (1, 0))]
    for name, index in beside + ([("four_2proc", (3,))] if _slow(request) else []):
        assert _same_bits(alone, _row(results, algo, name, index)), name
    # the comparison can fail: another seed, or the other point of the sweep (CPO sees the unsafe reward;
    # MCPO's parameters do not depend on it, its return does)
    other_seed = _row(results, algo, "two", (0,))
    assert not any(np.array_equal(alone[k], other_seed[k]) for k in alone if k.startswith("params/"))
    assert not np.array_equal(alone["metrics/return"], _row(results, algo, "sweep_2dev", (0, 0))["metrics/return"])


@pytest.mark.parametrize("algo", PARAMS)
@pytest.mark.parametrize("name, written_on", [("resumed_on_1", 2), ("resumed_on_2", 1)])
def test_a_checkpoint_resumes_on_another_device_count_to_the_same_bits(results, algo, name, written_on):
    assert int(results[f"{algo}/{name}/resumed_from"]) == 1  # it continued the other layout's checkpoint
    assert int(results[f"{algo}/{name}/num_devices"]) == 3 - written_on
    for seed in range(2):
        assert _same_bits(_row(results, algo, name, (seed,)), _row(results, algo, "two", (seed,))), seed
