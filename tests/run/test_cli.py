"""The ``mcpo`` command: kill -9 and resume is bit-identical, a foreign checkpoint is refused unless
``--force``, a damaged or old-format checkpoint and bad input give one-line errors with exit code 2, and
``--host-devices`` takes effect before JAX starts.

The subprocess runs share a persistent JAX compilation cache (in pytest's cache folder) and compile with
XLA's backend optimisation off, so only the first of them pays the full compile. Every run of one test uses
the same flags, so the bit-for-bit comparisons compare like with like. The commands run in this process fail
before training (most before anything compiles); they get ``--jax-cache none`` so that they leave this
process's JAX settings alone.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from mcpo_jax import cli, cli_parser
from mcpo_jax.runner import checkpoint
from mcpo_jax.runner.spec import FORMAT

ITERATIONS = 6
# The sizes and chunk of test_streaming.py and test_run_folders.py: the same compiled chunk program (a cache hit
# in the session's compilation cache for whichever runs later)
TINY = ["train", "--iterations", str(ITERATIONS), "--chunk", "1", "--num-envs", "8", "--num-steps", "20",
        "--seeds", "2", "--set", "n_heads=4"]
HERE = [*TINY, "--quiet", "--jax-cache", "none"]  # in this process


def _command(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "mcpo_jax.cli", *TINY, *extra, "--out", str(out)]


def _run(env: dict[str, str], out: Path, *extra: str) -> subprocess.CompletedProcess:
    proc = subprocess.run(_command(out, *extra), env=env, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def reference(persistent_cache: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted run, by the command in this process with the session's compilation cache (it fills
    the cache for the subprocesses below: the same flags, so the same programs)."""
    out = tmp_path_factory.mktemp("reference")
    assert cli.main([*TINY, "--quiet", "--out", str(out)]) == 0
    return out


def _metrics(out: Path) -> dict[str, np.ndarray]:
    return {k: np.asarray(v, np.float64) for k, v in json.loads((out / "metrics.json").read_text()).items()}


def _assert_same_outputs(a: Path, b: Path) -> None:
    ma, mb = _metrics(a), _metrics(b)
    assert set(ma) == set(mb)
    for name in ma:
        assert ma[name].shape == (2, ITERATIONS), name
        assert np.array_equal(ma[name], mb[name], equal_nan=True), name
    with np.load(a / "params.npz") as za, np.load(b / "params.npz") as zb:
        assert sorted(za.files) == sorted(zb.files)
        assert len(za.files) > 2
        for name in za.files:
            assert za[name].dtype == zb[name].dtype, name
            assert np.array_equal(za[name], zb[name]), name
    assert (a / "config.json").read_text() == (b / "config.json").read_text()


def _first_progress(stderr: str) -> int:
    """The iteration count the progress bar showed first (the resume point)."""
    found = re.search(rf"\] (\d+)/{ITERATIONS}", stderr)
    assert found, stderr[-2000:]
    return int(found.group(1))


def _foreign_checkpoint(out: Path) -> None:
    spec = {"format": FORMAT, "config": "another run"}
    checkpoint.save(out / "checkpoint.npz", {"x": np.zeros(3)}, {"spec": spec, "done": 1})


@pytest.mark.slow  # kept out of the fast suite's 5 minutes (kill-resume is also in test_streaming, test_runner)
def test_force_then_sigkill_then_rerun_is_bit_identical_to_an_uninterrupted_run(
        reference: Path, sub_env: dict[str, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """In an --out holding another run's checkpoint: refused; with --force it starts over; killed (SIGKILL)
    after its first checkpoint and started again with the same command, it continues from there and ends
    with metrics and parameters bit-identical to the uninterrupted reference run."""
    ckpt_done = None
    for attempt in range(3):  # the kill must land between the first checkpoint and the end of the run
        out = tmp_path / f"run{attempt}"
        out.mkdir()
        _foreign_checkpoint(out)
        assert cli.main([*HERE, "--out", str(out)]) == 2
        assert "belongs to a different run" in capsys.readouterr().err
        foreign = (out / "checkpoint.npz").read_bytes()

        proc = subprocess.Popen(_command(out, "--force"), env=sub_env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)
        deadline = time.time() + 400
        while ((out / "checkpoint.npz").read_bytes() == foreign and proc.poll() is None
               and time.time() < deadline):
            time.sleep(0.002)
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        _, stderr = proc.communicate(timeout=60)
        if proc.returncode == -signal.SIGKILL and not (out / "metrics.json").exists():
            assert _first_progress(stderr) == 0  # --force started over
            ckpt_done = checkpoint.read_meta(out / "checkpoint.npz")["done"]
            break
    assert ckpt_done is not None, "could not kill the run between its first checkpoint and its end"
    assert 1 <= ckpt_done < ITERATIONS  # at least the first chunk (of one iteration) was saved

    resumed = _run(sub_env, out, "--force")
    assert _first_progress(resumed.stderr) == ckpt_done  # it continued, it did not start over
    _assert_same_outputs(reference, out)
    assert checkpoint.read_meta(out / "checkpoint.npz")["done"] == ITERATIONS


@pytest.mark.parametrize(("change", "fields"), [
    (["--seed0", "1"], "seed0"), (["--iterations", "8"], "config.num_iterations"), (["--algo", "cpo"], "config.algo"),
    (["--set", "gamma=0.9"], "config.gamma"), (["--unsafe-reward", "-5000"], "env_overrides"),
    (["--seeds", "3"], "seeds"), (["--env", "CoastWorld"], "config.delta, env, env_overrides")])
def test_a_different_run_in_the_same_out_is_refused_naming_what_differs(
        reference: Path, tmp_path: Path, change: list[str], fields: str, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    before = (out / "checkpoint.npz").read_bytes()
    rc = cli.main([*HERE, *change, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("mcpo: error:") and err.strip().count("\n") == 0, err
    assert f"belongs to a different run ({fields} differ); use another out, or force (--force)" in err, err
    assert (out / "checkpoint.npz").read_bytes() == before


def _leaf_data_offset(path: Path, member: str) -> tuple[int, int]:
    """(offset, size) of ``member``'s stored bytes inside the zip at ``path``."""
    data = path.read_bytes()
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(member)
    h = info.header_offset
    name_len = int.from_bytes(data[h + 26:h + 28], "little")
    extra_len = int.from_bytes(data[h + 28:h + 30], "little")
    return h + 30 + name_len + extra_len, info.compress_size


@pytest.mark.parametrize("damage", ["truncate", "empty", "garbage", "flip_leaf", "version", "old_format"])
def test_a_damaged_checkpoint_gives_a_one_line_error(reference: Path, tmp_path: Path, damage: str,
                                                     capsys: pytest.CaptureFixture[str],
                                                     monkeypatch: pytest.MonkeyPatch, persistent_cache: Path) -> None:
    """(A damaged array is found when the checkpoint is restored, after the run's first program compiled: the
    persistent cache makes that a cache hit from the second session on.)"""
    out = tmp_path / "run"
    out.mkdir()
    ckpt = out / "checkpoint.npz"
    data = (reference / "checkpoint.npz").read_bytes()
    if damage == "truncate":
        ckpt.write_bytes(data[: len(data) // 2])
    elif damage == "empty":
        ckpt.write_bytes(b"")
    elif damage == "garbage":
        ckpt.write_bytes(np.random.default_rng(0).bytes(4096))
    elif damage == "flip_leaf":  # the metadata still reads, one array does not
        ckpt.write_bytes(data)
        offset, size = _leaf_data_offset(ckpt, "state/params/policy/params/mean/Dense_0/kernel.npy")
        damaged = bytearray(data)
        damaged[offset + size - 3] ^= 0xFF
        ckpt.write_bytes(bytes(damaged))
        assert checkpoint.read_meta(ckpt)["done"] == ITERATIONS
    elif damage == "version":  # a well-formed file of another checkpoint version
        meta = checkpoint.read_meta(reference / "checkpoint.npz")
        with monkeypatch.context() as m:
            m.setattr(checkpoint, "FORMAT_VERSION", 7)
            checkpoint.save(ckpt, {"x": np.zeros(3)}, meta)
    else:  # a run of the code before the run format: its spec has no "format"
        meta = checkpoint.read_meta(reference / "checkpoint.npz")
        old = {k: v for k, v in meta["spec"].items() if k != "format"}
        checkpoint.save(ckpt, {"x": np.zeros(3)}, {"spec": old, "done": meta["done"]})
    rc = cli.main([*HERE, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("mcpo: error:") and err.strip().count("\n") == 0, err
    assert "checkpoint" in err
    expected = {"version": "version 7", "old_format": f"run format 1 by an older mcpo-jax; this version reads "
                                                      f"format {FORMAT}"}
    assert expected.get(damage, "corrupted") in err, err
    assert not (out / "metrics.json").exists()


# ------------------------------------------------------------------------------------------------
# Bad input: exit code 2, one line, naming the field and what is allowed (no compilation happens).

@pytest.mark.parametrize(("args", "expected"), [
    (["--env", "LakeWrld"], ["unknown env name 'LakeWrld'", "did you mean 'LakeWorld'", "CoastWorld"]),
    (["--env", "coastworld"], ["did you mean 'CoastWorld'"]),
    (["--algo", "mcp"], ["algo must be one of", "did you mean 'mcpo'"]),
    (["--algo", "trpo"], ["algo must be one of cpo, mcpo"]),
    (["--advantage", "masked_mcc"], ["advantage", "did you mean 'masked_mc'"]),
    (["--set", "n_head=4"], ["unknown Config field 'n_head'", "did you mean 'n_heads'"]),
    (["--set", "gamma=NaN"], ["gamma must be a finite number"]),
    (["--set", "hidden=[8,0]"], ["hidden must be"]),
    (["--set", "n_heads"], ["--set expects FIELD=VALUE"]),
    (["--iterations", "0"], ["num_iterations must be an integer >= 1"]),
    (["--num-envs", "-3"], ["num_envs must be an integer >= 1"]),
    (["--delta", "1.5"], ["delta must be in"]),
    (["--unsafe-reward", "nan"], ["unsafe_reward must be finite"]),
    (["--seeds", "0"], ["seeds must be an integer >= 1"]),
    (["--chunk", "0"], ["chunk must be an integer >= 1"]),
    (["--env", "Foraging", "--random-start"], ["random_start"]),
    (["--set", "cost_limit=25"], ["cost_limit (a per-step cost constraint) is for algo='cpo'"]),
    # --algo cpo is set with --set, so the cost limit is accepted and the next bad field is the one named
    (["--algo", "cpo", "--set", "cost_limit=25", "--seeds", "0"], ["seeds must be an integer >= 1"]),
])
def test_bad_input_is_one_line_with_exit_code_2(args: list[str], expected: list[str], tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main([*HERE, *args, "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("mcpo: error:") and err.strip().count("\n") == 0, err
    for text in expected:
        assert text in err, (text, err)
    assert not (tmp_path / "run" / "checkpoint.npz").exists()


def test_out_must_be_a_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file").write_text("x")
    assert cli.main([*HERE, "--out", str(tmp_path / "file")]) == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "out must be a directory" in err


def test_unknown_command_suggests_the_nearest(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["trian"]) == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "did you mean 'train'" in err
    assert cli.main([]) == 2  # no command: the help
    out = capsys.readouterr().out
    assert all(name in out for name in cli_parser.COMMANDS), out


def test_host_devices_take_effect_before_jax_starts(sub_env: dict[str, str], tmp_path: Path) -> None:
    """``--host-devices 2`` gives the run two devices (so three are refused, naming the two), which works
    only if it is applied before anything starts JAX's backends; nothing is compiled."""
    proc = subprocess.run(_command(tmp_path / "run", "--host-devices", "2", "--devices", "3"), env=sub_env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "mcpo: error: devices must be an integer in [1, 2]" in proc.stderr, proc.stderr[-3000:]
    assert not (tmp_path / "run").exists()


def test_set_parses_json_and_lists_become_tuples() -> None:
    parsed = cli_parser._assignments(["hidden=[16,8]", "gamma=0.9", "algo=cpo", "n_heads=4"], "--set")
    assert parsed == {"hidden": (16, 8), "gamma": 0.9, "algo": "cpo", "n_heads": 4}
    from mcpo_jax.config import Config

    assert Config().replace(**parsed).hidden == (16, 8)
