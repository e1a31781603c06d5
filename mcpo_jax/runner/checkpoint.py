"""Checkpoints: a pytree's leaves plus JSON metadata in one ``.npz`` file, written atomically.

The file holds ``__meta__`` (JSON: format version, the run's config, progress) and one NumPy array per leaf
(no pickles), named by the leaf's pytree path (:func:`leaf_names`: ``state/params/policy/...``), so the file
reads without this package (``np.load(path)["state/params/policy/params/Dense_0/kernel"]``). ``load`` restores
into the structure of a template pytree and checks the format version, the names of the arrays and every
leaf's shape and dtype, so a truncated, corrupted or foreign file raises ``CheckpointError`` with the reason
instead of giving a wrong result.
Writing is atomic (:mod:`mcpo_jax.atomic`), so a kill at any moment leaves either the old or the new
checkpoint, never a partial one.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

from mcpo_jax import atomic

#: Version 2: arrays named by pytree path (version 1 named them ``leaf_00000``, ... in flattening order).
FORMAT_VERSION = 2
META = "__meta__"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (corrupt, truncated, other version or structure)."""


# What reading a damaged zip can raise: besides OSError / ValueError / BadZipFile / EOFError, a flipped
# bit in a zip header gives NotImplementedError (compression method, version, flags) or RuntimeError
# ("encrypted"); all of them mean "unreadable".
_READ_ERRORS = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, NotImplementedError, RuntimeError)


def _key_name(key: Any) -> str:
    for attr in ("key", "name", "idx"):  # DictKey, GetAttrKey, SequenceKey / FlattenedIndexKey
        if hasattr(key, attr):
            return str(getattr(key, attr))
    return str(key)


def leaf_names(tree: Any) -> list[str]:
    """The array names of ``tree``'s leaves in flattening order: the pytree path with ``/`` between its keys
    (dict keys, attribute names, sequence indices), e.g. ``state/params/policy/params/Dense_0/kernel``.
    A tree whose paths give the same name twice, or the reserved name ``__meta__``, raises ``ValueError``."""
    paths = jax.tree_util.tree_flatten_with_path(tree)[0]
    names = ["/".join(_key_name(k) for k in path) or "leaf" for path, _ in paths]
    seen: set[str] = set()
    for name, (path, _) in zip(names, paths, strict=True):
        if name in seen or name == META:
            raise ValueError(f"the leaf at {jax.tree_util.keystr(path)} gives the array name {name!r}, which is "
                             f"{'reserved' if name == META else 'taken by another leaf'}")
        seen.add(name)
    return names


def save(path: str | Path, tree: Any, meta: dict[str, Any]) -> None:
    """Save the leaves of ``tree`` (arrays named by :func:`leaf_names`) and ``meta`` (JSON-serialisable) to
    ``path`` atomically."""
    tree = jax.device_get(tree)
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]
    buf = io.BytesIO()
    arrays = dict(zip(leaf_names(tree), leaves, strict=True))
    header = dict(meta, format_version=FORMAT_VERSION, num_leaves=len(leaves))
    arrays[META] = np.frombuffer(json.dumps(header, sort_keys=True).encode("utf-8"), dtype=np.uint8)
    np.savez(buf, **arrays)
    atomic.atomic_write_bytes(path, buf.getvalue())


def read_meta(path: str | Path) -> dict[str, Any]:
    """The metadata of a checkpoint (raises ``CheckpointError`` if unreadable)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z[META]).decode("utf-8"))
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


def read_arrays(path: str | Path, prefix: str = "") -> dict[str, np.ndarray]:
    """The arrays of a checkpoint whose names start with ``prefix`` (name -> array), without a template
    (e.g. ``read_arrays(path, "metrics/")``); raises ``CheckpointError`` if unreadable."""
    read_meta(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {name: z[name] for name in z.files if name != META and name.startswith(prefix)}
    except _READ_ERRORS as err:
        raise CheckpointError(f"checkpoint {path} is unreadable (truncated or corrupted?): {err}") from err


def load(path: str | Path, template: Any) -> tuple[Any, dict[str, Any]]:
    """Restore a pytree with the structure of ``template`` and return ``(tree, meta)``.

    ``template``'s leaves may be arrays or ``jax.ShapeDtypeStruct`` (e.g. from ``jax.eval_shape``), so a
    run can be restored without computing a fresh state first. The leaves come back as NumPy arrays.
    """
    meta = read_meta(path)
    t_leaves, treedef = jax.tree_util.tree_flatten(template)
    names = leaf_names(template)
    if meta.get("num_leaves") != len(t_leaves):
        raise CheckpointError(f"checkpoint {path} holds {meta.get('num_leaves')} arrays, "
                              f"the run expects {len(t_leaves)}: it belongs to another configuration")
    leaves = []
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = sorted(set(names) - set(z.files))
            if missing:
                raise CheckpointError(f"checkpoint {path} has no array {missing[0]!r} ({len(missing)} missing): "
                                      f"it belongs to another configuration")
            for name, t in zip(names, t_leaves, strict=True):
                a = z[name]
                shape, dtype = _shape_dtype(t)
                if a.shape != shape or a.dtype != dtype:
                    raise CheckpointError(f"checkpoint {path}: array {name!r} has shape {a.shape} {a.dtype}, "
                                          f"expected {shape} {dtype}")
                leaves.append(a)
    except CheckpointError:
        raise
    except _READ_ERRORS as err:
        raise CheckpointError(f"checkpoint {path} is unreadable (truncated or corrupted?): {err}") from err
    return jax.tree_util.tree_unflatten(treedef, leaves), meta
