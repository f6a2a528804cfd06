"""Infinite-horizon LQR in python-control's convention ``u = -K x``.

``dlqr``/``lqr`` return ``(K, P, closed_loop_eigs)`` like ``control.dlqr`` /
``control.lqr``, with python-control's arguments: ``(A, B, Q, R=None, N=None)``,
``R`` defaulting to the identity and ``N`` (n, m) the cross weight of the cost
``x'Qx + 2x'Nu + u'Ru`` (``S`` in scipy's Riccati solvers). ``K`` and ``P`` come
from the certified pure-JAX Riccati solvers (differentiable in every argument,
any order; vmappable).

Failure: called eagerly (concrete arrays), a solve that is not certified (the
pair is not stabilizable, or the weights not detectable, or the closed loop is
numerically marginal) raises :class:`~mpnc_jax.linalg.RiccatiError` (a
``ValueError`` / ``numpy.linalg.LinAlgError``), as python-control raises.
Under ``jit``/``vmap`` ``K``, ``P`` and the eigenvalues are NaN instead (check
with :func:`mpnc_jax.solve_dare_certified` when you need the status ``ok``).

Closed-loop eigenvalues: computed by ``jnp.linalg.eigvals`` (LAPACK ``geev``) on
``stop_gradient(A - B K)``; they carry no gradient. JAX implements
``eigvals`` on the CPU backend (GPU support depends on the JAX build), so the
eigenvalues are for inspection: differentiable or vmapped hot paths (SDRE,
MPNC rollouts) should call ``solve_dare_certified`` / ``solve_care_certified``,
which return ``K``, ``P`` and an eig-free spectral radius.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mpnc_jax.linalg.options import DEFAULT_OPTIONS, RiccatiOptions
from mpnc_jax.linalg.riccati import RiccatiError, solve_care_certified, solve_dare_certified
from mpnc_jax.pytree import is_concrete

__all__ = ["dlqr", "lqr"]


def _eigs(A, B, K) -> jax.Array:
    Acl = lax.stop_gradient(jnp.asarray(A) - jnp.asarray(B) @ K)
    ok = jnp.all(jnp.isfinite(Acl))
    # eigvals of a NaN matrix is backend dependent: feed zeros, then mask.
    E = jnp.linalg.eigvals(jnp.where(ok, Acl, jnp.zeros_like(Acl)))
    return jnp.where(ok, E, jnp.nan)


def _default_R(B, R):
    if R is not None:
        return R
    B = jnp.asarray(B)
    m = B.shape[1] if B.ndim == 2 else 1
    dtype = B.dtype if jnp.issubdtype(B.dtype, jnp.floating) else jnp.result_type(float)
    return jnp.eye(m, dtype=dtype)


def _check(name: str, sol) -> None:
    ok = sol.ok
    if not is_concrete(ok):
        return
    if not bool(np.all(np.asarray(ok))):
        raise RiccatiError(
            f"{name}: no certified stabilizing solution: the pair (A, B) may not be stabilizable, "
            "(Q, A) not detectable, or the closed loop numerically marginal "
            f"(residual {float(np.max(np.asarray(sol.residual))):.3g}, "
            f"closed-loop spectral radius estimate {float(np.max(np.asarray(sol.spectral_radius))):.6g}). "
            "Under jit/vmap the result is NaN instead.")


def dlqr(A, B, Q, R=None, N=None, *, options: RiccatiOptions = DEFAULT_OPTIONS
         ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Discrete-time LQR for ``x[k+1] = A x[k] + B u[k]``, cost ``sum x'Qx + 2x'Nu + u'Ru``.

    Args:
      A: (n, n); B: (n, m); Q: (n, n) symmetric; R: (m, m) symmetric PSD (default
      identity; scalar accepted); N: optional (n, m) cross weight (5th positional
      argument as in python-control, default 0); options: static
      :class:`~mpnc_jax.linalg.RiccatiOptions`.

    Returns:
      ``K`` (m, n) with ``u = -K x``, ``K = (R + B'PB)^-1 (B'PA + N')``; ``P`` (n, n) the
      stabilizing DARE solution; ``E`` (n,) complex eigenvalues of ``A - BK``
      (all inside the unit circle).

    Raises:
      RiccatiError: called eagerly, where no certified stabilizing solution exists
      (jitted: NaN instead).
    """
    sol = solve_dare_certified(A, B, Q, _default_R(B, R), S=N, options=options)
    _check("dlqr", sol)
    return sol.K, sol.P, _eigs(A, B, sol.K)


def lqr(A, B, Q, R=None, N=None, *, options: RiccatiOptions = DEFAULT_OPTIONS
        ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Continuous-time LQR for ``x' = A x + B u``, cost ``int x'Qx + 2x'Nu + u'Ru dt``.

    Args:
      A: (n, n) (1/s); B: (n, m); Q: (n, n) symmetric; R: (m, m) symmetric PD (default
      identity; scalar accepted); N: optional (n, m) cross weight (default 0);
      options: static :class:`~mpnc_jax.linalg.RiccatiOptions`.

    Returns:
      ``K`` (m, n) with ``u = -K x``, ``K = R^-1 (B'P + N')``; ``P`` (n, n) the stabilizing
      CARE solution; ``E`` (n,) complex eigenvalues of ``A - BK`` (Re < 0).

    Raises:
      RiccatiError: called eagerly, where no certified stabilizing solution exists
      (jitted: NaN instead).
    """
    sol = solve_care_certified(A, B, Q, _default_R(B, R), S=N, options=options)
    _check("lqr", sol)
    return sol.K, sol.P, _eigs(A, B, sol.K)
