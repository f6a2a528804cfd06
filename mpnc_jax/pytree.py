"""Frozen dataclass pytrees whose tree structure includes their class.

Every configuration object, plant, task, controller and Jacobian strategy in
mpnc_jax derives from :class:`PyTreeNode` (or uses :func:`dataclass`). The API
mirrors ``flax.struct``: fields are pytree leaves unless declared
``field(pytree_node=False)`` (static: part of the tree structure, so a change
recompiles), instances are frozen, and ``obj.replace(**changes)`` returns a copy.

Why not ``flax.struct`` itself: flax registers its dataclasses with
``jax.tree_util.register_dataclass``, and in jaxlib (seen with jax 0.10.2) the
structures of two *different* dataclass types with the same field names and
static values compare equal (``tree_structure(A()) == tree_structure(B())`` is
True; their hashes differ). JAX's tracing and compilation caches rely on that
equality, so a jitted function called with one rule object could, now and then,
run the program compiled for another: the level-3 Jacobian rule ran the
accurate rule's program in about one run in three of
``tests/test_mpnc_jacobians.py`` (and once in CI). Here each class is
registered with ``register_pytree_with_keys``, whose structures compare the
registered type, so classes never alias (tested in ``tests/test_pytree.py``).

Instances serialize with ``flax.serialization`` (``to_bytes`` / ``from_bytes``,
``to_state_dict``) over their leaf fields, as ``flax.struct`` objects do.

Unflattening does not call ``__init__`` (nor ``__post_init__``): JAX rebuilds
objects with placeholder leaves (tracers, ``None`` in ``in_axes`` trees), which
a validating constructor must not see. Validation runs when a user constructs
or ``replace``-s an object.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization
from jax.tree_util import GetAttrKey

__all__ = ["PyTreeNode", "cast_floating", "dataclass", "field", "is_concrete"]

_MARK = "_mpnc_pytree"


def is_concrete(*xs) -> bool:
    """True when none of ``xs`` is a JAX tracer (``None`` entries are skipped): the call runs
    eagerly, so values may be read on the host (input checks, eager-only errors)."""
    return not any(isinstance(x, jax.core.Tracer) for x in xs if x is not None)


def cast_floating(tree, dtype):
    """``tree`` with every real floating-point array leaf (JAX or NumPy) cast to ``dtype``, as
    JAX arrays; integer, boolean and complex arrays, Python scalars, other leaves and static
    fields unchanged. E.g. a scenario built (trimmed, linearized, designed) in float64 and
    flown in float32: ``flight_spec(cast_floating(sc, jnp.float32), ...)``. Values outside
    ``dtype``'s range become inf; nothing checks that here."""
    def cast(a):
        if isinstance(a, (jax.Array, np.ndarray)) and jnp.issubdtype(a.dtype, jnp.floating):
            return jnp.asarray(a, dtype)
        return a

    return jax.tree.map(cast, tree)


def field(pytree_node: bool = True, **kwargs) -> Any:
    """A dataclass field; ``pytree_node=False`` makes it static (hashable, compared by ``==``)."""
    metadata = dict(kwargs.pop("metadata", None) or {})
    metadata["pytree_node"] = pytree_node
    return dataclasses.field(metadata=metadata, **kwargs)


def _replace(self, **updates):
    """A copy with the given fields replaced (runs ``__init__`` and its validation)."""
    return dataclasses.replace(self, **updates)


def dataclass(cls=None, **kwargs):
    """Make ``cls`` a frozen dataclass registered as a pytree (keyword args go to ``dataclasses.dataclass``)."""
    if cls is None:
        return lambda c: dataclass(c, **kwargs)
    if _MARK in cls.__dict__:
        return cls
    kwargs.setdefault("frozen", True)
    cls = dataclasses.dataclass(**kwargs)(cls)
    fields = dataclasses.fields(cls)
    data = tuple(f.name for f in fields if f.metadata.get("pytree_node", True))
    meta = tuple(f.name for f in fields if not f.metadata.get("pytree_node", True))
    keys = tuple(GetAttrKey(n) for n in data)

    def flatten(obj):
        return tuple(getattr(obj, n) for n in data), tuple(getattr(obj, n) for n in meta)

    def flatten_with_keys(obj):
        return tuple((k, getattr(obj, n)) for k, n in zip(keys, data)), tuple(getattr(obj, n) for n in meta)

    def unflatten(aux, children):
        obj = object.__new__(cls)
        for n, v in zip(data, children):
            object.__setattr__(obj, n, v)
        for n, v in zip(meta, aux):
            object.__setattr__(obj, n, v)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    _register_serialization(cls, data)
    if not hasattr(cls, "replace"):
        cls.replace = _replace
    setattr(cls, _MARK, True)
    return cls


def _register_serialization(cls, data: tuple[str, ...]) -> None:
    """``flax.serialization`` state dicts over the leaf fields, as ``flax.struct`` registers them
    (so ``to_bytes`` / ``from_bytes`` / ``to_state_dict`` keep working on these classes)."""

    def to_state_dict(obj):
        return {n: serialization.to_state_dict(getattr(obj, n)) for n in data}

    def from_state_dict(obj, state):
        state = dict(state)
        missing = [n for n in data if n not in state]
        if missing:
            raise ValueError(f"{cls.__name__}: state dict lacks field(s) {missing}")
        updates = {n: serialization.from_state_dict(getattr(obj, n), state.pop(n), name=n) for n in data}
        if state:
            raise ValueError(f"{cls.__name__}: unknown field(s) {sorted(state)} in state dict")
        return dataclasses.replace(obj, **updates)

    serialization.register_serialization_state(cls, to_state_dict, from_state_dict)


class PyTreeNode:
    """Base class: every subclass becomes a frozen, registered dataclass (see the module docstring).

    Class keyword arguments go to ``dataclasses.dataclass``
    (e.g. ``class C(PyTreeNode, kw_only=True)``).
    """

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__()
        dataclass(cls, **kwargs)

    replace = _replace
