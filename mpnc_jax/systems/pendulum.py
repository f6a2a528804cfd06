"""Inverted pendulum on a fixed pivot, torque input.

State ``x = (theta, omega)``: angle from the upright position (rad, positive
either way by symmetry) and angular rate (rad/s). Control: torque deviation
``u`` (N m) from ``u_trim = 0``; commanded torque saturated at ``+-u_limits``.

    theta'' = (g / l) sin(theta) - b / (m l^2) omega + tau / (m l^2)

Truth step: the shared classical RK4 (:func:`mpnc_jax.systems.integrate.rk4`) over ``dt`` with ``n_substeps`` sub-steps, torque held
(zero-order hold). Design model: automatic SDC of the continuous vector field
(:func:`mpnc_jax.control.sdc.auto_sdc`; here it reproduces the textbook
``(g/l) sin(theta)/theta`` factor), discretized by zero-order hold
(:func:`mpnc_jax.linalg.discretize`), ``Phi(x) = expm(A(x) dt)`` as in the paper.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from mpnc_jax import pytree
from mpnc_jax.control.sdc import auto_sdc
from mpnc_jax.linalg.discretize import discretize
from mpnc_jax.systems.base import Plant
from mpnc_jax.systems.integrate import rk4

__all__ = ["Pendulum"]


class Pendulum(Plant):
    """Torque-driven inverted pendulum (SI units). Parameters are pytree leaves."""

    g: jax.Array = pytree.field(default_factory=lambda: jnp.asarray(9.81))     # m/s^2
    length: jax.Array = pytree.field(default_factory=lambda: jnp.asarray(1.0))  # m
    mass: jax.Array = pytree.field(default_factory=lambda: jnp.asarray(1.0))    # kg
    damping: jax.Array = pytree.field(default_factory=lambda: jnp.asarray(0.1))  # N m s
    u_trim: jax.Array = pytree.field(default_factory=lambda: jnp.zeros((1,)))
    u_limits: jax.Array = pytree.field(default_factory=lambda: jnp.full((1,), 15.0))  # N m
    n_state: int = pytree.field(pytree_node=False, default=2)
    n_x: int = pytree.field(pytree_node=False, default=2)
    n_u: int = pytree.field(pytree_node=False, default=1)
    dt: float = pytree.field(pytree_node=False, default=0.02)  # s
    n_substeps: int = pytree.field(pytree_node=False, default=2)
    sdc_nodes: int = pytree.field(pytree_node=False, default=8)

    def vector_field(self, x: jax.Array, u: jax.Array) -> jax.Array:
        """Continuous dynamics ``x' = f(x, u)`` (2,), u the torque deviation (1,), no saturation."""
        theta, omega = x[0], x[1]
        ml2 = self.mass * self.length ** 2
        tau = (self.u_trim + u)[0]
        domega = (self.g / self.length) * jnp.sin(theta) - self.damping / ml2 * omega + tau / ml2
        return jnp.stack([omega, domega])

    def step(self, s: jax.Array, u: jax.Array) -> jax.Array:
        c = self.commanded(u) - self.u_trim
        return rk4(self.vector_field, self.dt, self.n_substeps)(s, c)

    def observe(self, s: jax.Array) -> jax.Array:
        return s

    def continuous_sdc(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Continuous SDC pair ``(A(x) (2, 2), B(x) (2, 1))`` by automatic factorization."""
        return auto_sdc(self.vector_field, self.n_u, self.sdc_nodes)(x)

    def sdc(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Discrete SDC pair: zero-order hold of :meth:`continuous_sdc` over ``dt``."""
        A, B = self.continuous_sdc(x)
        return discretize(A, B, self.dt)
