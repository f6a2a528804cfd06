"""Stein (discrete Lyapunov) and continuous Lyapunov equations, pure JAX.

* :func:`solve_stein`: ``X = A X A' + Q`` (needs ``rho(A) < 1``), by the
  squared Smith iteration ``Y <- Y + M Y M'``, ``M <- M M`` (Smith 1968): after
  ``k`` steps ``Y = sum_{i < 2^k} A^i Q A'^i``, error ~ ``rho(A)^(2^k)``.
* :func:`solve_lyapunov`: ``A X + X A' + Q = 0`` (needs ``Re eig(A) < 0``), by the
  Cayley map ``F = (A - g I)^-1 (A + g I)``, which turns it into the Stein
  equation ``X = F X F' + 2 g (A - g I)^-1 Q (A - g I)^-T`` with ``rho(F) < 1``.

Derivatives (forward and reverse mode, any order): both are ``jax.custom_jvp``
functions whose tangent is the same equation with a new right-hand side
(Stein: ``dX = A dX A' + dA X A' + A X dA' + dQ``), solved in a
``lax.custom_linear_solve`` whose transpose solve is the adjoint equation (in
``A'``). So ``jvp``, ``jacfwd``, ``grad``, ``jacrev``, ``hessian`` and ``vmap``
of each work; the Smith loop itself is never differentiated. A solve whose
Smith iteration has not converged within ``smith_maxiter`` squarings
(``rho(A) >= 1`` or too close to 1) returns NaN, never a plausible wrong X; its
gradient is then zero where the NaN output is selected away (NaN-safe).

The private helpers :func:`stein_linear` and :func:`lyapunov_linear` (a
differentiable linear solve in the right-hand side and the coefficient) are the
building blocks of the Riccati derivatives (``riccati.py``).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from mpnc_jax.linalg.batching import cpu_chunked
from mpnc_jax.linalg.convergence import doubling_converged, previous_increment
from mpnc_jax.linalg.options import DEFAULT_OPTIONS, RiccatiOptions
from mpnc_jax.linalg.solve import small_solve

__all__ = ["solve_stein", "solve_lyapunov"]


def _default_tol(dtype) -> float:
    return float(jnp.finfo(dtype).eps)


def _smith(A: jax.Array, Q: jax.Array, maxiter: int) -> tuple[jax.Array, jax.Array]:
    """Squared Smith iteration for ``X = A X A' + Q``. Returns (X, converged).

    Stops at relative increment ``eps``, or one step earlier where the quadratic
    convergence predicts the next increment below it
    (:func:`~mpnc_jax.linalg.convergence.doubling_converged`)."""
    tol = _default_tol(A.dtype)

    def cond(c):
        k, _, _, inc, nrm, prev = c
        return (k < maxiter) & ~doubling_converged(inc, nrm, prev, tol) & jnp.isfinite(inc)

    def body(c):
        k, M, Y, inc, nrm, _ = c
        D = M @ Y @ M.T
        prev = previous_increment(k, inc, nrm)
        Y = Y + D
        return k + 1, M @ M, Y, jnp.linalg.norm(D), jnp.linalg.norm(Y), prev

    big = jnp.asarray(jnp.finfo(A.dtype).max, A.dtype)  # 'not yet converged', finite
    zero = jnp.zeros((), A.dtype)
    init = (jnp.asarray(0), A, Q, big, jnp.linalg.norm(Q), zero)
    _, _, Y, inc, nrm, prev = lax.while_loop(cond, body, init)
    converged = doubling_converged(inc, nrm, prev, tol) & jnp.isfinite(nrm)
    return Y, converged


def _smith_nan(A, Q, maxiter):
    Y, converged = _smith(A, Q, maxiter)
    return jnp.where(converged, Y, jnp.nan)


def _cayley(A, Q, gamma, unroll):
    """``F = (A - gI)^-1 (A + gI)``, ``C = 2g (A - gI)^-1 Q (A - gI)^-T``."""
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    Am = A - gamma * eye
    F = small_solve(Am, A + gamma * eye, unroll)
    W = small_solve(Am, Q, unroll)                      # (A - gI)^-1 Q
    C = 2.0 * gamma * small_solve(Am, W.T, unroll).T    # 2g (A - gI)^-1 Q (A - gI)^-T
    return F, C


def default_gamma(A):
    """RMS eigenvalue magnitude ``||A||_F / sqrt(n)`` (1 where A = 0); not differentiated."""
    A = lax.stop_gradient(A)
    g = jnp.linalg.norm(A) / jnp.sqrt(jnp.asarray(A.shape[0], A.dtype))
    return jnp.where(g > 0, g, jnp.ones_like(g))


def balanced_gamma(A, unroll=False):
    """Scale-invariant Cayley shift ``sqrt(||A||_F / ||A^-1||_F)``: a geometric mean of the
    largest and smallest eigenvalue magnitudes, so a spectrum spread over many decades
    keeps a margin ~ sqrt(1 / cond) on both ends. Falls back to :func:`default_gamma`
    where A is singular. Not differentiated."""
    A = lax.stop_gradient(A)
    n = A.shape[0]
    Ainv = small_solve(A, jnp.eye(n, dtype=A.dtype), unroll)
    na, ni = jnp.linalg.norm(A), jnp.linalg.norm(Ainv)
    g = jnp.sqrt(na / ni)
    good = jnp.isfinite(g) & (g > 0) & jnp.isfinite(ni) & (ni > 0)
    return jnp.where(good, g, default_gamma(A))


# --------------------------------------------------------------------------- primal solves


def _stein_primal(opts: RiccatiOptions):
    """(A, Q) -> X (NaN where not converged), with the chunked CPU vmap rule."""
    return cpu_chunked(functools.partial(_smith_nan, maxiter=opts.smith_maxiter), chunk=opts.cpu_chunk)


def _lyap_item(A, Q, gamma, maxiter, unroll):
    F, C = _cayley(A, Q, gamma, unroll)
    return _smith_nan(F, C, maxiter)


def _lyap_primal(opts: RiccatiOptions):
    """(A, Q, gamma) -> X with ``A X + X A' + Q = 0`` (NaN where not converged), chunked."""
    def single(A, Q, g):
        return _lyap_item(A, Q, g, opts.smith_maxiter, opts.solver_for(A.shape[-1], batched=False))

    def batched(A, Q, g):
        unroll = opts.unroll_for(A.shape[-1], batched=True)
        return jax.vmap(functools.partial(_lyap_item, maxiter=opts.smith_maxiter, unroll=unroll))(A, Q, g)

    return cpu_chunked(single, chunk=opts.cpu_chunk, batched_fun=batched)


def stein_linear(F, C, opts: RiccatiOptions = DEFAULT_OPTIONS):
    """Solution Z of ``Z = F Z F' + C`` as a ``custom_linear_solve`` (differentiable in C and F).

    Transpose solve: the adjoint equation ``Z = F' Z F + C``. NaN where Smith does not converge.
    """
    solve = _stein_primal(opts)
    return lax.custom_linear_solve(
        lambda Z: Z - F @ Z @ F.T, C,
        solve=lambda _, b: solve(F, b),
        transpose_solve=lambda _, b: solve(F.T, b))


def lyapunov_linear(A, C, opts: RiccatiOptions = DEFAULT_OPTIONS, gamma=None):
    """Solution Z of ``A Z + Z A' + C = 0`` as a ``custom_linear_solve`` (differentiable in C and A).

    Transpose solve: ``A' Z + Z A + C = 0``. ``gamma``: Cayley shift (default
    :func:`balanced_gamma`; any gamma > 0 is exact). NaN where not converged.
    """
    solve = _lyap_primal(opts)
    g = balanced_gamma(A) if gamma is None else lax.stop_gradient(jnp.asarray(gamma, A.dtype))
    return lax.custom_linear_solve(
        lambda Z: -(A @ Z + Z @ A.T), C,
        solve=lambda _, b: solve(A, b, g),
        transpose_solve=lambda _, b: solve(A.T, b, g))


# --------------------------------------------------------------------------- public, custom_jvp


def _safe(X):
    return jnp.where(jnp.all(jnp.isfinite(X)), X, jnp.zeros_like(X))


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _stein(A, Q, opts):
    return _stein_primal(opts)(A, Q)


@_stein.defjvp
def _stein_jvp(opts, primals, tangents):
    A, Q = primals
    dA, dQ = tangents
    X = _stein(A, Q, opts)
    Xs = _safe(X)          # a failed (NaN) solve: finite coefficients, so zero cotangents stay zero
    C = dA @ Xs @ A.T + A @ Xs @ dA.T + dQ
    return X, stein_linear(A, C, opts)


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def _lyap(A, Q, gamma, opts):
    return _lyap_primal(opts)(A, Q, gamma)


@_lyap.defjvp
def _lyap_jvp(opts, primals, tangents):
    A, Q, gamma = primals
    dA, dQ, _ = tangents
    X = _lyap(A, Q, gamma, opts)
    Xs = _safe(X)
    C = dA @ Xs + Xs @ dA.T + dQ
    return X, lyapunov_linear(A, C, opts, gamma)


def _check_square_pair(name: str, A, Q) -> tuple[jax.Array, jax.Array]:
    A = jnp.asarray(A)
    Q = jnp.asarray(Q)
    dtype = jnp.result_type(A, Q)
    if not jnp.issubdtype(dtype, jnp.inexact):
        dtype = jnp.result_type(float)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"{name}: A must be square (n, n), got shape {A.shape}")
    if Q.shape != A.shape:
        raise ValueError(f"{name}: Q must have A's shape {A.shape}, got {Q.shape}")
    return A.astype(dtype), Q.astype(dtype)


def _with_maxiter(options: RiccatiOptions, maxiter: int | None) -> RiccatiOptions:
    return options if maxiter is None else options.replace(smith_maxiter=int(maxiter))


@functools.partial(jax.jit, static_argnames=("maxiter", "options"))
def solve_stein(A: jax.Array, Q: jax.Array, *, maxiter: int | None = None,
                options: RiccatiOptions = DEFAULT_OPTIONS) -> jax.Array:
    """Solve the Stein (discrete Lyapunov) equation ``X = A X A' + Q``.

    Args:
      A: (n, n), Schur stable (``rho(A) < 1``).
      Q: (n, n) (any; symmetric Q gives symmetric X).
      maxiter: static cap on Smith squarings (default ``options.smith_maxiter``).
      options: static :class:`~mpnc_jax.linalg.RiccatiOptions`.

    Returns:
      X (n, n); all NaN where the iteration did not converge. Same convention as
      ``scipy.linalg.solve_discrete_lyapunov(A, Q)``. Differentiable (any order).
    """
    A, Q = _check_square_pair("solve_stein", A, Q)
    return _stein(A, Q, _with_maxiter(options, maxiter))


@functools.partial(jax.jit, static_argnames=("maxiter", "options"))
def solve_lyapunov(
    A: jax.Array, Q: jax.Array, *, gamma: jax.Array | float | None = None,
    maxiter: int | None = None, options: RiccatiOptions = DEFAULT_OPTIONS,
) -> jax.Array:
    """Solve the continuous Lyapunov equation ``A X + X A' + Q = 0``.

    Args:
      A: (n, n), Hurwitz (``Re eig(A) < 0``).
      Q: (n, n).
      gamma: Cayley shift > 0 (same units as A, 1/s). Default
        ``||A||_F / sqrt(n)``, an RMS eigenvalue magnitude. Any gamma > 0 is
        exact; it only changes the Smith convergence rate. Not differentiated.
      maxiter: static cap on Smith squarings (default ``options.smith_maxiter``).
      options: static :class:`~mpnc_jax.linalg.RiccatiOptions`.

    Returns:
      X (n, n), NaN where not converged. Same convention as
      ``scipy.linalg.solve_continuous_lyapunov(A, -Q)``. Differentiable (any order).
    """
    A, Q = _check_square_pair("solve_lyapunov", A, Q)
    g = default_gamma(A) if gamma is None else lax.stop_gradient(jnp.asarray(gamma, A.dtype))
    return _lyap(A, Q, g, _with_maxiter(options, maxiter))
