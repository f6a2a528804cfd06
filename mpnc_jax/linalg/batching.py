"""CPU-friendly batching of small-matrix loops: ``vmap`` in chunks.

Measured on the 2-core development VM (jax 0.10.2; ``benchmarks/RESULTS.md``,
"Riccati: why chunks"): a ``jit(vmap(solve_dare))`` over 1000 systems (n = 12) cost 197 us
per solve, while the same solves as ``lax.map`` over 20 chunks of a vmapped 50
cost 85 us. Above a size threshold XLA:CPU splits every kernel of the batched
doubling loop over its thread pool, and for kernels this small the hand-off
between cores costs more than the split gains; chunks stay under the threshold
and run each kernel on one core, back to back.

:func:`cpu_chunked` gives a function a ``custom_vmap`` rule that does this
automatically: under ``jax.vmap`` with a batch larger than ``CPU_CHUNK`` on the
CPU backend, the batch is padded to a multiple of the chunk (with copies of its
first item, so padding never produces NaN work), run as ``lax.map`` over
vmapped chunks, and sliced back. Results are identical to plain ``vmap`` (same
per-item arithmetic). On other backends (GPU: one wide batch is what it wants),
for batches up to ``CPU_CHUNK``, or with ``CPU_CHUNK = None``, the rule is plain
``vmap``. Inside the rule, Gauss-Jordan solves are traced unrolled
(:func:`mpnc_jax.linalg.solve.unrolled`: 88 us per solve instead of 230 us
looped, for that batch). The backend and ``CPU_CHUNK`` are read when the batched
program is traced: changing ``CPU_CHUNK`` later does not touch programs already
in a jit cache.

``custom_vmap`` functions are not differentiable; use :func:`cpu_chunked` only on
non-differentiated primal computations (here: the inside of ``custom_vjp`` rules).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from mpnc_jax.linalg.solve import unrolled

__all__ = ["cpu_chunked", "CPU_CHUNK"]

#: Chunk size for vmapped batches on CPU (None: never chunk). 64 systems of
#: 12 x 12 stay below XLA:CPU's kernel-splitting threshold on the development VM.
CPU_CHUNK: int | None = 64


def _chunk_size() -> int | None:
    if CPU_CHUNK is None or jax.default_backend() != "cpu":
        return None
    return int(CPU_CHUNK)


def cpu_chunked(fun):
    """Wrap ``fun`` (positional array arguments -> pytree of arrays) with the chunked vmap rule."""
    wrapped = jax.custom_batching.custom_vmap(fun)

    @wrapped.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = [a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a))
                for a, b in zip(args, in_batched)]
        vf = jax.vmap(fun)
        chunk = _chunk_size()
        with unrolled():   # wide batches: unrolled Gauss-Jordan steps (solve.py)
            out = _run(vf, args, axis_size, chunk)
        return out, jax.tree.map(lambda _: True, out)

    return wrapped


def _run(vf, args, axis_size: int, chunk: int | None):
    """``vf(*args)`` on the whole batch, or as ``lax.map`` over padded chunks of ``chunk``."""
    if chunk is None or axis_size <= chunk:
        out = vf(*args)
    else:
        n_chunks = -(-axis_size // chunk)
        pad = n_chunks * chunk - axis_size

        def split(a):
            if pad:
                a = jnp.concatenate([a, jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])], axis=0)
            return a.reshape((n_chunks, chunk) + a.shape[1:])

        out = lax.map(lambda xs: vf(*xs), tuple(split(a) for a in args))
        out = jax.tree.map(lambda o: o.reshape((n_chunks * chunk,) + o.shape[2:])[:axis_size], out)
    return out
