"""Cart-pole dynamics (SI units) as a plant from a vector field.

State ``x = (p, phi, p_dot, phi_dot)``: cart position (m), pole angle from upright
(rad, positive clockwise seen with the cart moving right), their rates (m/s, rad/s).
Input: horizontal force on the cart ``F`` (N), box ``[-20, 20]`` N. Point mass ``m_p`` at
the end of a massless rod of length ``l``, cart mass ``m_c``, ``D = m_c + m_p sin^2 phi``:

    p''   = [F - m_p sin(phi) (l phi_dot^2 - g cos(phi))] / D
    phi'' = [F cos(phi) - m_p l phi_dot^2 cos(phi) sin(phi) + (m_c + m_p) g sin(phi)] / (l D)

Upright at rest is the trim (``F* = 0``). The plant, its RK4 step (2 sub-steps of
``dt = 0.05`` s) and its SDC design model come from
:func:`mpnc_jax.systems.vector_field.make_plant`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from mpnc_jax import pytree
from mpnc_jax.systems.vector_field import VectorFieldPlant, make_plant

__all__ = ["CartPoleParams", "cartpole_field", "cartpole_plant", "DT", "F_MAX"]

DT = 0.05      # s
F_MAX = 20.0   # N


class CartPoleParams(pytree.PyTreeNode):
    """Physical parameters (leaves): cart mass ``m_c`` (kg), pole mass ``m_p`` (kg), pole
    length ``l`` (m), gravity ``g`` (m/s^2)."""

    m_c: jax.Array = pytree.field(default_factory=lambda: jnp.asarray(1.0))
    m_p: jax.Array = pytree.field(default_factory=lambda: jnp.asarray(0.3))
    l: jax.Array = pytree.field(default_factory=lambda: jnp.asarray(0.5))
    g: jax.Array = pytree.field(default_factory=lambda: jnp.asarray(9.81))


def cartpole_field(x: jax.Array, c: jax.Array, p: CartPoleParams) -> jax.Array:
    """``x_dot (4,)`` for state ``x (4,)`` and absolute force ``c (1,)`` N (module docstring)."""
    _, ph, _, phd = x
    F = c[0]
    s, co = jnp.sin(ph), jnp.cos(ph)
    D = p.m_c + p.m_p * s ** 2
    pdd = (F - p.m_p * s * (p.l * phd ** 2 - p.g * co)) / D
    phdd = (F * co - p.m_p * p.l * phd ** 2 * co * s + (p.m_c + p.m_p) * p.g * s) / (p.l * D)
    return jnp.stack([x[2], phd, pdd, phdd])


def cartpole_plant(params: CartPoleParams | None = None, *, dt: float = DT, substeps: int = 2) -> VectorFieldPlant:
    """The cart-pole model plant (its own truth), trimmed upright at rest."""
    params = CartPoleParams() if params is None else params
    return make_plant(cartpole_field, dt=dt, substeps=substeps, u_limits=[F_MAX], x_trim=jnp.zeros(4),
                      u_trim=jnp.zeros(1), params=params).model
