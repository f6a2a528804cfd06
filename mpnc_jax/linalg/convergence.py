"""The stopping test of the doubling iterations (SDA, SDA-C, squared Smith).

Both doublings converge quadratically: after ``k`` iterations the error is about
``rho^(2^k)``, so each relative increment ``d_k = ||H_k+1 - H_k|| / ||H_k+1||`` is about the
square of the one before it (up to a constant), and the error left in ``H_k+1`` is about the
*next* increment. Stopping only once an increment is below ``tol`` therefore spends the last
iteration confirming what the one before had already reached (on the helicopter's flight
DAREs: increments ``..., 3.8e-4, 2.2e-8, 7.7e-17``, with the error of the iterate after
the ``2.2e-8`` step already ``9.5e-17``; ``benchmarks/RESULTS.md``, session 17).

:func:`doubling_converged` also stops where the quadratic model, fitted to the last two
increments, predicts the next below ``tol``: ``d_k^3 / d_k-1^2 <= tol``, and only deep in
the quadratic phase (``d_k <= sqrt(tol)``). The iterate it stops at is then accurate to about
``tol``, and every caller still checks its answer independently (the Riccati solvers'
residual and certificate; Newton refinement where the residual is above its threshold).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["doubling_converged", "previous_increment"]


def _relative(inc: jax.Array, nrm: jax.Array) -> jax.Array:
    """``inc / nrm`` (0 where ``nrm`` is 0 and ``inc`` too)."""
    return inc / jnp.maximum(nrm, jnp.finfo(jnp.result_type(nrm)).tiny)


def previous_increment(k: jax.Array, inc: jax.Array, nrm: jax.Array) -> jax.Array:
    """The ``prev`` of :func:`doubling_converged` for the iteration a loop body is about to
    do: the relative increment ``inc / nrm`` of the carried (last) iteration, or 0 at the
    first iteration (``k == 0``), whose carried ``inc`` is the loop's "not yet" placeholder."""
    return jnp.where(k > 0, _relative(inc, nrm), jnp.zeros_like(inc))


def doubling_converged(inc: jax.Array, nrm: jax.Array, prev: jax.Array, tol: float) -> jax.Array:
    """Whether a doubling iteration has converged (module docstring).

    Args:
      inc: () norm of the last increment.
      nrm: () norm of the new iterate.
      prev: () the previous *relative* increment (:func:`previous_increment`), 0 before the
        second iteration (one increment alone predicts nothing).
      tol: static relative tolerance.

    Returns:
      () bool: ``inc <= tol nrm``, or ``d <= sqrt(tol)`` and ``d^3 <= tol prev^2`` with
      ``d = inc / nrm``.
    """
    d = _relative(inc, nrm)
    predicted = (d <= float(np.sqrt(tol))) & (d * d * d <= tol * prev * prev)
    return (inc <= tol * nrm) | predicted
