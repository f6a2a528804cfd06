"""Automatic state-dependent-coefficient (SDC) factorization.

For a C^1 map ``f`` with ``f(0) = 0`` the fundamental theorem of calculus along
the ray ``s -> s x`` gives an *exact* factorization

    f(x) = [ integral_0^1 J_f(s x) ds ] x =: A(x) x,

continuous in x with ``A(0) = J_f(0)`` (riccati.md section 4). The integral is
evaluated by Gauss-Legendre quadrature on [0, 1] with ``n_nodes`` nodes and
``jax.jacfwd`` vmapped over the nodes: exact for polynomial f of degree
<= 2 n_nodes; for analytic f the error decays exponentially in ``n_nodes`` but
grows with ``|x|`` (8 nodes: ~1e-14 for a pendulum over |theta| <= pi).

How the control enters (two choices, both provided):

* :func:`auto_sdc` (the SDRE design choice): ``A(x) = int_0^1 f_x(s x, 0) ds``
  and ``B(x) = f_u(x, 0)``. Then ``A(x) x + B(x) u = f(x, u)`` exactly for
  control-affine ``f(x, u) = f0(x) + g(x) u`` (up to quadrature), and (A, B)
  depend on x only, as SDRE needs. For non-affine f it is the first-order
  expansion in u.
* :func:`auto_sdc_joint`: the line integral over the joint ray
  ``s -> (s x, s u)``: ``A(x, u) = int f_x(s x, s u) ds``,
  ``B(x, u) = int f_u(s x, s u) ds``; exact for any C^1 f with
  ``f(0, 0) = 0``, but the coefficients depend on u.

SDC factorizations are not unique for n >= 2; this is one member of the family
and does not by itself guarantee pointwise stabilizability.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["auto_sdc", "auto_sdc_joint", "sdc_matrix", "gauss_legendre_01"]


def gauss_legendre_01(n_nodes: int, dtype=None) -> tuple[jax.Array, jax.Array]:
    """Gauss-Legendre nodes and weights on [0, 1] (weights sum to 1)."""
    if n_nodes < 1:
        raise ValueError(f"n_nodes must be >= 1, got {n_nodes}")
    t, w = np.polynomial.legendre.leggauss(int(n_nodes))
    dtype = dtype or jnp.result_type(float)
    return jnp.asarray(0.5 * (t + 1.0), dtype), jnp.asarray(0.5 * w, dtype)


def sdc_matrix(g: Callable[[jax.Array], jax.Array], x: jax.Array, n_nodes: int = 8) -> jax.Array:
    """``A(x) = int_0^1 J_g(s x) ds`` for ``g: R^n -> R^p`` with ``g(0) = 0``; (p, n).

    ``A(x) @ x == g(x)`` up to quadrature error. Differentiable in x, vmappable.
    """
    x = jnp.asarray(x)
    s, w = gauss_legendre_01(n_nodes, x.dtype if jnp.issubdtype(x.dtype, jnp.inexact) else None)
    J = jax.vmap(jax.jacfwd(g))(s[:, None] * x[None, :])  # (n_nodes, p, n)
    return jnp.tensordot(w, J, axes=1)


def auto_sdc(f: Callable[[jax.Array, jax.Array], jax.Array], n_u: int, n_nodes: int = 8
             ) -> Callable[[jax.Array], tuple[jax.Array, jax.Array]]:
    """SDC pair of ``f(x, u)`` (with ``f(0, 0) = 0``) for SDRE design.

    Args:
      f: ``(x (n,), u (n_u,)) -> (n,)``; continuous ``x' = f`` or discrete
        ``x+ = f`` alike (the factorization does not care).
      n_u: number of controls.
      n_nodes: Gauss-Legendre nodes (static).

    Returns:
      ``sdc(x) -> (A (n, n), B (n, n_u))`` with ``A(x) = int_0^1 f_x(s x, 0) ds``
      and ``B(x) = f_u(x, 0)``: ``A(x) x + B(x) u == f(x, u)`` for control-affine
      f. Differentiable in x; vmappable.
    """

    def sdc(x):
        x = jnp.asarray(x)
        u0 = jnp.zeros((n_u,), x.dtype)
        A = sdc_matrix(lambda z: f(z, u0), x, n_nodes)
        B = jax.jacfwd(f, argnums=1)(x, u0)
        return A, B

    return sdc


def auto_sdc_joint(f: Callable[[jax.Array, jax.Array], jax.Array], n_nodes: int = 8
                   ) -> Callable[[jax.Array, jax.Array], tuple[jax.Array, jax.Array]]:
    """Joint-ray SDC of any C^1 ``f(x, u)`` with ``f(0, 0) = 0``.

    Returns ``sdc(x, u) -> (A (n, n), B (n, n_u))`` with
    ``A x + B u == f(x, u)`` up to quadrature (the coefficients depend on u).
    """

    def sdc(x, u):
        x = jnp.asarray(x)
        u = jnp.asarray(u)
        n = x.shape[0]
        z = jnp.concatenate([x, u.astype(x.dtype)])
        M = sdc_matrix(lambda zz: f(zz[:n], zz[n:]), z, n_nodes)
        return M[:, :n], M[:, n:]

    return sdc
