"""Multi-process runs (``--distributed``): two processes on 127.0.0.1, one CPU device each, against one process
with two host devices (a row's bits do not depend on the layout: tests/run/test_bits.py).

* killing one process of ``mcpo sweep`` (two unsafe rewards x 2 seeds, MCPO) after its first checkpoint makes
  the other exit non-zero within the heartbeat timeout, and starting both again resumes from that checkpoint
  and ends with files bit-identical to the uninterrupted one-process sweep, written by process 0 only;
* ``mcpo train --seeds 4`` (CPO) in two processes writes files bit-identical to the one-process run (``-m slow``);
* bad flags give one-line errors naming the flag before anything starts.
* ``mcpo bench --what distributed`` at tiny sizes gives its two rows with the same bits (``-m slow``).

The uninterrupted two-process sweep is ``-m slow`` too (the resumed one above already ends with the same files):
each two-process run costs a compilation, and the fast suite has a budget.
The subprocesses share the session's compilation cache (``sub_env``); on the CPU only process 0 of a
multi-process run can use it (JAX's cache keys hold a per-process topology fingerprint and only process 0
writes), so process 1 compiles every time: each two-process run costs one compilation.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mcpo_jax import cli
from mcpo_jax.runner import checkpoint, distributed

TINY = ["--num-envs", "8", "--num-steps", "20", "--chunk", "1", "--quiet",  # small programs compile sooner
        *(f"--set={kv}" for kv in ("line_search_steps=2", "cg_iters=2", "value_epochs=1", "value_minibatches=2",
                                   "n_heads=4", "hidden=[16]"))]
SWEEP = ["sweep", "--env", "LakeWorld", "--algo", "mcpo", "--unsafe-rewards", "0,-500", "--seeds", "2",
         "--iterations", "6", "--eval-episodes", "8", *TINY]
TRAIN = ["train", "--env", "LakeWorld", "--algo", "cpo", "--seeds", "4", "--iterations", "3", *TINY]
HEARTBEAT_S = 10  # --heartbeat-timeout of the kill test
SLACK_S = 20  # on top of it, for a loaded 2-core machine
RUN_TIMEOUT_S = 300  # no subprocess may hang a test for longer


def _mcpo(*args: str) -> list[str]:
    return [sys.executable, "-m", "mcpo_jax.cli", *args]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _one_process(args: list[str], out: Path, env: dict[str, str]) -> None:
    proc = subprocess.run(_mcpo(*args, "--host-devices", "2", "--out", str(out)), env=env, capture_output=True,
                          text=True, timeout=RUN_TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr[-3000:]


def _start_two(args: list[str], out: Path, env: dict[str, str], logs: Path,
               *extra: str) -> tuple[list[subprocess.Popen], list[Path]]:
    port = _free_port()
    procs, paths = [], []
    for i in range(2):
        path = logs / f"process{i}.log"
        with open(path, "w") as log:
            procs.append(subprocess.Popen(
                _mcpo(*args, "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i),
                      *extra, "--out", str(out)), env=env, stdout=log, stderr=subprocess.STDOUT, text=True))
        paths.append(path)
    return procs, paths


def _two_processes(args: list[str], out: Path, env: dict[str, str], logs: Path) -> list[str]:
    """Run ``args`` as two processes to the end; returns their logs."""
    procs, paths = _start_two(args, out, env, logs)
    try:
        codes = [p.wait(timeout=RUN_TIMEOUT_S) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    texts = [p.read_text() for p in paths]
    assert codes == [0, 0], "\n\n".join(t[-3000:] for t in texts)
    for i, text in enumerate(texts):
        assert f"mcpo: process {i} of 2 (1 of 2 devices here)" in text
    return texts


def _comparable(path: Path) -> object:
    """A file's content for comparison: arrays (name, dtype, bits) of an .npz, a .json without its
    ``timing`` (wall-clock seconds), the bytes of anything else."""
    if path.suffix == ".npz":
        with np.load(path) as z:
            return {name: (z[name].dtype.str, z[name].shape, z[name].tobytes()) for name in z.files}
    if path.suffix == ".json":
        data = json.loads(path.read_text())
        return {k: v for k, v in data.items() if k != "timing"} if isinstance(data, dict) else data
    return path.read_bytes()


def _assert_same_files(a: Path, b: Path, expected: set[str]) -> None:
    files = {str(p.relative_to(a)) for p in a.rglob("*") if p.is_file() and not p.name.startswith(".")}
    assert expected <= files, sorted(files)
    assert files == {str(p.relative_to(b)) for p in b.rglob("*") if p.is_file() and not p.name.startswith(".")}
    for name in sorted(files):
        assert _comparable(a / name) == _comparable(b / name), name


SWEEP_FILES = {"sweep.json", "sweep.csv", "mcpo/metrics.json", "mcpo/metrics.csv", "mcpo/params.npz",
               "mcpo/eval.json", "mcpo/config.json", "mcpo/checkpoint.npz"}


@pytest.fixture(scope="module")
def sweep_reference(sub_env: dict[str, str], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The sweep in one process with two host devices."""
    out = tmp_path_factory.mktemp("sweep-one-process")
    _one_process(SWEEP, out, sub_env)
    return out


def _params_differ_across_rows(path: Path) -> bool:
    with np.load(path) as z:
        kernels = [z[n] for n in z.files if n.endswith("kernel")]
    rows = [k.reshape(-1, *k.shape[-2:]) for k in kernels]
    return all(not np.array_equal(r[0], r[i]) for r in rows for i in range(1, r.shape[0]))


@pytest.mark.slow
def test_sweep_in_two_processes_writes_what_one_process_writes(
        sweep_reference: Path, sub_env: dict[str, str], tmp_path: Path) -> None:
    """``mcpo sweep --distributed``: two processes x 1 device give the files of 1 process x 2 devices, bit for
    bit (metrics, parameters, evaluation, checkpoint, tables); only process 0 writes them."""
    out = tmp_path / "sweep"
    logs = _two_processes(SWEEP, out, sub_env, tmp_path)
    assert "wrote " in logs[0] and "wrote " not in logs[1]
    _assert_same_files(sweep_reference, out, SWEEP_FILES)
    spec = json.loads((out / "mcpo" / "config.json").read_text())
    assert "devices" not in spec and spec["grid"] == {"unsafe_reward": [0.0, -500.0]}
    # the comparison can fail: the 4 rows (2 rewards x 2 seeds) are not copies of each other ... except that
    # MCPO's parameters do not depend on the unsafe reward, so compare the seeds of one reward
    with np.load(out / "mcpo" / "params.npz") as z:
        kernel = next(z[n] for n in z.files if n.endswith("kernel"))
    assert kernel.shape[:2] == (2, 2)
    assert np.array_equal(kernel[0], kernel[1])  # invariance to the unsafe reward, across processes
    assert not np.array_equal(kernel[0, 0], kernel[0, 1])  # seeds differ


@pytest.mark.slow
def test_train_in_two_processes_writes_what_one_process_writes(
        sub_env: dict[str, str], tmp_path: Path) -> None:
    """``mcpo train --seeds 4 --distributed``: rows 0-1 on process 0 and 2-3 on process 1 give the files of one
    process with two host devices, bit for bit."""
    one, two = tmp_path / "one", tmp_path / "two"
    _one_process(TRAIN, one, sub_env)
    logs = _two_processes(TRAIN, two, sub_env, tmp_path)
    assert "-> " in logs[0]
    _assert_same_files(one, two, {"metrics.json", "metrics.csv", "params.npz", "config.json", "checkpoint.npz"})
    assert _params_differ_across_rows(two / "params.npz")
    assert checkpoint.read_meta(two / "checkpoint.npz")["done"] == 3


@pytest.mark.slow  # kept out of the fast suite's 5 minutes; run with -m slow
def test_killed_process_stops_the_other_and_a_rerun_resumes_to_the_same_bits(
        sweep_reference: Path, sub_env: dict[str, str], tmp_path: Path) -> None:
    """Process 1 is killed (SIGKILL) after the first checkpoint: process 0 exits non-zero, with a message,
    within the heartbeat timeout. Both started again with the same command resume from the checkpoint on
    disk (every process reads it) and end with the files of the uninterrupted one-process run."""
    timeout = ["--heartbeat-timeout", str(HEARTBEAT_S)]
    killed = None
    for attempt in range(3):  # the kill must land between the first checkpoint and the end of the run
        out = tmp_path / f"run{attempt}"
        logs = tmp_path / f"logs{attempt}"
        logs.mkdir()
        ckpt = out / "mcpo" / "checkpoint.npz"
        procs, paths = _start_two(SWEEP, out, sub_env, logs, *timeout)
        try:
            deadline = time.monotonic() + RUN_TIMEOUT_S
            while not ckpt.exists() and procs[0].poll() is None and time.monotonic() < deadline:
                time.sleep(0.002)
            procs[1].kill()
            t_kill = time.monotonic()
            try:
                code = procs[0].wait(timeout=HEARTBEAT_S + SLACK_S)
            except subprocess.TimeoutExpired:
                pytest.fail(f"process 0 still runs {HEARTBEAT_S + SLACK_S} s after process 1 was killed:\n"
                            + paths[0].read_text()[-3000:])
            stopped_after = time.monotonic() - t_kill
            procs[1].wait()
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
        if procs[1].returncode < 0 and ckpt.exists() and not (out / "mcpo" / "metrics.json").exists():
            killed = (out, code, stopped_after, paths[0].read_text())
            break
    assert killed is not None, "could not kill process 1 between the first checkpoint and the end of the run"
    out, code, stopped_after, log = killed
    assert code != 0, log[-3000:]
    assert stopped_after < HEARTBEAT_S + SLACK_S
    # either mcpo's own line (a collective saw the connection close) or JAX's (the heartbeats stopped)
    assert ("mcpo: error: process 0 of 2 stopped" in log and "rerun every process" in log
            or "another task died" in log), log[-3000:]
    done = checkpoint.read_meta(out / "mcpo" / "checkpoint.npz")["done"]
    assert 1 <= done <= 6

    logs = tmp_path / "rerun"
    logs.mkdir()
    texts = _two_processes(SWEEP, out, sub_env, logs)
    assert "wrote " in texts[0] and "wrote " not in texts[1]
    timing = json.loads((out / "sweep.json").read_text())["timing"]["mcpo"]
    assert timing["resumed_from"] == done  # it continued from the checkpoint, it did not start over
    _assert_same_files(sweep_reference, out, SWEEP_FILES)
    with np.load(out / "mcpo" / "params.npz") as z:
        kernel = next(z[n] for n in z.files if n.endswith("kernel"))
    assert not np.array_equal(kernel[0, 0], kernel[0, 1])  # the seeds differ: the comparison can fail


@pytest.mark.parametrize("flags, message", [
    (["--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "2"],
     "--process-id must be an integer in [0, 1] (--num-processes 2), got 2"),
    (["--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "-1"], "--process-id must be"),
    (["--coordinator", "127.0.0.1", "--num-processes", "2", "--process-id", "0"], "--coordinator must be HOST:PORT"),
    (["--coordinator", "127.0.0.1:0", "--num-processes", "2", "--process-id", "0"], "1..65535"),
    (["--coordinator", "127.0.0.1:port", "--num-processes", "2", "--process-id", "0"], "--coordinator must be"),
    (["--coordinator", "bad host:80", "--num-processes", "2", "--process-id", "0"], "--coordinator must be"),
    (["--coordinator", "[::1:80", "--num-processes", "2", "--process-id", "0"], "--coordinator must be"),
    (["--coordinator", "127.0.0.1:1234", "--num-processes", "0", "--process-id", "0"],
     "--num-processes must be an integer >= 1"),
    (["--coordinator", "127.0.0.1:1234"], "--num-processes, --process-id missing"),
    (["--distributed", "--process-id", "1"], "--coordinator, --num-processes missing"),
    (["--distributed", "--heartbeat-timeout", "0"], "--heartbeat-timeout must be an integer number of seconds >= 1"),
])
@pytest.mark.parametrize("command", ["train", "sweep --unsafe-rewards 0,-10", "reproduce --quick"])
def test_bad_distributed_flags_are_one_line_errors_before_anything_starts(
        command: str, flags: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([*command.split(), *flags, "--jax-cache", "none", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mcpo: error: ") and err.count("\n") == 1 and message in err, err
    assert not distributed.is_initialized()
    assert not any(tmp_path.iterdir())


def test_coordinator_parsing() -> None:
    assert distributed.parse_coordinator("127.0.0.1:1234") == ("127.0.0.1", 1234)
    assert distributed.parse_coordinator("node-07.cluster:65535") == ("node-07.cluster", 65535)
    assert distributed.parse_coordinator("[::1]:80") == ("[::1]", 80)
    for bad in ("", "1234", "host:", ":80", "host:65536", "::1:80", "[zz]:80", "a b:1"):
        with pytest.raises(ValueError, match="--coordinator must be HOST:PORT"):
            distributed.parse_coordinator(bad)


def test_bare_distributed_outside_a_cluster_says_what_to_give(sub_env: dict[str, str], tmp_path: Path) -> None:
    env = {k: v for k, v in sub_env.items()
           if not k.startswith(("SLURM_", "OMPI_", "PMI_", "KUBERNETES_", "JAX_COORDINATOR"))}
    proc = subprocess.run(_mcpo("train", "--distributed", "--out", str(tmp_path / "run")), env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1] == (
        "mcpo: error: --distributed found no cluster to join (SLURM, Open MPI, Kubernetes or a TPU pod); outside "
        "one, give --coordinator HOST:PORT --num-processes N --process-id I")
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_the_distributed_benchmark_compares_one_and_two_processes(tmp_path: Path) -> None:
    """``mcpo bench --what distributed`` at tiny sizes: rows 1 x 2, 2 x 1, 2 x 1, 1 x 2, all with the same bits."""
    from mcpo_jax import bench

    out = tmp_path / "bench.json"
    result = bench.run_benchmarks(["distributed"], envs=["LakeWorld"], algos=["cpo"], seeds=[4], train_envs=8,
                                  train_steps=20, repeats=1, out=str(out))
    data = json.loads(out.read_text())
    rows = data["distributed"]
    assert [(r["setup"], r["processes"], r["devices"]) for r in rows] == [
        ("1 x 2", 1, 2), ("2 x 1", 2, 2), ("2 x 1", 2, 2), ("1 x 2", 1, 2)]
    assert all(r["same_bits"] for r in rows)
    assert len({h for r in rows for h in r["processes_sha256"]}) == 1
    assert rows[0]["vs_one_process"] + rows[3]["vs_one_process"] == pytest.approx(2.0)
    assert all(r["iterations"] == 3 and len(r["chunk_s"]) == 3 and r["steps_per_s"] > 0 for r in rows)
    assert [len(r["processes_iter_s"]) for r in rows] == [1, 2, 2, 1]
    assert [(s["setup"], s["rows"]) for s in data["distributed_summary"]] == [("1 x 2", 2), ("2 x 1", 2)]
    assert rows[0]["matmul_before_gflops"] > 0 and "distributed_summary" in result["tables"]


AGREE = """
import sys
from mcpo_jax.runner import distributed
port, pid, value, nap = sys.argv[1], int(sys.argv[2]), sys.argv[3], float(sys.argv[4])
distributed.initialize(f"127.0.0.1:{port}", 2, pid, timeout=3)
import time
time.sleep(nap)  # in Python, away from any collective: only the heartbeats can tell that the other died
try:
    distributed.agree(value, "the test value")
except ValueError as err:
    print("DISAGREE", err, flush=True)
    distributed.exit_now(2)
print("AGREE", flush=True)
distributed.finish()
"""


def _two_scripts(values: tuple[str, str], naps: tuple[float, float], env: dict[str, str]) -> list[subprocess.Popen]:
    port = _free_port()
    return [subprocess.Popen([sys.executable, "-c", AGREE, str(port), str(i), values[i], str(naps[i])], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]


def test_processes_agree_or_name_each_value(sub_env: dict[str, str]) -> None:
    """``agree``: equal values pass (and ``finish`` ends both cleanly); unequal ones fail in every process
    with each process's value."""
    for values, expected in ((("iteration 4", "iteration 4"), "AGREE"), (("iteration 4", "iteration 0"), "DISAGREE")):
        procs = _two_scripts(values, (0.0, 0.0), sub_env)
        outs = [p.communicate(timeout=120)[0] for p in procs]
        assert [p.returncode for p in procs] == ([0, 0] if expected == "AGREE" else [2, 2]), outs
        for out in outs:
            assert expected in out, out
            if expected == "DISAGREE":
                assert ("the processes of this run disagree on the test value: process 0: iteration 4, "
                        "process 1: iteration 0") in out


@pytest.mark.slow  # two Python starts and a timeout; the fast suite checks that the processes agree or say why
def test_a_dead_process_is_found_by_the_heartbeats_within_the_timeout(sub_env: dict[str, str]) -> None:
    """Process 1 is killed while process 0 is busy outside any collective: the missed heartbeats end
    process 0 (JAX's runtime aborts it) within the 3 s heartbeat timeout, plus slack."""
    procs = _two_scripts(("x", "x"), (60.0, 60.0), sub_env)
    try:
        deadline = time.monotonic() + 120
        while procs[0].stdout is not None and time.monotonic() < deadline:
            line = procs[0].stdout.readline()
            if "mcpo: process 0 of 2 (" in line or not line:
                break
        time.sleep(1.0)  # both are asleep now
        procs[1].kill()
        t_kill = time.monotonic()
        code = procs[0].wait(timeout=3 + SLACK_S)
        stopped_after = time.monotonic() - t_kill
        out = procs[0].communicate()[0]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
    assert code != 0 and "AGREE" not in out
    assert "another task died" in out, out[-3000:]
    assert stopped_after < 3 + SLACK_S
