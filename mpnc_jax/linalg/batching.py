"""CPU-friendly batching of small-matrix loops: ``vmap`` in chunks.

Why (measurements: ``benchmarks/RESULTS.md``, "Riccati: why chunks"): a wide
``jit(vmap(solve_dare))`` cost over twice as much per solve as the same solves as
``lax.map`` over vmapped chunks. Above a size threshold XLA:CPU splits every kernel of the batched
doubling loop over its thread pool, and for kernels this small the hand-off
between cores costs more than the split gains; chunks stay under the threshold
and run each kernel on one core, back to back.

:func:`cpu_chunked` gives a function a ``custom_vmap`` rule that does this:
under ``jax.vmap`` with a batch larger than ``chunk`` on the CPU backend, the
batch is padded to a multiple of the chunk (with copies of its first item, so
padding never produces NaN work), run as ``lax.map`` over vmapped chunks, and
sliced back. On other backends (GPU: one wide batch is what it wants), for
batches up to ``chunk``, or with ``chunk=None``, the rule is plain ``vmap``. The
chunk size and the per-item function used inside the rule (e.g. with unrolled
Gauss-Jordan solves) are values given to :func:`cpu_chunked`; callers take them
from their :class:`~mpnc_jax.linalg.RiccatiOptions`.

Results against single (unbatched) solves: the same algorithm, but not
bit-identical. The batched program is fused differently by XLA, and by default
runs unrolled eliminations (the single solve: LAPACK LU with fused products, or the
other ``RiccatiOptions.unbatched`` methods), so the floating-point
operations are associated differently: items of a batch agree with the single
solve to round-off amplified by the problem's conditioning. For the certified
Riccati solvers this is tested (``tests/test_riccati.py``,
``test_batch_matches_single_solves_within_documented_tolerance``): normwise
relative difference of P <= 1e-11 on the c2d/random classes (observed: up to
~1e-12). Within a batch, the chunk an item lands in does not change its result
beyond that either.

``custom_vmap`` functions are not differentiable; use :func:`cpu_chunked` only on
non-differentiated primal computations (here: the primal of ``custom_jvp`` rules
and the inside of linear solves).
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["cpu_chunked"]


def _chunk_size(chunk: int | None) -> int | None:
    if chunk is None or jax.default_backend() != "cpu":
        return None
    return int(chunk)


def cpu_chunked(fun: Callable, *, chunk: int | None, batched_fun: Callable | None = None):
    """Wrap ``fun`` (positional array arguments -> pytree of arrays) with the chunked vmap rule.

    Args:
      fun: the per-item function, used for unbatched calls.
      chunk: static chunk size on CPU (None: plain vmap).
      batched_fun: optional function of the *batched* arguments (leading axis) that
        computes what ``vmap(fun)`` would (e.g. ``vmap`` of a variant with unrolled
        solves, plus steps that only need to run when some item of the chunk needs
        them); default ``vmap(fun)``. It is applied to each chunk.
    """
    wrapped = jax.custom_batching.custom_vmap(fun)
    vf = batched_fun if batched_fun is not None else jax.vmap(fun)

    @wrapped.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = [a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a))
                for a, b in zip(args, in_batched)]
        out = _run(vf, args, axis_size, _chunk_size(chunk))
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
