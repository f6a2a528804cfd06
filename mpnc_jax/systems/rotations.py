"""Rotations shared by plants with 3-2-1 (yaw-pitch-roll) Euler angles."""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["euler321_body_to_world"]


def euler321_body_to_world(psi, theta, phi) -> jax.Array:
    """Direction cosine matrix ``R (3, 3)`` of the 3-2-1 Euler angles (rad).

    ``v_world = R @ v_body`` with ``R = Rz(psi) Ry(theta) Rx(phi)``; for body axes
    x forward, y right, z down the world frame is NED. ``R.T`` maps world to body.
    """
    cps, sps = jnp.cos(psi), jnp.sin(psi)
    cth, sth = jnp.cos(theta), jnp.sin(theta)
    cph, sph = jnp.cos(phi), jnp.sin(phi)
    return jnp.stack([
        jnp.stack([cth * cps, sph * sth * cps - cph * sps, cph * sth * cps + sph * sps]),
        jnp.stack([cth * sps, sph * sth * sps + cph * cps, cph * sth * sps - sph * cps]),
        jnp.stack([-sth, sph * cth, cph * cth]),
    ])
