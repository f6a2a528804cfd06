"""State-dependent Riccati equation (SDRE) gain for any SDC model.

Given an SDC function ``sdc_fn: x -> (A(x), B(x))`` (a discrete pair
``x+ = A(x) x + B(x) u`` or a continuous one ``x' = A(x) x + B(x) u``), the SDRE
gain freezes ``A(x), B(x)`` at the current state and solves the DARE (or CARE):

    K(x) = (R + B'PB)^-1 B'PA   (discrete)        K(x) = R^-1 B'P   (continuous)

The feedback is ``u_sd = -K(x) e`` (ARCHITECTURE.md; the paper's K(x) is ``-K``).
Everything is pure JAX: differentiable in x (through ``sdc_fn`` and the implicit
Riccati VJP), in Q and R; vmappable over states; jittable.

Fallback: where the solve is not certified (no stabilizing solution for the
frozen pair, e.g. an uncontrollable unstable or marginal mode at x), the result
is selected with ``jnp.where`` (so it stays jittable and its gradients stay
NaN-free):

* ``fallback_K is None``: ``K`` and ``P`` are NaN there (the caller sees ``ok``).
* ``fallback_K`` (m, n) given: ``K = fallback_K`` and ``P`` is the cost matrix of
  that gain on the frozen pair, ``P = Acl' P Acl + Q + K'RK`` (Stein) or
  ``Acl'P + P Acl + Q + K'RK = 0`` (Lyapunov), ``Acl = A(x) - B(x) fallback_K``.
  If the fallback does not stabilize the frozen pair either, that cost is
  infinite and ``P = Q`` is returned instead (documented, finite choice: the
  terminal cost degrades to the stage weight). ``ok`` stays False in both cases.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from mpnc_jax import pytree
from mpnc_jax.linalg.lyapunov import solve_lyapunov, solve_stein
from mpnc_jax.linalg.options import DEFAULT_OPTIONS, RiccatiOptions
from mpnc_jax.linalg.riccati import solve_care_certified, solve_dare_certified

__all__ = ["SDREGain", "SDRE", "sdre_gain"]

SDCFn = Callable[[jax.Array], tuple[jax.Array, jax.Array]]


class SDREGain(NamedTuple):
    """SDRE result at one state.

    Attributes:
      K: (m, n) gain, ``u_sd = -K e``.
      P: (n, n) Riccati solution (cost-to-go matrix of the frozen design).
      ok: () bool, True where the Riccati solve was certified (no fallback).
    """

    K: jax.Array
    P: jax.Array
    ok: jax.Array


def _fallback_cost(A, B, Q, R, K, discrete: bool, options: RiccatiOptions = DEFAULT_OPTIONS) -> jax.Array:
    Acl = A - B @ K
    W = Q + K.T @ R @ K
    P = solve_stein(Acl.T, W, options=options) if discrete else solve_lyapunov(Acl.T, W, options=options)
    finite = jnp.all(jnp.isfinite(P))
    return jnp.where(finite, P, Q)


def sdre_gain(sdc_fn: SDCFn, x: jax.Array, Q: jax.Array, R: jax.Array, *,
              discrete: bool = True, fallback_K: jax.Array | None = None,
              options: RiccatiOptions = DEFAULT_OPTIONS) -> SDREGain:
    """SDRE gain at state ``x``.

    Args:
      sdc_fn: ``x (n,) -> (A (n, n), B (n, m))``, the SDC pair.
      x: (n,) state at which the coefficients are frozen.
      Q: (n, n) symmetric state weight. R: (m, m) symmetric PD control weight.
      discrete: static; True: DARE (discrete pair), False: CARE (continuous pair).
      fallback_K: optional (m, n) gain used where the solve is not certified
        (e.g. the LQR gain of the Jacobian at the origin).
      options: static :class:`~mpnc_jax.linalg.RiccatiOptions` of the Riccati solve.

    Returns:
      :class:`SDREGain` ``(K, P, ok)``; see the module docstring for the fallback.
    """
    A, B = sdc_fn(x)
    Q = jnp.asarray(Q)
    R = jnp.asarray(R)
    solve = solve_dare_certified if discrete else solve_care_certified
    sol = solve(A, B, Q, R, options=options)
    if fallback_K is None:
        return SDREGain(sol.K, sol.P, sol.ok)
    fallback_K = jnp.asarray(fallback_K, sol.K.dtype)
    if fallback_K.shape != sol.K.shape:
        raise ValueError(f"sdre_gain: fallback_K must have shape {sol.K.shape}, got {fallback_K.shape}")
    P_fb = _fallback_cost(A, B, Q.astype(sol.P.dtype), R.astype(sol.P.dtype), fallback_K, discrete, options)
    # sol.K / sol.P are NaN where not ok but built with the double-where trick,
    # so the unselected branch has clean zero gradients.
    K = jnp.where(sol.ok, sol.K, fallback_K)
    P = jnp.where(sol.ok, sol.P, P_fb)
    return SDREGain(K, P, sol.ok)


class SDRE(pytree.PyTreeNode):
    """Frozen SDRE design: weights, time domain and optional fallback gain.

    Attributes:
      Q: (n, n) state weight (leaf: differentiable, vmappable).
      R: (m, m) control weight (leaf).
      fallback_K: optional (m, n) gain (leaf) or None.
      discrete: static bool; True for a discrete SDC pair (DARE).
      options: static :class:`~mpnc_jax.linalg.RiccatiOptions` of the Riccati solves.
    """

    Q: jax.Array
    R: jax.Array
    fallback_K: jax.Array | None = None
    discrete: bool = pytree.field(pytree_node=False, default=True)
    options: RiccatiOptions = pytree.field(pytree_node=False, default=DEFAULT_OPTIONS)

    def gain(self, sdc_fn: SDCFn, x: jax.Array) -> SDREGain:
        """:func:`sdre_gain` with this design's settings."""
        return sdre_gain(sdc_fn, x, self.Q, self.R, discrete=self.discrete,
                         fallback_K=self.fallback_K, options=self.options)

    def control(self, sdc_fn: SDCFn, x: jax.Array, e: jax.Array) -> jax.Array:
        """SDRE feedback ``u_sd = -K(x) e`` (m,)."""
        return -self.gain(sdc_fn, x).K @ e
