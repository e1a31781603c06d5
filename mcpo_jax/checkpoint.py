"""Checkpoints: a pytree's leaves plus JSON metadata in one ``.npz`` file, written atomically.

The file holds ``__meta__`` (JSON: format version, the run's config, progress) and ``leaf_00000`` ...
(NumPy arrays, no pickles). ``load`` restores into the structure of a template pytree and checks the
format version, the number of leaves and every leaf's shape and dtype, so a truncated, corrupted or
foreign file raises ``CheckpointError`` with the reason instead of giving a wrong result.
Writing goes to a temporary file in the same folder, is fsynced, then renamed over the target, so a
kill at any moment leaves either the old or the new checkpoint, never a partial one.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (corrupt, truncated, other version or structure)."""


# What reading a damaged zip can raise: besides OSError / ValueError / BadZipFile / EOFError, a flipped
# bit in a zip header gives NotImplementedError (compression method, version, flags) or RuntimeError
# ("encrypted"); all of them mean "unreadable".
_READ_ERRORS = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, NotImplementedError, RuntimeError)


def _umask() -> int:
    mask = os.umask(0)  # the only portable way to read it; restored at once
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp creates the file 0600; give it the mode a plain open() would (0666 minus the umask).
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:  # make the rename itself durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically, as :func:`atomic_write_bytes`."""
    atomic_write_bytes(path, text.encode("utf-8"))


def save(path: str | Path, tree: Any, meta: dict[str, Any]) -> None:
    """Save the leaves of ``tree`` and ``meta`` (JSON-serialisable) to ``path`` atomically."""
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(jax.device_get(tree))]
    buf = io.BytesIO()
    arrays = {f"leaf_{i:05d}": leaf for i, leaf in enumerate(leaves)}
    header = dict(meta, format_version=FORMAT_VERSION, num_leaves=len(leaves))
    arrays["__meta__"] = np.frombuffer(json.dumps(header, sort_keys=True).encode("utf-8"), dtype=np.uint8)
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def read_meta(path: str | Path) -> dict[str, Any]:
    """The metadata of a checkpoint (raises ``CheckpointError`` if unreadable)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z["__meta__"]).decode("utf-8"))
    except _READ_ERRORS as err:
        raise CheckpointError(f"checkpoint {path} is unreadable (truncated or corrupted?): {err}") from err
    if not isinstance(meta, dict):
        raise CheckpointError(f"checkpoint {path} is unreadable: its metadata is not a JSON object")
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {meta.get('format_version')!r}; "
                              f"this mcpo-jax reads version {FORMAT_VERSION}")
    return meta


def _shape_dtype(leaf: Any) -> tuple[tuple[int, ...], np.dtype]:
    if hasattr(leaf, "shape") and hasattr(leaf, "dtype"):  # arrays and jax.ShapeDtypeStruct
        return tuple(leaf.shape), np.dtype(leaf.dtype)
    a = np.asarray(leaf)
    return a.shape, a.dtype


def load(path: str | Path, template: Any) -> tuple[Any, dict[str, Any]]:
    """Restore a pytree with the structure of ``template`` and return ``(tree, meta)``.

    ``template``'s leaves may be arrays or ``jax.ShapeDtypeStruct`` (e.g. from ``jax.eval_shape``), so a
    run can be restored without computing a fresh state first. The leaves come back as NumPy arrays.
    """
    meta = read_meta(path)
    t_leaves, treedef = jax.tree_util.tree_flatten(template)
    if meta.get("num_leaves") != len(t_leaves):
        raise CheckpointError(f"checkpoint {path} holds {meta.get('num_leaves')} arrays, "
                              f"the run expects {len(t_leaves)}: it belongs to another configuration")
    leaves = []
    try:
        with np.load(path, allow_pickle=False) as z:
            for i, t in enumerate(t_leaves):
                a = z[f"leaf_{i:05d}"]
                shape, dtype = _shape_dtype(t)
                if a.shape != shape or a.dtype != dtype:
                    raise CheckpointError(f"checkpoint {path}: array {i} has shape {a.shape} {a.dtype}, "
                                          f"expected {shape} {dtype}")
                leaves.append(a)
    except CheckpointError:
        raise
    except _READ_ERRORS as err:
        raise CheckpointError(f"checkpoint {path} is unreadable (truncated or corrupted?): {err}") from err
    return jax.tree_util.tree_unflatten(treedef, leaves), meta
