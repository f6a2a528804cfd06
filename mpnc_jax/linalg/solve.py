"""Pure-``jnp`` dense linear solves (Gauss-Jordan with partial pivoting).

Why not ``jnp.linalg.solve``: on CPU it lowers to a LAPACK ``getrf`` custom
call, and jaxlib 0.10.2 on a 2-thread CPU deadlocks (0% CPU, forever) in
vmapped programs holding two independent batched ``getrf`` calls (starvation of
the intra-op pool; see ``shared/reference/riccati.md`` section 3.5). These
routines use only gathers, outer products and elementwise ops, so they vmap,
jit, differentiate (ordinary autodiff through the elimination; the pivot
choice is piecewise constant) and run on any backend.

:func:`small_solve` picks between these and LAPACK LU by a static method: the Riccati
solvers use LU only in unbatched programs (``RiccatiOptions.unbatched``), where it
replaces ``n`` loop iterations of small kernels by three library calls. There,
:func:`small_matmul` (method ``FUSED`` or ``UNROLLED``) also writes small products as
broadcast multiply-reduce, which XLA fuses instead of making one library call each.

They are meant for the small systems of control work (n up to a few dozen).
Cost is O(n^2 (n + k)). The elimination is either a ``lax.fori_loop`` over one
step (compact: the default) or unrolled in Python (``n`` copies of the step),
chosen by the static ``unroll`` argument. Unrolling pays only in wide vmapped
batches, while in unbatched programs it costs compile time for little or no run
time (``benchmarks/RESULTS.md``, "Compile time"). The Riccati and Stein
solvers pass ``unroll`` from their :class:`~mpnc_jax.linalg.RiccatiOptions`
(``unroll=None`` there: unrolled inside chunked vmapped batches only).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["gj_solve", "gj_inv", "UNROLL_MAX"]

#: ``method`` value of :func:`small_solve` for a LAPACK LU solve (unbatched programs only).
LU = "lu"
#: ``method`` values for unbatched programs of small matrices. Both write every product of
#: :func:`small_matmul` as a broadcast multiply-reduce, so that XLA fuses chains of them
#: into a few loop kernels instead of one library call per product. ``FUSED`` solves by
#: LAPACK LU (as ``LU``); ``UNROLLED`` by the unrolled elimination, which XLA fuses too
#: (faster to run, more to compile).
FUSED = "fused"
UNROLLED = "unrolled"
#: The methods for unbatched programs only (never under ``vmap``).
UNBATCHED = (LU, FUSED, UNROLLED)

from mpnc_jax.linalg.options import UNROLL_MAX  # noqa: E402  (re-exported)


def _gj_step(j, M: jax.Array, fused: bool = False) -> jax.Array:
    """One Gauss-Jordan step on the augmented matrix ``M = [A | B]`` (n, n + k).

    ``j`` is a Python int (unrolled) or a traced int (fori_loop): both use the
    same code. The row swap is done with one-hot vectors and outer products
    rather than a gather, which is ~25% faster in vmapped batches on CPU.
    """
    n = M.shape[0]
    rows = jnp.arange(n)
    col = M[:, j]
    # Partial pivoting: the largest |entry| at or below the diagonal.
    cand = jnp.where(rows >= j, jnp.abs(col), -jnp.ones_like(col))
    p = jnp.argmax(cand)
    e_p = (rows == p).astype(M.dtype)
    e_j = (rows == j).astype(M.dtype)
    # (n + k,); fused: a multiply-reduce, which XLA fuses with the step (unbatched programs)
    row_p = jnp.sum(e_p[:, None] * M, axis=0) if fused else e_p @ M
    M = M + jnp.outer(e_j - e_p, row_p - M[j])        # swap rows j and p
    pivot_row = row_p / row_p[j]
    # Eliminate column j from every other row, then put the scaled pivot row back.
    M = M - jnp.outer(M[:, j], pivot_row)
    return M.at[j].set(pivot_row)


def gj_solve(A: jax.Array, B: jax.Array, *, unroll: bool = False) -> jax.Array:
    """Solve ``A X = B`` by Gauss-Jordan elimination with partial pivoting.

    Args:
      A: (n, n) nonsingular matrix.
      B: (n, k) or (n,) right-hand side.
      unroll: static. True: unroll the n elimination steps (fastest in wide vmapped
        batches, largest program); False (default): a ``lax.fori_loop`` (small program).

    Returns:
      X with the shape of ``B``. A singular ``A`` gives inf/NaN entries (no
      exception: the function is traceable); callers check finiteness.

    Works under ``jit``, ``vmap`` and ``grad``; no LAPACK call.
    """
    return _gj_solve(jnp.asarray(A), B, unroll=bool(unroll))


@functools.partial(jax.jit, static_argnames=("unroll", "fused"))
def _gj_solve(A: jax.Array, B: jax.Array, *, unroll: bool, fused: bool = False) -> jax.Array:
    A = jnp.asarray(A)
    B = jnp.asarray(B)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"gj_solve: A must be square (n, n), got shape {A.shape}")
    n = A.shape[0]
    vector = B.ndim == 1
    if B.ndim not in (1, 2) or B.shape[0] != n:
        raise ValueError(f"gj_solve: B must be ({n},) or ({n}, k), got shape {B.shape}")
    dtype = jnp.result_type(A, B)
    B2 = B[:, None] if vector else B
    M = jnp.concatenate([A.astype(dtype), B2.astype(dtype)], axis=1)
    if unroll:
        for j in range(n):
            M = _gj_step(j, M, fused)
    else:
        M = lax.fori_loop(0, n, _gj_step, M)
    X = M[:, n:]
    return X[:, 0] if vector else X


def gj_inv(A: jax.Array) -> jax.Array:
    """Inverse of a nonsingular (n, n) matrix by :func:`gj_solve` (no LAPACK)."""
    A = jnp.asarray(A)
    return gj_solve(A, jnp.eye(A.shape[0], dtype=A.dtype))


def small_solve(A: jax.Array, B: jax.Array, method) -> jax.Array:
    """Solve ``A X = B`` ((n, n), (n, k) or (n,)) by the static ``method``.

    ``method`` is ``LU`` (``"lu"``: ``jnp.linalg.solve``, a LAPACK ``getrf`` + ``getrs``
    on CPU), ``FUSED`` (the same LU solve; the method name tells :func:`small_matmul` to
    fuse), ``UNROLLED`` (the unrolled elimination with its row pick written as a
    multiply-reduce, fused by XLA) or a bool, the ``unroll`` argument of :func:`gj_solve`
    (pure ``jnp``).

    ``LU``, ``FUSED`` and ``UNROLLED`` are for *unbatched* programs only: they are what the
    per-item (single-solve) function of a :func:`~mpnc_jax.linalg.batching.cpu_chunked` rule uses, which never
    runs under ``vmap`` (the rule replaces it by the batched function, whose solves are
    Gauss-Jordan): vmapped programs must not hold batched ``getrf`` calls (the 2-thread
    CPU deadlock of the module docstring). In an unbatched program one LU is 3 LAPACK
    calls where the looped elimination is ``n`` loop iterations of several small
    kernels each (``benchmarks/RESULTS.md``, "Riccati speed (issue 14, item 5)").
    """
    if isinstance(method, str):
        if method == UNROLLED:
            return _gj_solve(jnp.asarray(A), B, unroll=True, fused=True)
        if method not in (LU, FUSED):
            raise ValueError(f"small_solve: unknown method {method!r}")
        return jnp.linalg.solve(A, B)
    return gj_solve(A, B, unroll=bool(method))


def lu_if_unbatched(method):
    """``LU`` where ``method`` is one of the unbatched methods (``UNBATCHED``), else ``method``
    unchanged: the method of a solve that is done only a few times per program (a gain, a
    Pade system), for which LU's three library calls beat an unrolled elimination and the
    fused products of ``FUSED``/``UNROLLED`` buy nothing."""
    return LU if method in UNBATCHED else method


def small_matmul(X: jax.Array, Y: jax.Array, method) -> jax.Array:
    """``X @ Y`` of 2-D ``X`` (n, k) and ``Y`` (k, p) by the static ``method`` of :func:`small_solve`.

    ``FUSED`` or ``UNROLLED`` (unbatched programs of small matrices only): ``sum_k X[:, k, None] * Y[None, k, :]``,
    a broadcast multiply-reduce that XLA fuses with its neighbours. For 12 x 12 matrices
    in a single solve a chain of six such products ran 3-3.5x faster than six ``dot``
    calls, each of which is one library call of ~0.6-0.8 us on the 2-core CPU
    (``benchmarks/RESULTS.md``, session 16). It is O(n k p) memory inside the fusion and
    slow when vmapped (a batched ``dot`` is faster there), so batched programs, and every
    other method, use ``X @ Y``. Results differ from ``X @ Y`` at round-off (summation order).
    """
    if method in (FUSED, UNROLLED):
        return jnp.sum(X[:, :, None] * Y[None, :, :], axis=1)
    return X @ Y
