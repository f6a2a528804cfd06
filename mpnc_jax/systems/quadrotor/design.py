"""The quadrotor's SDC design model: a rigid body with thrust and torque inputs, no motor lag.

Controller state (12), the first 12 truth states (ARCHITECTURE.md, quadrotor)::

    x = (x, y, z, vx, vy, vz, phi, theta, psi, p, q, r)
        NED position m, NED velocity m/s, 3-2-1 Euler angles rad, body rates rad/s

Controls: deviations ``u = (dT, tau_x, tau_y, tau_z)`` (N, N m) from the hover trim
``(m g, 0, 0, 0)``.

Continuous design model (``f(x, u) = A(x) x + B(x) u``)::

    (x, y, z)' = v
    v'         = g (e3 - R e3) - R D R' v - (dT / m) R e3          R = R_nb(phi, theta, psi)
    eta'       = W(phi, theta) w
    w'         = -J^-1 (w x J w) + J^-1 tau

The trim thrust ``m g`` is folded into the drift, so ``x = 0`` (any position, level,
at rest) is an equilibrium with ``u = 0``. ``D = (4 Omega_hover / m) diag(k_drag)``:
the truth model's rotor drag with the rotors at hover speed. No motor lag (the rotors
are taken to deliver the commanded wrench at once) and no rotor clipping.

SDC factorization (exact: ``A(x) x == drift(x)`` to rounding; ``sinc(a) = sin(a)/a``,
``c1(a) = (cos a - 1)/a = -(a/2) sinc(a/2)^2``, both smooth at 0)::

    A[pos, v]     = I
    A[v, v]       = -R D R'
    A[vx, phi]    = -g sin(psi) sinc(phi)      A[vx, theta] = -g cos(phi) cos(psi) sinc(theta)
    A[vy, phi]    =  g cos(psi) sinc(phi)      A[vy, theta] = -g cos(phi) sin(psi) sinc(theta)
    A[vz, phi]    = -g c1(phi)                 A[vz, theta] = -g cos(phi) c1(theta)
    A[eta, w]     = W(phi, theta)
    A[w, w]       = -J^-1 [w]x J
    B[v, dT]      = -R e3 / m                  B[w, tau] = J^-1

(the v-rows use ``g (e3 - R e3)``'s exact expansion,
``R e3 = (cphi stheta cpsi + sphi spsi, cphi stheta spsi - sphi cpsi, cphi ctheta)``).
At ``x = 0``, ``(A(0), B(0))`` is the Jacobian of the design model at hover, so an
SDRE evaluated there is the hover LQR. Discrete pair: zero-order hold over ``dt`` by
:func:`mpnc_jax.linalg.discretize` (LAPACK-free ``expm``).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from mpnc_jax.linalg.discretize import discretize
from mpnc_jax.linalg.solve import gj_solve
from mpnc_jax.systems.quadrotor.params import QuadrotorParams
from mpnc_jax.systems.quadrotor.truth import N_X, euler_rate_matrix, rotation_body_to_ned

__all__ = ["controller_state", "drag_matrix", "drift", "vector_field", "continuous_sdc", "design_sdc"]

IPOS, IVEL, IETA, IW = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)


def controller_state(s: jax.Array) -> jax.Array:
    """``x (12,)`` = the first 12 truth states (an orthonormal selection)."""
    return s[:N_X]


def _sinc(a):
    return jnp.sinc(a / jnp.pi)


def _c1(a):
    return -0.5 * a * _sinc(0.5 * a) ** 2


def _skew(w):
    z = jnp.zeros_like(w[0])
    return jnp.stack([jnp.stack([z, -w[2], w[1]]), jnp.stack([w[2], z, -w[0]]), jnp.stack([-w[1], w[0], z])])


def drag_matrix(p: QuadrotorParams) -> jax.Array:
    """``D (3, 3)`` (1/s): body drag acceleration per body velocity at hover rotor speeds."""
    return jnp.diag(4.0 * p.omega_hover * p.k_drag / p.mass)


@jax.jit
def drift(p: QuadrotorParams, x: jax.Array) -> jax.Array:
    """Design drift ``f(x, 0) (12,)`` written directly (no SDC), for checking the factorization."""
    v, eta, w = x[IVEL], x[IETA], x[IW]
    R = rotation_body_to_ned(eta[0], eta[1], eta[2])
    e3 = jnp.zeros(3, x.dtype).at[2].set(1.0)
    dv = p.g * (e3 - R[:, 2]) - R @ drag_matrix(p) @ R.T @ v
    deta = euler_rate_matrix(eta[0], eta[1]) @ w
    dw = -gj_solve(p.inertia, jnp.cross(w, p.inertia @ w))
    return jnp.concatenate([v, dv, deta, dw])


@jax.jit
def vector_field(p: QuadrotorParams, x: jax.Array, u: jax.Array) -> jax.Array:
    """Design model ``f(x, u) (12,)``, ``u (4,)`` the deviation from hover trim."""
    A, B = continuous_sdc(p, x)
    return drift(p, x) + B @ u


@jax.jit
def continuous_sdc(p: QuadrotorParams, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(A(x) (12, 12), B(x) (12, 4))``, see the module docstring."""
    x = jnp.asarray(x)
    g = p.g
    phi, theta, psi = x[6], x[7], x[8]
    w = x[IW]
    R = rotation_body_to_ned(phi, theta, psi)
    cf, cp, sp = jnp.cos(phi), jnp.cos(psi), jnp.sin(psi)
    A = jnp.zeros((N_X, N_X), x.dtype)
    A = A.at[IPOS, IVEL].set(jnp.eye(3, dtype=x.dtype))
    A = A.at[IVEL, IVEL].set(-R @ drag_matrix(p) @ R.T)
    A = A.at[3, 6].set(-g * sp * _sinc(phi)).at[3, 7].set(-g * cf * cp * _sinc(theta))
    A = A.at[4, 6].set(g * cp * _sinc(phi)).at[4, 7].set(-g * cf * sp * _sinc(theta))
    A = A.at[5, 6].set(-g * _c1(phi)).at[5, 7].set(-g * cf * _c1(theta))
    A = A.at[IETA, IW].set(euler_rate_matrix(phi, theta))
    Jinv = gj_solve(p.inertia, jnp.eye(3, dtype=x.dtype))
    A = A.at[IW, IW].set(-Jinv @ _skew(w) @ p.inertia)
    B = jnp.zeros((N_X, 4), x.dtype)
    B = B.at[IVEL, 0].set(-R[:, 2] / p.mass)
    B = B.at[IW, 1:].set(Jinv)
    return A, B


@jax.jit
def design_sdc(p: QuadrotorParams, x: jax.Array, dt) -> tuple[jax.Array, jax.Array]:
    """Discrete SDC pair ``(Phi(x), Gamma(x))``: zero-order hold of :func:`continuous_sdc` over ``dt`` (s)."""
    A, B = continuous_sdc(p, x)
    return discretize(A, B, dt)
