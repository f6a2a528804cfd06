"""Zero-order-hold discretization and a matrix exponential with no batched LAPACK call.

``jax.scipy.linalg.expm`` solves its Pade system with ``jnp.linalg.solve``
(LAPACK ``getrf`` on CPU), which can deadlock on a 2-thread CPU when vmapped
beside another batched LU (see :mod:`mpnc_jax.linalg.solve`). :func:`expm` here
is the same algorithm family (Higham 2005 scaling and squaring with the
degree-13 Pade approximant). Its Pade system is solved the way the Riccati solvers
solve theirs: an unbatched call uses LAPACK LU (whatever ``RiccatiOptions.unbatched`` of
the default options says; on jax 0.10.2 a looped elimination of the 16 x 16 system took
about 2.8 times as long), and the batching rule of its ``custom_vmap``
(:func:`~mpnc_jax.linalg.batching.cpu_chunked`) runs ``gj_solve`` instead, so a
vmapped program never holds a batched ``getrf``. The
number of squarings is data dependent: the forward pass runs exactly those
squarings in a ``while_loop``; a ``custom_jvp`` gives the Frechet derivative by
the same recurrence over a fixed-length masked loop, so ``grad`` works too.
(Until session 3 the forward pass also ran all ``MAX_SQUARINGS`` = 20 steps
masked with ``jnp.where``: for the helicopter's design model, which needs 3,
17 wasted 16x16 products per SDC evaluation.)
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from mpnc_jax.linalg.batching import cpu_chunked
from mpnc_jax.linalg.options import DEFAULT_OPTIONS
from mpnc_jax.linalg.solve import lu_if_unbatched, small_solve
from mpnc_jax.pytree import is_concrete

__all__ = ["expm", "discretize", "MAX_SQUARINGS"]

#: Default cap on squarings: exact up to ``||A||_1 <= 5.37 * 2**MAX_SQUARINGS``.
MAX_SQUARINGS = 20

_THETA13 = 5.371920351148152
_B13 = (
    64764752532480000.0, 32382376266240000.0, 7771770303897600.0,
    1187353796428800.0, 129060195264000.0, 10559470521600.0, 670442572800.0,
    33522128640.0, 1323241920.0, 40840800.0, 960960.0, 16380.0, 182.0, 1.0,
)


def _pade13(A: jax.Array, unroll=False) -> jax.Array:
    """Degree-13 Pade approximant of ``exp(A)``; ``unroll``: the ``small_solve`` method of
    its linear system (``"lu"`` only in unbatched programs)."""
    b = _B13
    eye = jnp.eye(A.shape[0], dtype=A.dtype)
    A2 = A @ A
    A4 = A2 @ A2
    A6 = A4 @ A2
    U = A @ (A6 @ (b[13] * A6 + b[11] * A4 + b[9] * A2)
             + b[7] * A6 + b[5] * A4 + b[3] * A2 + b[1] * eye)
    V = A6 @ (b[12] * A6 + b[10] * A4 + b[8] * A2) + b[6] * A6 + b[4] * A4 + b[2] * A2 + b[0] * eye
    return small_solve(V - U, V + U, unroll)


def _scaling(A: jax.Array, max_squarings: int) -> jax.Array:
    """Squarings ``s`` (int32) with ``||A / 2^s||_1 <= theta_13``; ``max_squarings + 1`` means too large."""
    norm1 = jnp.max(jnp.sum(jnp.abs(lax.stop_gradient(A)), axis=0))
    s = jnp.ceil(jnp.log2(jnp.maximum(norm1, jnp.finfo(A.dtype).tiny) / _THETA13))
    return jnp.clip(s, 0, max_squarings + 1).astype(jnp.int32)


def _expm_primal(A: jax.Array, max_squarings: int, unroll=False) -> jax.Array:
    """Exactly ``s`` squarings in a ``while_loop`` (no work for the unused ones)."""
    s = _scaling(A, max_squarings)
    R = _pade13(A / (2.0 ** s).astype(A.dtype), unroll)
    _, R = lax.while_loop(lambda c: c[0] < jnp.minimum(s, max_squarings),
                          lambda c: (c[0] + 1, c[1] @ c[1]), (jnp.zeros((), jnp.int32), R))
    return jnp.where(s <= max_squarings, R, jnp.nan)


@functools.lru_cache(maxsize=None)
def _expm_chunked(max_squarings: int):
    """:func:`_expm_primal` at a fixed cap with the chunked CPU vmap rule (``batching.py``):
    unbatched, its Pade solve is LAPACK LU; under ``vmap`` it is ``gj_solve``, traced
    unrolled (about twice as fast in batches; ``benchmarks/RESULTS.md``, session 3)."""
    opts = DEFAULT_OPTIONS

    def single(A):
        # LAPACK LU for any unbatched method: fused 16 x 16 products ran 2x slower than ``dot``
        # here (benchmarks/RESULTS.md, session 16)
        method = opts.solver_for(A.shape[-1], batched=False)
        return _expm_primal(A, max_squarings, unroll=lu_if_unbatched(method))

    def batched(A):
        unroll = opts.unroll_for(A.shape[-1], batched=True)
        return jax.vmap(functools.partial(_expm_primal, max_squarings=max_squarings, unroll=unroll))(A)

    return cpu_chunked(single, chunk=opts.cpu_chunk, batched_fun=batched)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _expm(A: jax.Array, max_squarings: int) -> jax.Array:
    """Primal (never differentiated itself: derivatives come from :func:`_expm_jvp`)."""
    return _expm_chunked(max_squarings)(A)


@_expm.defjvp
def _expm_jvp(max_squarings, primals, tangents):
    """Frechet derivative by the same scaling and squaring: ``(R, L) <- (R R, R L + L R)``.

    A fixed-length ``fori_loop`` (a ``scan``) with ``where`` on the step count, so the
    tangent map is linear in ``dA`` through a loop JAX can transpose (reverse mode);
    only differentiated programs pay for the ``max_squarings`` iterations.
    """
    (A,), (dA,) = primals, tangents
    s = _scaling(A, max_squarings)
    scale = 1.0 / (2.0 ** s).astype(A.dtype)
    R, L = jax.jvp(_pade13, (A * scale,), (dA * scale,))

    def square(i, c):
        R, L = c
        do = i < s
        return jnp.where(do, R @ R, R), jnp.where(do, R @ L + L @ R, L)

    R, L = lax.fori_loop(0, max_squarings, square, (R, L))
    ok = s <= max_squarings
    # NaN by multiplication, not jnp.where: a where's transpose would hand reverse mode
    # a zero (plausible, wrong) cotangent past the cap; a NaN factor transposes to NaN.
    return jnp.where(ok, R, jnp.nan), L * jnp.where(ok, 1.0, jnp.nan).astype(L.dtype)


@functools.partial(jax.jit, static_argnames=("max_squarings",))
def expm(A: jax.Array, *, max_squarings: int = MAX_SQUARINGS) -> jax.Array:
    """Matrix exponential of a square (n, n) matrix (no batched LAPACK call: module docstring).

    Args:
      A: (n, n) real matrix.
      max_squarings: static cap on the scaling exponent; inputs with
        ``||A||_1 > 5.37 * 2**max_squarings`` return NaN (never a silently
        inaccurate value).

    Returns:
      ``exp(A)``, (n, n). Matches ``scipy.linalg.expm`` to ~1e-15 relative in
      float64 on well-scaled inputs.

    Cost: the forward pass does only the ``s`` squarings the input needs (a
    ``while_loop``; under ``vmap`` the batch's largest ``s``). Derivatives
    (``custom_jvp``, so ``jvp``, ``grad`` and ``vjp`` all work) run the Frechet
    recurrence over a fixed ``max_squarings`` steps, masked past ``s``.
    """
    A = jnp.asarray(A)
    if jnp.issubdtype(A.dtype, jnp.complexfloating):
        raise ValueError(f"expm: A must be real, got dtype {A.dtype}")
    if not jnp.issubdtype(A.dtype, jnp.inexact):
        A = A.astype(jnp.result_type(float))
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"expm: A must be square (n, n), got shape {A.shape}")
    if int(max_squarings) < 0:
        raise ValueError(f"expm: max_squarings must be >= 0, got {max_squarings}")
    return _expm(A, int(max_squarings))


def discretize(A: jax.Array, B: jax.Array, dt) -> tuple[jax.Array, jax.Array]:
    """Zero-order-hold discretization of ``x' = A x + B u`` over a step ``dt``.

    Uses Van Loan's augmented exponential
    ``expm([[A, B], [0, 0]] dt) = [[Phi, Gamma], [0, I]]``, so that with ``u``
    held constant over the step ``x[k+1] = Phi x[k] + Gamma u[k]``. ``B`` enters scaled
    by a power of two (:func:`_input_scale`, exact), so that a large input block costs
    the exponential no squarings beyond those ``A dt`` needs.

    Args:
      A: (n, n) continuous-time state matrix (1/s).
      B: (n, m) continuous-time input matrix.
      dt: sample time (s), scalar (may be traced).

    Returns:
      (Phi (n, n), Gamma (n, m)). Same as ``scipy.signal.cont2discrete(...,
      method="zoh")``. Differentiable in A, B and dt; vmappable.
    """
    A = jnp.asarray(A)
    B = jnp.asarray(B)
    dtype = jnp.result_type(A, B, dt)
    if not jnp.issubdtype(dtype, jnp.inexact):
        dtype = jnp.result_type(float)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"discretize: A must be square (n, n), got shape {A.shape}")
    if B.ndim != 2 or B.shape[0] != A.shape[0]:
        raise ValueError(f"discretize: B must be ({A.shape[0]}, m), got shape {B.shape}")
    if jnp.ndim(dt) != 0:
        raise ValueError(f"discretize: dt must be a scalar, got shape {jnp.shape(dt)}")
    if is_concrete(dt) and not float(dt) > 0:
        raise ValueError(f"discretize: dt must be > 0, got {dt}")
    n, m = B.shape
    A, B = A.astype(dtype), B.astype(dtype)
    c = _input_scale(B, dt)
    top = jnp.concatenate([A, c * B], axis=1)
    M = jnp.concatenate([top, jnp.zeros((m, n + m), dtype)], axis=0)
    E = expm(M * jnp.asarray(dt, dtype))
    return E[:n, :n], E[:n, n:] / c


def _input_scale(B: jax.Array, dt) -> jax.Array:
    """A power of two ``c <= 1`` that brings ``||c B dt||_1`` down to at most ``theta_13 / 2``.

    ``[[A, cB], [0, 0]]`` is a diagonal similarity of ``[[A, B], [0, 0]]``, so its exponential
    is ``[[Phi, c Gamma], [0, I]]`` exactly, and dividing by a power of two is exact. The
    scaling-and-squaring then needs only the squarings ``A dt`` itself needs: for the
    helicopter's design model (``dt = 0.097 s``, ``||A dt||_1 ~ 3.4``, ``||B dt||_1 ~ 29``)
    none instead of three. It depends on ``B`` and ``dt`` only (not on ``A``: a version
    that did made the SDRE flight program slower), so a loop over states with a fixed ``B``
    computes it once. Not differentiated.
    """
    dt = lax.stop_gradient(jnp.asarray(dt, B.dtype))
    ratio = jnp.max(jnp.sum(jnp.abs(lax.stop_gradient(B)), axis=0)) * jnp.abs(dt) / (0.5 * _THETA13)
    k = jnp.where(jnp.isfinite(ratio) & (ratio > 1.0), jnp.ceil(jnp.log2(jnp.where(ratio > 1.0, ratio, 1.0))), 0.0)
    # ldexp, not exp2: an exact power of two (exp2 of XLA:CPU is exp(k ln 2), not always exact)
    cap = float(jnp.finfo(B.dtype).maxexp - 2)      # c stays a normal number (float32 too)
    return jnp.ldexp(jnp.ones((), B.dtype), -jnp.minimum(k, cap).astype(jnp.int32))
