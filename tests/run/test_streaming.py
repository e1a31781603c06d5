"""What a user sees while a run goes: Ctrl-C, metrics.csv after every chunk, the progress display, one writer
per run folder, and the TensorBoard / W&B logs.

* SIGINT after the second chunk (exit code 130), and SIGTERM, which lets the chunk under way finish and save
  (exit code 143): no traceback, one line after the progress display naming the saved checkpoint,
  ``metrics.csv`` with exactly the finished iterations, ``load_run`` of the unfinished folder, and a rerun that
  resumes to the same bits as an uninterrupted run. A run started with SIGINT ignored installs no handler for it.
* Two runs started at once on one folder: one is refused naming the other's pid, the other ends bit-identical
  to a lone run.
* ``--log tensorboard`` event files and a ``--log wandb`` offline run, read back with readers written here
  (the TFRecord framing and W&B's block log), hold the per-iteration seed means of ``metrics.json``.

Every run is an ``mcpo train`` subprocess at tiny sizes (8 envs x 20 steps, 2 seeds, one iteration per chunk)
with the session's compilation cache, so only the first compiles; the uninterrupted reference runs the same
command in the test's process.
"""

from __future__ import annotations

import csv
import json
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mcpo_jax.algo.update import METRICS
from mcpo_jax.runner import checkpoint

ITERATIONS = 30  # long enough that a signal sent after the second chunk lands before the end
SEEDS = 2
TINY = ["train", "--num-envs", "8", "--num-steps", "20", "--seeds", str(SEEDS), "--set", "n_heads=4",
        "--chunk", "1"]


def _command(out: Path, iterations: int = ITERATIONS, *extra: str) -> list[str]:
    return [sys.executable, "-m", "mcpo_jax.cli", *TINY, "--iterations", str(iterations), *extra, "--out", str(out)]


def _run(env: dict[str, str], out: Path, iterations: int = ITERATIONS, *extra: str) -> subprocess.CompletedProcess:
    proc = subprocess.run(_command(out, iterations, *extra), env=env, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def reference(persistent_cache: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted lone run, by the command in this process with the session's compilation cache (it
    fills the cache for the subprocesses, which compile the same programs with the same flags)."""
    from mcpo_jax import cli

    out = tmp_path_factory.mktemp("reference") / "run"
    assert cli.main([*TINY, "--iterations", str(ITERATIONS), "--quiet", "--out", str(out)]) == 0
    return out


def _csv_iterations(out: Path) -> list[int]:
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert all(set(r) == {"seed", "iteration", *METRICS} for r in rows)
    its = sorted({int(r["iteration"]) for r in rows})
    assert len(rows) == SEEDS * len(its)
    return its


def _assert_same_outputs(a: Path, b: Path) -> None:
    ma, mb = (json.loads((p / "metrics.json").read_text()) for p in (a, b))
    assert set(ma) == set(METRICS) == set(mb)
    for name in METRICS:
        x, y = np.asarray(ma[name], np.float64), np.asarray(mb[name], np.float64)
        assert x.shape == (SEEDS, ITERATIONS) and np.array_equal(x, y, equal_nan=True), name
    with np.load(a / "params.npz") as za, np.load(b / "params.npz") as zb:
        assert sorted(za.files) == sorted(zb.files) and "policy/params/log_std" in za.files
        for name in za.files:
            assert za[name].dtype == zb[name].dtype and np.array_equal(za[name], zb[name]), name
    assert (a / "metrics.csv").read_text() == (b / "metrics.csv").read_text()


def _signal_after_the_second_chunk(sub_env: dict[str, str], tmp_path: Path, signum: int,
                                   code: int) -> tuple[Path, str, str]:
    """Start a run, send ``signum`` once its metrics.csv holds two chunks; returns its folder and output once it
    ended with ``code`` (three tries: the signal must land between the second chunk and the end of the run)."""
    for attempt in range(3):
        out = tmp_path / f"run{attempt}"
        # bytes, not text: text mode would turn the progress display's \r into newlines
        # the default disposition of signum in the child, whatever the suite inherited: a suite started in the
        # background of a non-interactive shell ignores SIGINT, and a run keeps an ignored SIGINT ignored
        proc = subprocess.Popen(_command(out), env=sub_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                preexec_fn=lambda: signal.signal(signum, signal.SIG_DFL))
        deadline = time.time() + 300
        while proc.poll() is None and time.time() < deadline:
            try:
                if len((out / "metrics.csv").read_text().splitlines()) >= 1 + 2 * SEEDS:
                    break
            except FileNotFoundError:
                pass
            time.sleep(0.001)
        proc.send_signal(signum)
        stdout, stderr = (b.decode() for b in proc.communicate(timeout=120))
        if proc.returncode == code:
            break
    assert proc.returncode == code, (proc.returncode, stderr[-3000:])
    assert "Traceback" not in stderr and "RuntimeWarning" not in stderr, stderr[-3000:]
    assert stdout == ""
    return out, stdout, stderr


def _assert_stopped_and_resumed(reference: Path, sub_env: dict[str, str], out: Path, stderr: str,
                                first_words: str, resume: bool = True) -> None:
    """One line after the progress display names where the run stopped and the checkpoint it saved; the
    checkpoint and metrics.csv hold exactly the finished iterations; the rerun (``resume``) resumes to the same
    bits."""
    lines = stderr.rstrip("\n").split("\n")  # the progress display (one line, redrawn with \r) and the message
    assert len(lines) == 2, stderr[-3000:]
    bar, message = lines
    found = re.fullmatch(rf"{first_words} at (\d+)/{ITERATIONS} iterations; checkpoint of iteration (\d+) saved "
                         rf"in {re.escape(str(out / 'checkpoint.npz'))}; run the same command to resume", message)
    assert found and found.group(1) == found.group(2), message
    done = int(found.group(1))
    assert 2 <= done < ITERATIONS
    frames = [f for f in bar.split("\r") if f]
    assert all(f.startswith("mcpo LakeWorld [") for f in frames), frames[:3]
    assert re.search(r"ETA \d\d:\d\d, [\d,]+ env steps/s, (return -?\d+\.\d\d, unsafe_prob \d\.\d{3}|no episode "
                     r"ended)", frames[-1]), frames[-1]
    assert re.search(rf"\] {done}/{ITERATIONS} ", frames[-1]) and "env steps/s" in frames[-1], frames[-1]
    # metrics.csv and the checkpoint hold exactly the finished iterations, equal to the reference's
    assert _csv_iterations(out) == list(range(done))
    assert checkpoint.read_meta(out / "checkpoint.npz")["done"] == done
    header, *ref_rows = (reference / "metrics.csv").read_text().splitlines()  # seed-major rows
    assert (out / "metrics.csv").read_text().splitlines() == [header] + [
        r for r in ref_rows if int(r.split(",")[1]) < done]
    # an unfinished run loads from its checkpoint
    from mcpo_jax import load_run

    partial = load_run(out)
    assert partial.done == done and not partial.complete and partial.metrics["return"].shape == (SEEDS, done)
    ref_metrics = json.loads((reference / "metrics.json").read_text())
    for name in METRICS:
        assert np.array_equal(partial.metrics[name], np.asarray(ref_metrics[name], np.float32)[:, :done],
                              equal_nan=True), name
    if not resume:
        return
    resumed = _run(sub_env, out)
    assert re.search(rf"\] {done}/{ITERATIONS}", resumed.stderr), resumed.stderr[-2000:]  # it continued
    assert f"resumed at {done}" in resumed.stdout
    _assert_same_outputs(reference, out)


# -m slow: three Python starts (36 s of the fast suite's time); the fast suite stops at a chunk's end by a
# KeyboardInterrupt in the process and resumes to the same bits, on one and on two devices (tests/run/test_bits.py)
@pytest.mark.slow
def test_ctrl_c_after_the_second_chunk_is_one_line_and_the_rerun_resumes_to_the_same_bits(
        reference: Path, sub_env: dict[str, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, _, stderr = _signal_after_the_second_chunk(sub_env, tmp_path, signal.SIGINT, 130)
    _assert_stopped_and_resumed(reference, sub_env, out, stderr, "interrupted")
    # A finished run says so and prints its summary (in this process: it compiles nothing).
    from mcpo_jax import cli

    capsys.readouterr()
    assert cli.main([*TINY, "--iterations", str(ITERATIONS), "--out", str(out), "--jax-cache", "none"]) == 0
    again = capsys.readouterr().out.splitlines()
    assert again[0] == f"{out} is complete ({ITERATIONS} iterations, {SEEDS} seeds); nothing to train"
    assert again[1].startswith("final return ")


@pytest.mark.slow  # the fast suite installs SIGTERM's handler (below)
def test_sigterm_stops_at_the_end_of_the_chunk_with_its_checkpoint_and_exit_code_143(
        reference: Path, sub_env: dict[str, str], tmp_path: Path) -> None:
    """What a scheduler's preemption gets: the chunk under way finishes and is saved, then one line and 143 (the
    rerun from that checkpoint is the Ctrl-C test's: the same checkpoint code)."""
    out, _, stderr = _signal_after_the_second_chunk(sub_env, tmp_path, signal.SIGTERM, 143)
    _assert_stopped_and_resumed(reference, sub_env, out, stderr, "stopped by SIGTERM", resume=False)


def test_a_run_started_with_sigint_ignored_never_installs_a_sigint_handler(persistent_cache, tmp_path, monkeypatch):
    """The POSIX convention for background jobs (``cmd &`` in a script): SIGINT inherited as ignored stays
    ignored for the whole run, checkpoint writes included; SIGTERM's handler is installed for the run and the
    previous one is back afterwards."""
    from mcpo_jax import Config, run

    installed = []
    real_signal = signal.signal

    def recording(signum, handler):
        installed.append(signum)
        return real_signal(signum, handler)

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    real_signal(signal.SIGINT, signal.SIG_IGN)
    monkeypatch.setattr(signal, "signal", recording)
    try:  # the command line's TINY run (its programs are in the session's cache), two iterations
        config = Config(num_envs=8, num_steps=20, num_iterations=2, n_heads=4, delta=0.2)
        run(config, "LakeWorld", seeds=SEEDS, out=tmp_path / "run", chunk=1, progress=False)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGTERM) is before[signal.SIGTERM]
    finally:
        for s, h in before.items():
            real_signal(s, h)
    assert signal.SIGINT not in installed
    assert installed.count(signal.SIGTERM) == 2  # installed for the run, the previous handler restored
    assert checkpoint.read_meta(tmp_path / "run" / "checkpoint.npz")["done"] == 2  # two checkpoint writes


@pytest.mark.slow  # the fast suite refuses a folder held by a live process in the test at the end of this file
def test_two_runs_on_one_folder_one_is_refused_naming_the_other(reference: Path, sub_env: dict[str, str],
                                                               tmp_path: Path) -> None:
    out = tmp_path / "shared"
    procs = [subprocess.Popen(_command(out, ITERATIONS, "--quiet"), env=sub_env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=400) for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], [(p.returncode, r[1][-2000:]) for p, r in zip(procs, results, strict=True)]
    winner, loser = (0, 1) if procs[0].returncode == 0 else (1, 0)
    err = results[loser][1]
    assert err.startswith(f"mcpo: error: run folder {out} is being written by another process "
                          f"(pid {procs[winner].pid} on host "), err
    assert f"cli.py {' '.join(_command(out, ITERATIONS, '--quiet')[3:])})" in err, err  # its command line
    assert err.strip().count("\n") == 0, err
    _assert_same_outputs(reference, out)


def _tfrecords(path: Path) -> list[bytes]:
    """The records of a TFRecord file: length (u64), its masked CRC (u32), data, the data's masked CRC."""
    data, out, pos = path.read_bytes(), [], 0
    while pos < len(data):
        (n,) = struct.unpack("<Q", data[pos:pos + 8])
        out.append(data[pos + 12:pos + 12 + n])
        pos += 12 + n + 4
    return out


def _wandb_records(path: Path) -> list[bytes]:
    """The records of a W&B run file: a 7-byte header, then LevelDB-style 32 KiB blocks of chunks (CRC u32,
    length u16, type u8: 1 full, 2 first, 3 middle, 4 last)."""
    data, out, pos, part = path.read_bytes(), [], 7, b""
    assert data[:4] == b":W&B"
    while pos + 7 <= len(data):
        left = 32768 - pos % 32768
        if left < 7:
            pos += left
            continue
        _, n, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if kind == 0 and n == 0:
            pos += left
            continue
        payload = data[pos + 7:pos + 7 + n]
        pos += 7 + n
        if kind == 1:
            out.append(payload)
        elif kind == 2:
            part = payload
        elif kind == 3:
            part += payload
        elif kind == 4:
            out.append(part + payload)
    return out


def _seed_means(out: Path) -> dict[str, dict[int, float]]:
    """The reference: per metric and iteration, the mean over the seeds with a value (NaN seeds skipped)."""
    metrics = json.loads((out / "metrics.json").read_text())
    means: dict[str, dict[int, float]] = {}
    for name, values in metrics.items():
        arr = np.asarray(values, np.float64)
        means[name] = {i: float(np.mean(col[np.isfinite(col)])) for i, col in enumerate(arr.T)
                       if np.isfinite(col).any()}
    return means


@pytest.mark.slow  # the extras end to end; the fast suite checks the scalars they are given (the last test here)
def test_tensorboard_and_wandb_logs_hold_the_seed_means(sub_env: dict[str, str], tmp_path: Path) -> None:
    pytest.importorskip("tensorboardX", reason="the tensorboard extra: pip install 'mcpo-jax[tensorboard]'")
    pytest.importorskip("wandb", reason="the wandb extra: pip install 'mcpo-jax[wandb]'")
    from tensorboardX.proto import event_pb2
    from wandb.proto import wandb_internal_pb2

    out = tmp_path / "logged"
    env = dict(sub_env, WANDB_MODE="offline", WANDB_SILENT="true", WANDB_DIR=str(tmp_path))
    _run(env, out, 40, "--quiet", "--log", "tensorboard,wandb")
    expected = _seed_means(out)
    assert sum(len(v) for v in expected.values()) > 40  # ended episodes in many iterations

    events = sorted((out / "tensorboard").glob("events.out.tfevents.*"))
    assert len(events) == 1
    logged: dict[str, dict[int, float]] = {}
    for record in _tfrecords(events[0]):
        ev = event_pb2.Event()
        ev.ParseFromString(record)
        for v in ev.summary.value:
            logged.setdefault(v.tag, {})[ev.step] = v.simple_value
    assert set(logged) == set(expected) | {"perf/env_steps_per_s"}
    assert sorted(logged["perf/env_steps_per_s"]) == list(range(40))
    for name, per_it in expected.items():
        assert sorted(logged[name]) == sorted(per_it), name
        for i, v in per_it.items():
            assert logged[name][i] == pytest.approx(v, rel=1e-6, abs=1e-6), (name, i)

    runs = list((out / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(runs) == 1
    history: dict[str, dict[int, float]] = {}
    config_keys = set()
    for record in _wandb_records(runs[0]):
        rec = wandb_internal_pb2.Record()
        rec.ParseFromString(record)
        kind = rec.WhichOneof("record_type")
        if kind == "history":
            items = {i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in rec.history.item}
            for k, v in items.items():
                if not k.startswith("_"):
                    history.setdefault(k, {})[int(items["_step"])] = v
        elif kind == "run":
            config_keys |= {u.key for u in rec.run.config.update}
    assert {"config", "env", "seeds"} <= config_keys
    assert set(history) == set(expected) | {"perf/env_steps_per_s"}
    for name, per_it in expected.items():
        assert sorted(history[name]) == sorted(per_it), name
        for i, v in per_it.items():
            assert history[name][i] == pytest.approx(v, rel=1e-6, abs=1e-6), (name, i)


def test_an_unknown_or_missing_logger_is_refused_before_anything_compiles(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    from mcpo_jax import cli

    rc = cli.main([*TINY, "--iterations", "2", "--log", "tensorbord", "--quiet", "--jax-cache", "none",
                   "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 2 and "--log must be among tensorboard, wandb; got 'tensorbord'" in err, err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("command", [
    ["train", "--iterations", "2"],
    ["sweep", "--quick", "--unsafe-rewards", "0,-500", "--algo", "mcpo"],
    ["reproduce", "--quick", "--only", "fig3"],
])
def test_a_folder_held_by_a_live_process_is_refused_naming_it(command: list[str], sub_env: dict[str, str],
                                                              tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                              ) -> None:
    """Another process holds the folder's lock (as a running train, sweep or reproduce does): every writing
    command is refused with one line naming that process, before anything compiles; once the holder is
    gone (killed), the lock is free."""
    from mcpo_jax import cli
    from mcpo_jax.runner import lock as runlock

    out = tmp_path / "held"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys\nfrom mcpo_jax.runner import lock\nwith lock.hold(sys.argv[1]):\n"
         "    print('held', flush=True)\n    sys.stdin.read()\n", str(out)],
        env=sub_env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        rc = cli.main([*command, "--out", str(out), "--quiet", "--jax-cache", "none"])
        err = capsys.readouterr().err
        assert rc == 2 and err.strip().count("\n") == 0, err
        assert f"{out} is being written by another process (pid {holder.pid} on host " in err, err
        assert not (out / "checkpoint.npz").exists() and not (out / "summary.md").exists()
    finally:
        holder.kill()
        holder.wait(timeout=60)
    with runlock.hold(out):  # a killed holder leaves no stuck lock
        pass


def test_scalars_are_the_seed_means_per_grid_point_skipping_nan() -> None:
    """The logged values of a chunk, against sums written out by hand: one tag per metric (per grid point with
    a grid), NaN seeds skipped, a metric with no seed left not logged."""
    from mcpo_jax.runner.loggers import scalars
    from mcpo_jax.runner.progress import Chunk

    nan = float("nan")
    ret = np.asarray([[[1.0, nan], [3.0, nan]], [[5.0, 6.0], [nan, 8.0]]])  # [2 points, 2 seeds, 2 iterations]
    chunk = Chunk(start=4, done=6, total=10, metrics={"return": ret}, axes=["delta"], grid={"delta": [0.1, 0.25]},
                  seeds=2, seed0=0, spec={}, env_steps=100, run_s=0.5, wall_s=1.0)
    assert list(scalars(chunk)) == [(4, {"return/delta=0.1": 2.0, "return/delta=0.25": 5.0}),
                                    (5, {"return/delta=0.25": 7.0})]
    assert chunk.env_steps_per_s == 200.0
    flat = chunk._replace(metrics={"return": ret[1]}, axes=[], grid={})
    assert list(scalars(flat)) == [(4, {"return": 5.0}), (5, {"return": 7.0})]
