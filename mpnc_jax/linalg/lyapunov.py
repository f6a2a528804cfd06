"""Stein (discrete Lyapunov) and continuous Lyapunov equations, pure JAX.

* :func:`solve_stein`: ``X = A X A' + Q`` (needs ``rho(A) < 1``), by the
  squared Smith iteration ``Y <- Y + M Y M'``, ``M <- M M`` (Smith 1968): after
  ``k`` steps ``Y = sum_{i < 2^k} A^i Q A'^i``, error ~ ``rho(A)^(2^k)``.
* :func:`solve_lyapunov`: ``A X + X A' + Q = 0`` (needs ``Re eig(A) < 0``), by the
  Cayley map ``F = (A - g I)^-1 (A + g I)``, which turns it into the Stein
  equation ``X = F X F' + 2 g (A - g I)^-1 Q (A - g I)^-T`` with ``rho(F) < 1``.

Both are differentiable: ``solve_stein`` has a ``custom_vjp`` (adjoint Stein
equation in ``A'``), ``solve_lyapunov`` is autodiff through the Cayley map
(``gj_solve``, no LAPACK) plus ``solve_stein``. A solve whose Smith iteration
has not converged within ``maxiter`` squarings (``rho(A) >= 1`` or too close
to 1) returns NaN, never a plausible wrong X.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from mpnc_jax.linalg.batching import cpu_chunked
from mpnc_jax.linalg.solve import gj_solve

__all__ = ["solve_stein", "solve_lyapunov", "SMITH_MAXITER"]

#: Default cap on Smith squarings: 2^50 terms, enough for rho(A) up to ~1 - 3e-14.
SMITH_MAXITER = 50


def _default_tol(dtype) -> float:
    return float(jnp.finfo(dtype).eps)


def _smith(A: jax.Array, Q: jax.Array, maxiter: int) -> tuple[jax.Array, jax.Array]:
    """Squared Smith iteration for ``X = A X A' + Q``. Returns (X, converged)."""
    tol = _default_tol(A.dtype)

    def cond(c):
        k, _, _, inc, nrm = c
        return (k < maxiter) & (inc > tol * nrm) & jnp.isfinite(inc)

    def body(c):
        k, M, Y, _, _ = c
        D = M @ Y @ M.T
        Y = Y + D
        return k + 1, M @ M, Y, jnp.linalg.norm(D), jnp.linalg.norm(Y)

    big = jnp.asarray(jnp.finfo(A.dtype).max, A.dtype)  # 'not yet converged', finite
    init = (jnp.asarray(0), A, Q, big, jnp.linalg.norm(Q))
    _, _, Y, inc, nrm = lax.while_loop(cond, body, init)
    converged = (inc <= tol * nrm) & jnp.isfinite(nrm)
    return Y, converged


@functools.lru_cache(maxsize=None)
def _smith_chunked(maxiter: int):
    """:func:`_smith` at a fixed cap, with the chunked CPU vmap rule (``batching.py``)."""
    return cpu_chunked(functools.partial(_smith, maxiter=maxiter))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _stein(A, Q, maxiter):
    Y, converged = _smith_chunked(maxiter)(A, Q)
    return jnp.where(converged, Y, jnp.nan)


def _stein_fwd(A, Q, maxiter):
    X = _stein(A, Q, maxiter)
    return X, (A, X)


def _stein_bwd(maxiter, res, Xbar):
    A, X = res
    # <Xbar, dX> = <Z, dA X A' + A X dA' + dQ>, with Z = A' Z A + Xbar.
    Z = _stein(A.T, Xbar, maxiter)
    Abar = Z @ A @ X.T + Z.T @ A @ X
    Qbar = Z
    # A failed forward solve (NaN X, selected away by the caller) gets a zero
    # cotangent and must not turn it into NaN: zero the gradient there.
    valid = jnp.all(jnp.isfinite(Z)) & jnp.all(jnp.isfinite(X))
    zero = jnp.zeros_like
    return (jnp.where(valid, Abar, zero(Abar)), jnp.where(valid, Qbar, zero(Qbar)))


_stein.defvjp(_stein_fwd, _stein_bwd)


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


@functools.partial(jax.jit, static_argnames=("maxiter",))
def solve_stein(A: jax.Array, Q: jax.Array, *, maxiter: int = SMITH_MAXITER) -> jax.Array:
    """Solve the Stein (discrete Lyapunov) equation ``X = A X A' + Q``.

    Args:
      A: (n, n), Schur stable (``rho(A) < 1``).
      Q: (n, n) (any; symmetric Q gives symmetric X).
      maxiter: static cap on Smith squarings.

    Returns:
      X (n, n); all NaN where the iteration did not converge. Same convention as
      ``scipy.linalg.solve_discrete_lyapunov(A, Q)``.
    """
    A, Q = _check_square_pair("solve_stein", A, Q)
    return _stein(A, Q, maxiter)


@functools.partial(jax.jit, static_argnames=("maxiter",))
def solve_lyapunov(
    A: jax.Array, Q: jax.Array, *, gamma: jax.Array | float | None = None,
    maxiter: int = SMITH_MAXITER,
) -> jax.Array:
    """Solve the continuous Lyapunov equation ``A X + X A' + Q = 0``.

    Args:
      A: (n, n), Hurwitz (``Re eig(A) < 0``).
      Q: (n, n).
      gamma: Cayley shift > 0 (same units as A, 1/s). Default
        ``||A||_F / sqrt(n)``, an RMS eigenvalue magnitude. Any gamma > 0 is
        exact; it only changes the Smith convergence rate.
      maxiter: static cap on Smith squarings.

    Returns:
      X (n, n), NaN where not converged. Same convention as
      ``scipy.linalg.solve_continuous_lyapunov(A, -Q)``.
    """
    A, Q = _check_square_pair("solve_lyapunov", A, Q)
    n = A.shape[0]
    if gamma is None:
        gamma = jnp.linalg.norm(lax.stop_gradient(A)) / jnp.sqrt(jnp.asarray(n, A.dtype))
        gamma = jnp.where(gamma > 0, gamma, jnp.ones_like(gamma))
    gamma = jnp.asarray(gamma, A.dtype)
    eye = jnp.eye(n, dtype=A.dtype)
    Am = A - gamma * eye
    F = gj_solve(Am, A + gamma * eye, unroll=False)  # one-off solves: small program
    W = gj_solve(Am, Q, unroll=False)                      # (A - gI)^-1 Q
    C = 2.0 * gamma * gj_solve(Am, W.T, unroll=False).T    # 2g (A - gI)^-1 Q (A - gI)^-T
    return _stein(F, C, maxiter)
