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
is selected (``lax.cond``: the fallback's cost is computed only where the solve
failed; under ``vmap`` a select of both), so it stays jittable and its gradients
stay NaN-free:

* ``fallback_K is None``: ``K`` and ``P`` are NaN there (the caller sees ``ok``).
* ``fallback_K`` (m, n) given: ``K = fallback_K`` and ``P`` is the cost matrix of
  that gain on the frozen pair, ``P = Acl' P Acl + Q + K'RK`` (Stein) or
  ``Acl'P + P Acl + Q + K'RK = 0`` (Lyapunov), ``Acl = A(x) - B(x) fallback_K``.
  If the fallback does not stabilize the frozen pair either, that cost is
  infinite and ``P = Q`` is returned instead (documented, finite choice: the
  terminal cost degrades to the stage weight). ``ok`` stays False in both cases.

Weights checked once: an :class:`SDRE` built from concrete weights records whether
``Q > 0`` and ``R > 0`` (``weights_definite``). With such weights the doubling
converges wherever a stabilizing solution exists, so the Riccati solver's Newton
fallback (which rescues indefinite or singular weights only) is left out of the
compiled program: the same gains, smaller programs (``benchmarks/RESULTS.md``).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mpnc_jax import pytree
from mpnc_jax.linalg.lyapunov import solve_lyapunov, solve_stein
from mpnc_jax.linalg.options import DEFAULT_OPTIONS, RiccatiOptions
from mpnc_jax.linalg.riccati import solve_care_certified, solve_dare_certified

__all__ = ["SDREGain", "SDRE", "definite_weights", "sdre_gain"]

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
    # sol.K / sol.P are NaN where not ok but built with the double-where trick,
    # so the unselected branch has clean zero gradients. The fallback's cost (a Stein /
    # Lyapunov solve) runs only where the solve failed.
    K = jnp.where(sol.ok, sol.K, fallback_K)
    P = lax.cond(sol.ok, lambda: sol.P,
                 lambda: _fallback_cost(A, B, Q.astype(sol.P.dtype), R.astype(sol.P.dtype), fallback_K, discrete,
                                        options))
    return SDREGain(K, P, sol.ok)


def definite_weights(Q, R) -> bool:
    """True when ``Q`` (n, n) and ``R`` (m, m) are concrete, finite, and their symmetric parts
    are positive definite (eigenvalues above ``n eps`` times the norm); False for traced
    values, other shapes, or semidefinite / indefinite weights."""
    if not pytree.is_concrete(Q, R):
        return False
    for W in (Q, R):
        W = np.asarray(W, dtype=float)
        if W.ndim != 2 or W.shape[0] != W.shape[1] or W.shape[0] == 0 or not np.all(np.isfinite(W)):
            return False
        Ws = 0.5 * (W + W.T)
        lam = np.linalg.eigvalsh(Ws)
        if not lam[0] > Ws.shape[0] * np.finfo(float).eps * np.abs(lam).max():
            return False
    return True


class SDRE(pytree.PyTreeNode):
    """Frozen SDRE design: weights, time domain and optional fallback gain.

    Attributes:
      Q: (n, n) state weight (leaf: differentiable, vmappable).
      R: (m, m) control weight (leaf).
      fallback_K: optional (m, n) gain (leaf) or None.
      discrete: static bool; True for a discrete SDC pair (DARE).
      options: static :class:`~mpnc_jax.linalg.RiccatiOptions` of the Riccati solves.
      weights_definite: static, computed at construction and by ``replace`` (not an
        argument): :func:`definite_weights` of ``Q, R``. Where True the solves run with
        ``options.fallback_newton = 0`` (see :attr:`solve_options`). A ``jax.tree.map``
        that swaps the weight leaves keeps the flag: change weights with ``replace``.
    """

    Q: jax.Array
    R: jax.Array
    fallback_K: jax.Array | None = None
    discrete: bool = pytree.field(pytree_node=False, default=True)
    options: RiccatiOptions = pytree.field(pytree_node=False, default=DEFAULT_OPTIONS)
    weights_definite: bool = pytree.field(pytree_node=False, default=False, init=False)

    def __post_init__(self):
        object.__setattr__(self, "weights_definite", definite_weights(self.Q, self.R))

    @property
    def solve_options(self) -> RiccatiOptions:
        """The options the solves use: ``options``, without the Newton fallback where the
        weights are definite (the doubling cannot break down there: ``G = B R^-1 B'`` and
        ``H = Q`` stay semidefinite, and with ``Q > 0`` both the primal and the dual
        stabilizing solutions exist wherever the frozen pair is stabilizable)."""
        return self.options.replace(fallback_newton=0) if self.weights_definite else self.options

    def gain(self, sdc_fn: SDCFn, x: jax.Array) -> SDREGain:
        """:func:`sdre_gain` with this design's settings."""
        return sdre_gain(sdc_fn, x, self.Q, self.R, discrete=self.discrete,
                         fallback_K=self.fallback_K, options=self.solve_options)

    def control(self, sdc_fn: SDCFn, x: jax.Array, e: jax.Array) -> jax.Array:
        """SDRE feedback ``u_sd = -K(x) e`` (m,)."""
        return -self.gain(sdc_fn, x).K @ e
