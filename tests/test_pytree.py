"""mpnc_jax.pytree: frozen dataclass pytrees whose tree structure includes their class.

Regression for the CI failure of test_mpnc_jacobians (levels 3/4 ran the accurate
rule's compiled program now and then): with flax.struct (jax.tree_util.register_dataclass)
the structures of two different field-less classes compare equal, so JAX's caches,
which key on structure equality, could hand one class the other's program.
"""
from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnc_jax import pytree
from mpnc_jax.mpnc import jacobians as jac
from mpnc_jax.mpnc.train import MPNCConfig


class _A(pytree.PyTreeNode):
    x: jax.Array = 1.0
    n: int = pytree.field(pytree_node=False, default=2)


class _B(pytree.PyTreeNode):      # same field names, types and static values as _A
    x: jax.Array = 1.0
    n: int = pytree.field(pytree_node=False, default=2)


EMPTY = [jac._ExactRule(), jac._FreshSurrogate(), jac._CachedPhi(), jac._CachedAll(), jac._CachedWhereValid(),
         jac.Exact(), jac.SDCJacobian(), jac.FrozenPhi(), jac.FrozenPhiK(), jac.ReuseOverlap(),
]


def test_different_classes_have_different_structures():
    for a, b in itertools.combinations(EMPTY + [_A(), _B()], 2):
        ta, tb = jax.tree.structure(a), jax.tree.structure(b)
        assert ta != tb, (type(a).__name__, type(b).__name__)
    # control: flax's registration (what the package used before) aliases such classes,
    # so this test can tell the two registrations apart
    flax_struct = pytest.importorskip("flax.struct")

    class _FA(flax_struct.PyTreeNode):
        pass

    class _FB(flax_struct.PyTreeNode):
        pass

    assert jax.tree.structure(_FA()) == jax.tree.structure(_FB())


def test_jit_dispatches_on_the_class():
    @jax.jit
    def which(obj, x):
        return x + EMPTY.index(next(o for o in EMPTY if type(o) is type(obj)))

    for _ in range(3):      # repeated calls hit the compiled-program cache
        got = [int(which(o, jnp.zeros((), jnp.int32))) for o in EMPTY]
        assert got == list(range(len(EMPTY)))


def test_static_fields_are_structure_leaves_are_data():
    a = _A(jnp.arange(3.0), 4)
    leaves, tree = jax.tree.flatten(a)
    assert len(leaves) == 1 and leaves[0] is a.x
    assert tree != jax.tree.structure(_A(jnp.arange(3.0), 5))      # a static change is a new structure
    b = jax.tree.unflatten(tree, [jnp.ones(3)])
    assert type(b) is _A and b.n == 4 and np.array_equal(b.x, np.ones(3))
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(a)[0]]
    assert paths == [".x"]
    assert jax.vmap(lambda o: o.x * o.n)(_A(jnp.arange(3.0), 2)).tolist() == [0.0, 2.0, 4.0]


def test_frozen_replace_validates_unflatten_does_not():
    cfg = MPNCConfig(hidden=4, horizon=6, update=2, epochs=1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.alpha = 0.3
    assert cfg.replace(alpha=0.3).alpha == 0.3 and cfg.alpha == 0.7
    with pytest.raises(ValueError, match="alpha"):
        cfg.replace(alpha=2.0)
    # JAX rebuilds objects with placeholder leaves (None in in_axes trees): no validation there
    axes = jax.tree.map(lambda _: None, cfg)
    assert type(axes) is MPNCConfig and axes.alpha is None and axes.horizon == 6
    out = jax.vmap(lambda c: c.alpha * 2.0, in_axes=(MPNCConfig(4, 6, 2, 1, alpha=0),))(
        cfg.replace(alpha=jnp.array([0.1, 0.2])))
    np.testing.assert_allclose(np.asarray(out), [0.2, 0.4])


def test_flax_serialization_round_trip():
    from flax import serialization

    from mpnc_jax.mpnc.cost import CostWeights

    w = CostWeights.create(np.diag([1.0, 2.0]), np.eye(1) * 0.5, np.eye(1) * 3.0)
    state = serialization.to_state_dict(w)
    assert isinstance(state, dict) and set(state) == {"Q", "R", "R_sat"}
    template = CostWeights.create(np.eye(2), np.eye(1), np.zeros((1, 1)))
    back = serialization.from_bytes(template, serialization.to_bytes(w))
    assert type(back) is CostWeights
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(w)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    a = serialization.from_state_dict(_A(jnp.zeros(3), 7), {"x": np.arange(3.0)})
    assert a.n == 7 and a.x.tolist() == [0.0, 1.0, 2.0]            # static fields come from the target
    with pytest.raises(ValueError, match="lacks"):
        serialization.from_state_dict(_A(), {})


def test_cast_floating_casts_real_floating_leaves_only():
    from mpnc_jax.mpnc.cost import CostWeights

    w = CostWeights.create(np.diag([1.0, 2.0]), np.eye(1) * 0.5, np.eye(1) * 3.0)
    tree = {"w": w, "i": np.arange(3), "b": jnp.ones(2, bool), "c": jnp.ones(2, jnp.complex64), "py": 0.25,
            "a": _A(jnp.linspace(0.0, 1.0, 3), 7)}
    out = pytree.cast_floating(tree, jnp.float32)
    for leaf in jax.tree.leaves(out["w"]):
        assert isinstance(leaf, jax.Array) and leaf.dtype == jnp.float32
    assert type(out["w"]) is CostWeights and out["a"].n == 7 and out["a"].x.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(out["a"].x), [0.0, 0.5, 1.0])
    assert out["i"] is tree["i"] and out["b"] is tree["b"] and out["c"] is tree["c"] and out["py"] == 0.25
    # and back: float32 values are exact in float64
    back = pytree.cast_floating(out, jnp.float64)
    assert back["w"].Q.dtype == jnp.float64
    np.testing.assert_array_equal(np.asarray(back["w"].Q), np.asarray(w.Q))
