"""Digests of code and values, for on-disk caches that must never return another code's result.

:func:`source_digest` hashes the source of every mpnc_jax module (plus a user's plant
modules); :func:`tree_digest` a pytree's structure, leaf shapes, dtypes and bytes. Both
are pure functions of their inputs; the source digest is read once per process.
"""
from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import jax
import numpy as np


@functools.lru_cache(maxsize=None)
def source_digest(extra_sources: tuple = ()) -> bytes:
    """SHA-256 of every mpnc_jax module's path and source, then of ``extra_sources``'
    (paths of a user's plant modules); read once per process per argument."""
    import mpnc_jax

    h = hashlib.sha256()
    root = Path(mpnc_jax.__file__).resolve().parent
    for f in sorted(root.rglob("*.py")) + [Path(x) for x in extra_sources]:
        h.update(str(f.relative_to(root) if f.is_relative_to(root) else f.name).encode())
        h.update(f.read_bytes())
    return h.digest()


def tree_digest(*trees) -> bytes:
    """SHA-256 of the trees' structures (their static fields' reprs included), leaf
    shapes, dtypes and bytes. A static field whose repr names an address (a function,
    an object without ``__repr__``) changes it from process to process: such a tree
    never matches a stored digest, which costs a recomputation, never a wrong result."""
    h = hashlib.sha256()
    for t in trees:
        leaves, treedef = jax.tree.flatten(t)
        h.update(repr(treedef).encode())
        for leaf in leaves:
            a = np.asarray(leaf)
            h.update(f"{a.shape} {a.dtype}".encode())
            h.update(np.ascontiguousarray(a).tobytes())
    return h.digest()
