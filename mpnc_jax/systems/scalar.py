"""The paper's scalar illustration ``x+ = sin x + x cos(x) u`` (Wan & Bogdanov, eq. 6-7).

Hand SDC: ``Phi(x) = sin(x)/x``, ``Gamma(x) = x cos x``, so that
``Phi(x) x + Gamma(x) u = sin x + x cos(x) u`` exactly. ``sin(x)/x`` is written
with ``jnp.sinc`` (``sinc(t) = sin(pi t)/(pi t)``), which is finite at 0 with a
finite (zero) derivative there.

Note ``Gamma(0) = 0`` while ``Phi(0) = 1``: at the origin the frozen pair has an
uncontrollable mode on the unit circle, so the SDRE solve is (correctly) not
certified there and a fallback gain is needed (see ``mpnc_jax.control.sdre``).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from mpnc_jax import pytree
from mpnc_jax.systems.base import Plant

__all__ = ["ScalarPlant", "scalar_transition"]


def scalar_transition(x: jax.Array, u: jax.Array) -> jax.Array:
    """Unsaturated map ``f(x, u) = sin x + x cos(x) u`` for x (1,), u (1,) -> (1,)."""
    return jnp.sin(x) + x * jnp.cos(x) * u


class ScalarPlant(Plant):
    """Scalar plant; truth state = controller state (n_state = n_x = n_u = 1), dt = 1."""

    u_trim: jax.Array = pytree.field(default_factory=lambda: jnp.zeros((1,)))
    u_limits: jax.Array = pytree.field(default_factory=lambda: jnp.full((1,), 10.0))
    n_state: int = pytree.field(pytree_node=False, default=1)
    n_x: int = pytree.field(pytree_node=False, default=1)
    n_u: int = pytree.field(pytree_node=False, default=1)
    dt: float = pytree.field(pytree_node=False, default=1.0)

    def transition(self, x: jax.Array, u: jax.Array) -> jax.Array:
        """Design map without saturation, ``x+ = f(x, u)`` with u the deviation from trim."""
        return scalar_transition(x, self.u_trim + u)

    def step(self, s: jax.Array, u: jax.Array) -> jax.Array:
        return scalar_transition(s, self.commanded(u))

    def observe(self, s: jax.Array) -> jax.Array:
        return s

    def sdc(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Hand SDC ``(Phi (1, 1), Gamma (1, 1)) = (sin(x)/x, x cos x)``."""
        x0 = x[0]
        Phi = jnp.sinc(x0 / jnp.pi)
        Gamma = x0 * jnp.cos(x0)
        return Phi.reshape(1, 1), Gamma.reshape(1, 1)
