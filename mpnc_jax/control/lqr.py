"""Infinite-horizon LQR in python-control's convention ``u = -K x``.

``dlqr``/``lqr`` return ``(K, P, closed_loop_eigs)`` like ``control.dlqr`` /
``control.lqr``. ``K`` and ``P`` come from the certified pure-JAX Riccati solvers
(differentiable, vmappable, NaN where no certified stabilizing solution exists:
check with :func:`mpnc_jax.solve_dare_certified` when you need the status).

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
from jax import lax

from mpnc_jax.linalg.riccati import solve_care_certified, solve_dare_certified

__all__ = ["dlqr", "lqr"]


def _eigs(A, B, K) -> jax.Array:
    Acl = lax.stop_gradient(jnp.asarray(A) - jnp.asarray(B) @ K)
    ok = jnp.all(jnp.isfinite(Acl))
    # eigvals of a NaN matrix is backend dependent: feed zeros, then mask.
    E = jnp.linalg.eigvals(jnp.where(ok, Acl, jnp.zeros_like(Acl)))
    return jnp.where(ok, E, jnp.nan)


def dlqr(A, B, Q, R) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Discrete-time LQR for ``x[k+1] = A x[k] + B u[k]``, cost ``sum x'Qx + u'Ru``.

    Args:
      A: (n, n); B: (n, m); Q: (n, n) symmetric PSD; R: (m, m) symmetric PD.

    Returns:
      ``K`` (m, n) with ``u = -K x``, ``K = (R + B'PB)^-1 B'PA``; ``P`` (n, n) the
      stabilizing DARE solution; ``E`` (n,) complex eigenvalues of ``A - BK``
      (all inside the unit circle). NaN where the solve is not certified.
    """
    sol = solve_dare_certified(A, B, Q, R)
    return sol.K, sol.P, _eigs(A, B, sol.K)


def lqr(A, B, Q, R) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Continuous-time LQR for ``x' = A x + B u``, cost ``int x'Qx + u'Ru dt``.

    Args:
      A: (n, n) (1/s); B: (n, m); Q: (n, n) symmetric PSD; R: (m, m) symmetric PD.

    Returns:
      ``K`` (m, n) with ``u = -K x``, ``K = R^-1 B'P``; ``P`` (n, n) the stabilizing
      CARE solution; ``E`` (n,) complex eigenvalues of ``A - BK`` (Re < 0). NaN
      where the solve is not certified.
    """
    sol = solve_care_certified(A, B, Q, R)
    return sol.K, sol.P, _eigs(A, B, sol.K)
