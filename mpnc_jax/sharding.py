"""Batch-axis sharding of vmapped programs over every visible device (jax.sharding).

:func:`batch_map` turns a per-item function ``fn(shared, item) -> out`` into a
batched call: ``vmap`` over the leading axis of ``items``, ``jit`` with
``in_shardings = (replicated, NamedSharding(mesh, P("batch")))`` and the outputs
sharded the same way. The batch is padded to a multiple of the device count
(by repeating the last item, so padding never creates invalid inputs) and
trimmed after. The same code runs on one CPU, several GPUs, or several hosts.

One global mesh over several hosts (the same code path): start one process per host with

    import jax
    jax.distributed.initialize(coordinator_address="host0:1234",
                               num_processes=N, process_id=i)   # or no args on SLURM / TPU
    import mpnc_jax; mpnc_jax.enable_x64()
    from mpnc_jax import registry
    from mpnc_jax.montecarlo import run_montecarlo
    from mpnc_jax.scenario import make_controller
    from mpnc_jax.sharding import batch_mesh

    system = registry.get("helicopter")
    sc = system.build()
    res = run_montecarlo(sc, make_controller("sdre", sc), 4096, system.perturbation(sc, "moderate", 1.0),
                         seed=0, chunk=256, mesh=batch_mesh())

(Without ``mesh``, a multi-process :func:`~mpnc_jax.montecarlo.run_montecarlo` deals
chunks to the processes instead, each flying on its local devices: the CLI's
``mpnc montecarlo --num-processes N``, :mod:`mpnc_jax.distributed`.)
``batch_mesh()`` then spans ``jax.devices()`` of all processes; every process
builds the same inputs from the seed, :func:`batch_map` places them with
``jax.make_array_from_callback`` (each process supplies only its addressable
shards) and gathers the outputs on every process with
``multihost_utils.process_allgather``. Forced host devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=N``, set before jax is
imported) exercise the same path on one CPU.

Determinism: each item's computation does not depend on how the batch is split;
XLA may still pick different vectorizations for different per-device batch
sizes, so results agree to rounding (tests/test_sharding.py states the bound).
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from mpnc_jax.compile import aot, jit

AXIS = "batch"


def batch_mesh(devices=None) -> Mesh:
    """1-D mesh named ``"batch"`` over ``devices`` (default: all of ``jax.devices()``)."""
    devs = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devs), (AXIS,))


def padded_size(n: int, mesh: Mesh) -> int:
    """``n`` rounded up to a multiple of the mesh's device count."""
    d = mesh.devices.size
    return -(-int(n) // d) * d


def pad_batch(tree, n_to: int):
    """Pad every leaf's leading axis to ``n_to`` by repeating its last row (numpy)."""
    def pad(a):
        a = np.asarray(a)
        extra = n_to - a.shape[0]
        if extra < 0:
            raise ValueError(f"cannot pad a batch of {a.shape[0]} down to {n_to}")
        return a if extra == 0 else np.concatenate([a, np.repeat(a[-1:], extra, axis=0)], axis=0)
    return jax.tree.map(pad, tree)


_CACHE: dict = {}


def _compiled(fn: Callable, mesh: Mesh):
    key = (fn, mesh)
    if key not in _CACHE:
        rep = NamedSharding(mesh, P())
        bat = NamedSharding(mesh, P(AXIS))
        _CACHE[key] = (jit(jax.vmap(fn, in_axes=(None, 0)), in_shardings=(rep, bat), out_shardings=bat), rep, bat)
    return _CACHE[key]


def _place(tree, sharding):
    def put(a):
        a = np.asarray(a)
        return jax.make_array_from_callback(a.shape, sharding, lambda idx: a[idx])
    return jax.tree.map(put, tree)


def _gather(tree):
    if jax.process_count() > 1 and not all(a.is_fully_addressable for a in jax.tree.leaves(tree)):
        from jax.experimental import multihost_utils

        return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
    return jax.tree.map(np.asarray, tree)


def batch_map(fn: Callable, shared: Any, items: Any, mesh: Mesh | None = None, *, pad_to: int | None = None):
    """``[fn(shared, item_i) for i]`` as one sharded, vmapped program; numpy outputs (B, ...).

    ``fn`` must be a module-level (hashable, stable) function so the compiled program
    is cached across calls. ``shared`` (pytree) is replicated on every device;
    ``items`` (pytree of arrays with a common leading axis ``B``) is split over the
    mesh's ``"batch"`` axis. ``pad_to`` (>= B) pads further (fixed chunk shapes ->
    one compile); the result is trimmed back to ``B`` rows.
    """
    exe, _, shared, placed, B = _ahead(fn, shared, items, mesh, pad_to)
    out = exe(shared, placed)
    return jax.tree.map(lambda a: a[:B], _gather(out))


def batch_compile(fn: Callable, shared: Any, items: Any, mesh: Mesh | None = None, *,
                  pad_to: int | None = None) -> float:
    """Compile :func:`batch_map`'s program for these arguments' shapes ahead; nothing runs.

    Returns the compile seconds (0 when already compiled in this process); the next
    ``batch_map`` with such shapes runs that executable. In a multi-process job this is
    what a process does before it takes work (JAX's persistent cache is written by
    process 0 only, so the others compile in every job).
    """
    return _ahead(fn, shared, items, mesh, pad_to)[1]


def _ahead(fn, shared, items, mesh, pad_to):
    """(executable, compile seconds, placed shared, placed padded items, B) of a batch_map call."""
    mesh = batch_mesh() if mesh is None else mesh
    B = int(jax.tree.leaves(items)[0].shape[0])
    n_to = padded_size(max(B, pad_to or 0), mesh)
    prog, rep, bat = _compiled(fn, mesh)
    shared = jax.device_put(shared, rep)
    placed = _place(pad_batch(items, n_to), bat)
    exe, seconds = aot(prog, shared, placed)
    return exe, seconds, shared, placed, B


def compiled_memory(fn: Callable, shared: Any, items: Any, mesh: Mesh | None = None) -> dict | None:
    """XLA's compiled memory analysis (bytes) of the batched program for these shapes, if available."""
    mesh = batch_mesh() if mesh is None else mesh
    prog, rep, bat = _compiled(fn, mesh)
    try:
        ma = prog.lower(jax.device_put(shared, rep), _place(items, bat)).compile().memory_analysis()
    except Exception:  # backend without memory analysis
        return None
    if ma is None:
        return None
    return {k: int(getattr(ma, k)) for k in ("argument_size_in_bytes", "output_size_in_bytes",
                                              "temp_size_in_bytes", "generated_code_size_in_bytes")
            if hasattr(ma, k)}
