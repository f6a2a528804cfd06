"""One shared fixed-step integrator: classical Runge-Kutta 4 with a zero-order-hold input.

:func:`rk4` is a higher-order function in the style of trajax's integrators: it
takes a continuous vector field ``f(x, u) -> x_dot`` and returns the discrete map
``step(x, u)`` over one sample ``dt`` (``substeps`` equal RK4 steps of
``h = dt / substeps``, the input ``u`` held constant over the sample). The result
is pure, jittable, vmappable and differentiable in ``x``, ``u`` and anything ``f``
closes over; ``dt`` and ``substeps`` are Python numbers (static).

Accuracy: global error ``O(h^4)`` per unit time, local error ``O(h^5)``
(``tests/test_vector_field.py`` measures the order against an exact solution).
Every plant in the package that integrates a vector field uses this one function
(the pendulum, plants from :mod:`mpnc_jax.systems.vector_field`, the cart-pole).
"""
from __future__ import annotations

from typing import Callable

import jax

__all__ = ["rk4"]


def rk4(f: Callable[[jax.Array, jax.Array], jax.Array], dt: float, substeps: int = 1
        ) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """The RK4 step ``step(x, u) -> x(t + dt)`` of ``x' = f(x, u)`` with ``u`` held over ``dt``.

    Args:
      f: ``(x (n,), u (n_u,)) -> x_dot (n,)``, continuous time (units of x per second).
      dt: sample time (s), a positive Python float.
      substeps: number of equal RK4 steps per sample (static, >= 1).

    Returns:
      ``step(x, u) -> (n,)``. ``ValueError`` for a non-positive ``dt`` or ``substeps``.
    """
    dt = float(dt)
    if not dt > 0.0:
        raise ValueError(f"rk4: dt must be positive, got {dt}")
    if isinstance(substeps, bool) or int(substeps) != substeps or substeps < 1:
        raise ValueError(f"rk4: substeps must be an integer >= 1, got {substeps!r}")
    substeps = int(substeps)
    h = dt / substeps

    def one(x, u):
        k1 = f(x, u)
        k2 = f(x + (0.5 * h) * k1, u)
        k3 = f(x + (0.5 * h) * k2, u)
        k4 = f(x + h * k3, u)
        return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def step(x, u):
        for _ in range(substeps):   # unrolled: substeps is small and static
            x = one(x, u)
        return x

    return step

