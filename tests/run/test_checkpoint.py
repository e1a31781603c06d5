"""Checkpoints: exact round trip, atomic writes, and a damaged file (every truncation, every flipped byte)
either raises ``CheckpointError`` or restores exactly what was saved; never a wrong result."""

from __future__ import annotations

import os
import stat
import zipfile
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcpo_jax.atomic import atomic_write_text
from mcpo_jax.runner import checkpoint
from mcpo_jax.runner.checkpoint import CheckpointError


def _tree() -> dict[str, Any]:
    return {"w": np.arange(6, dtype=np.float32).reshape(2, 3), "step": np.array([1, 2], np.int32),
            "key": np.array([7, 9], np.uint32), "nested": (np.float32(np.nan), np.array(True))}


def _assert_same(a: Any, b: Any) -> None:
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.array_equal(x, y, equal_nan=True)


def test_round_trip_is_exact_and_keeps_meta(tmp_path: Path) -> None:
    tree, path = _tree(), tmp_path / "c.npz"
    checkpoint.save(path, tree, {"done": 3, "spec": {"a": [1, 2]}})
    out, meta = checkpoint.load(path, _tree())
    _assert_same(out, tree)
    assert meta["done"] == 3 and meta["spec"] == {"a": [1, 2]}
    assert meta["format_version"] == checkpoint.FORMAT_VERSION and meta["num_leaves"] == 5
    assert checkpoint.read_meta(path) == meta
    # jax arrays in, and a template of ShapeDtypeStructs (jax.eval_shape) restores the same
    checkpoint.save(path, jax.tree_util.tree_map(jnp.asarray, tree), {"done": 1})
    out, _ = checkpoint.load(path, jax.eval_shape(lambda: jax.tree_util.tree_map(jnp.asarray, _tree())))
    _assert_same(out, tree)
    with zipfile.ZipFile(path) as z:  # plain arrays, no pickles
        assert sorted(z.namelist()) == ["__meta__.npy", "key.npy", "nested/0.npy", "nested/1.npy", "step.npy",
                                        "w.npy"]
    with np.load(path) as z:  # named by pytree path: readable without the package
        assert np.array_equal(z["w"], tree["w"]) and np.array_equal(z["nested/1"], tree["nested"][1])
    assert sorted(checkpoint.read_arrays(path, "nested/")) == ["nested/0", "nested/1"]


class _Fields(NamedTuple):  # field order is not name order, as in the train state
    zeta: np.ndarray
    alpha: np.ndarray
    mid: tuple


def test_round_trip_of_fields_out_of_name_order(tmp_path: Path) -> None:
    """Arrays are paired with leaves by name, not by position: equal shapes in a non-alphabetical order
    come back in their own places (a restore by sorted names would swap them)."""
    tree = _Fields(np.full(3, 1.0, np.float32), np.full(3, 2.0, np.float32),
                   (np.full(3, 3.0, np.float32), np.full(3, 4.0, np.float32)))
    checkpoint.save(tmp_path / "f.npz", tree, {})
    out, _ = checkpoint.load(tmp_path / "f.npz", jax.tree_util.tree_map(np.zeros_like, tree))
    assert isinstance(out, _Fields)
    _assert_same(out, tree)


def test_leaf_names_follow_the_pytree_path_and_refuse_clashes() -> None:
    from flax import struct

    @struct.dataclass
    class State:
        params: dict
        step: np.ndarray

    tree = {"state": State({"policy": {"Dense_0": {"kernel": 1, "bias": 2}}}, 3), "metrics": [4, 5]}
    assert checkpoint.leaf_names(tree) == ["metrics/0", "metrics/1", "state/params/policy/Dense_0/bias",
                                           "state/params/policy/Dense_0/kernel", "state/step"]
    with pytest.raises(ValueError, match="'a/b'.*taken by another leaf"):
        checkpoint.leaf_names({"a/b": 1, "a": {"b": 2}})
    with pytest.raises(ValueError, match="reserved"):
        checkpoint.leaf_names({"__meta__": 1})


def test_a_file_with_other_array_names_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "c.npz"
    checkpoint.save(path, {"a": np.zeros(2), "b": np.ones(3)}, {"done": 1})
    with pytest.raises(CheckpointError, match="no array 'c'"):
        checkpoint.load(path, {"a": np.zeros(2), "c": np.ones(3)})


def _load_outcome(path: Path, tree: Any) -> str:
    try:
        out, meta = checkpoint.load(path, tree)
    except CheckpointError:
        return "error"
    _assert_same(out, tree)  # if it loads, it is exactly what was saved
    assert meta["done"] == 3
    return "same"


def test_truncation_is_an_error(tmp_path: Path) -> None:
    tree, good, bad = _tree(), tmp_path / "good.npz", tmp_path / "bad.npz"
    checkpoint.save(good, tree, {"done": 3})
    data = good.read_bytes()
    for n in [*range(0, len(data), 5), len(data) - 1]:  # every 5th length (the zip directory is at the end)
        bad.write_bytes(data[:n])
        assert _load_outcome(bad, tree) == "error", n


def test_every_flipped_byte_is_an_error_or_harmless(tmp_path: Path) -> None:
    tree = {"w": np.arange(6, dtype=np.float32), "k": np.array([7, 9], np.uint32)}  # a small file: ~800 bytes
    good, bad = tmp_path / "good.npz", tmp_path / "bad.npz"
    checkpoint.save(good, tree, {"done": 3})
    data = good.read_bytes()
    outcomes = {"error": 0, "same": 0}
    for i in range(len(data)):
        for mask in (0xFF,) if i % 4 else (0xFF, 0x01):  # every byte inverted, every 4th one bit flipped
            damaged = bytearray(data)
            damaged[i] ^= mask
            bad.write_bytes(bytes(damaged))
            outcomes[_load_outcome(bad, tree)] += 1
    assert outcomes["error"] > 2 * outcomes["same"]  # most damage is detected (CRC, headers); the rest is unused


@pytest.mark.parametrize(("template", "match"), [
    ({"w": np.zeros((2, 3), np.float32)}, "holds 5 arrays, the run expects 1"),
    ({"w": np.zeros((3, 2), np.float32), "step": np.zeros(2, np.int32), "key": np.zeros(2, np.uint32),
      "nested": (np.float32(0), np.array(False))}, r"array .w. has shape \(2, 3\) float32, expected \(3, 2\)"),
    ({"w": np.zeros((2, 3), np.float64), "step": np.zeros(2, np.int32), "key": np.zeros(2, np.uint32),
      "nested": (np.float32(0), np.array(False))}, "expected (.*) float64"),
])
def test_another_structure_is_refused(tmp_path: Path, template: Any, match: str) -> None:
    path = tmp_path / "c.npz"
    checkpoint.save(path, _tree(), {"done": 3})
    with pytest.raises(CheckpointError, match=match):
        checkpoint.load(path, template)


def test_other_version_missing_meta_pickles_and_missing_file_are_refused(tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "c.npz"
    with monkeypatch.context() as m:
        m.setattr(checkpoint, "FORMAT_VERSION", 99)
        checkpoint.save(path, _tree(), {"done": 3})
    expected = f"format version 99; this mcpo-jax reads version {checkpoint.FORMAT_VERSION}"
    with pytest.raises(CheckpointError, match=expected):
        checkpoint.load(path, _tree())
    np.savez(path, leaf_00000=np.zeros(3))
    with pytest.raises(CheckpointError, match="unreadable"):
        checkpoint.read_meta(path)
    np.savez(path, __meta__=np.array([{"a": 1}], dtype=object))  # a pickle is never loaded
    with pytest.raises(CheckpointError, match="unreadable"):
        checkpoint.read_meta(path)
    np.savez(path, __meta__=np.frombuffer(b"[1, 2]", np.uint8))  # JSON, but not an object
    with pytest.raises(CheckpointError, match="not a JSON object"):
        checkpoint.read_meta(path)
    with pytest.raises(CheckpointError, match="unreadable"):
        checkpoint.read_meta(tmp_path / "missing.npz")


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "c.npz"
    checkpoint.save(path, _tree(), {"done": 3})
    before = path.read_bytes()

    def broken_fsync(fd: int) -> None:
        raise OSError("disk full")

    with monkeypatch.context() as m:
        m.setattr(os, "fsync", broken_fsync)
        with pytest.raises(OSError, match="disk full"):
            checkpoint.save(path, {"other": np.ones(4)}, {"done": 4})
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npz"]


def test_the_new_file_appears_only_by_rename(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A kill at any moment leaves the old or the new file: the target is only ever touched by os.replace of a
    complete, fsynced temporary in the same folder."""
    path = tmp_path / "c.npz"
    checkpoint.save(path, _tree(), {"done": 3})
    seen: list[tuple[str, int, bool]] = []
    real_replace, real_fsync = os.replace, os.fsync
    synced: set[int] = set()

    def fsync(fd: int) -> None:
        synced.add(os.fstat(fd).st_ino)
        real_fsync(fd)

    def replace(src: str, dst: str) -> None:
        seen.append((str(Path(src).parent), os.stat(src).st_size, os.stat(src).st_ino in synced))
        assert checkpoint.read_meta(src)["done"] == 4  # complete before it is renamed
        assert checkpoint.read_meta(dst)["done"] == 3  # the old one is intact until then
        real_replace(src, dst)

    with monkeypatch.context() as m:
        m.setattr(os, "replace", replace)
        m.setattr(os, "fsync", fsync)
        checkpoint.save(path, _tree(), {"done": 4})
    assert seen == [(str(tmp_path), path.stat().st_size, True)]
    assert checkpoint.read_meta(path)["done"] == 4


def test_atomic_writes_get_the_mode_of_a_plain_open(tmp_path: Path) -> None:
    """mkstemp's 0600 would hide results from other users: the file gets 0666 minus the umask."""
    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a.txt", "x")
        (tmp_path / "b.txt").write_text("x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == stat.S_IMODE((tmp_path / "b.txt").stat().st_mode)
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o644
