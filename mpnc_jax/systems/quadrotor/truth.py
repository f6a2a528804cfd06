"""Nonlinear 6-DOF truth model of a quadrotor with four lagged rotors (SI units).

Frames and state
----------------
Inertial frame NED (x north, y east, z *down*; altitude h = -z), body frame FRD
(x forward, y right, z down), Euler angles 3-2-1 (psi yaw, theta pitch, phi roll;
``R_nb = Rz(psi) Ry(theta) Rx(phi)`` maps body to NED; psi kept unwrapped).
Truth state (16)::

    s = (x, y, z,  vx, vy, vz,  phi, theta, psi,  p, q, r,  Omega_1..Omega_4)
         m          m/s (NED)    rad                rad/s     rad/s (rotor speeds)

The first 12 entries are the controller state (``observe`` selects them).

Rotors, X configuration (arm ``l`` at +-45 deg from body x, ``a = l / sqrt 2``)::

    1 front-right (+a, +a)  CCW seen from above     2 rear-right (-a, +a)  CW
    3 rear-left   (-a, -a)  CCW                     4 front-left (+a, -a)  CW

Rotor i pushes ``f_i = k_f Omega_i^2`` along body -z and its drag reacts on the body
with ``+k_m Omega_i^2`` about body z for a CCW rotor (nose right), ``-k_m Omega_i^2``
for a CW one. Body wrench (``gamma = k_m / k_f``)::

    T     = f1 + f2 + f3 + f4                   (N, along -z_b)
    tau_x = a (-f1 - f2 + f3 + f4)              (N m; > 0 rolls right, right side down)
    tau_y = a ( f1 - f2 - f3 + f4)              (N m; > 0 pitches nose up)
    tau_z = gamma (f1 - f2 + f3 - f4)           (N m; > 0 yaws nose right)

i.e. ``(T, tau) = diag(1, a, a, gamma) H f`` with H a 4x4 Hadamard matrix
(``H H' = 4 I``), so the mixer inverse is exact and LAPACK-free:
``f = H' diag(1, 1/a, 1/a, 1/gamma) (T, tau) / 4``.

Dynamics
--------
::

    (x, y, z)'  = v
    v'          = g e3 + R_nb (-T e3 - (sum_i Omega_i) K_drag R_nb' v) / m
    (phi, theta, psi)' = W(phi, theta) (p, q, r)
    J w'        = tau - w x J w
    Omega_i'    = (Omega_cmd,i - Omega_i) / tau_motor

Rotor drag is linear in the body velocity and proportional to the sum of rotor
speeds (Förster 2015). Not modelled: rotor gyroscopic and inertia torques, ground
effect, blade flapping, battery sag.

Input: the absolute command ``c = (T, tau_x, tau_y, tau_z)`` (N, N m), mapped through
the mixer inverse to rotor thrusts, then to rotor-speed commands
``Omega_cmd = sqrt(f / k_f)`` clipped to ``[0, omega_max]`` (a negative thrust
request gives 0), held over the sample (zero-order hold); the motors lag behind it.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from mpnc_jax.linalg.solve import gj_solve
from mpnc_jax.systems.integrate import rk4
from mpnc_jax.systems.rotations import euler321_body_to_world
from mpnc_jax.systems.quadrotor.params import QuadrotorParams

__all__ = [
    "N_STATE", "N_X", "N_U", "HADAMARD", "SPIN",
    "rotation_body_to_ned", "euler_rate_matrix", "mixer_scales", "wrench_from_thrusts",
    "thrusts_from_wrench", "rotor_command", "deriv", "step", "hover_state",
]

N_STATE = 16
N_X = 12
N_U = 4

#: Rows: T, tau_x / a, tau_y / a, tau_z / gamma in terms of the rotor thrusts f1..f4.
HADAMARD = ((1.0, 1.0, 1.0, 1.0),
            (-1.0, -1.0, 1.0, 1.0),
            (1.0, -1.0, -1.0, 1.0),
            (1.0, -1.0, 1.0, -1.0))
#: Spin direction seen from above: +1 CCW (reaction torque nose right), -1 CW.
SPIN = (1.0, -1.0, 1.0, -1.0)


def rotation_body_to_ned(phi, theta, psi) -> jax.Array:
    """``R_nb (3, 3)`` for 3-2-1 Euler angles (rad): ``v_ned = R_nb v_body``.

    The shared :func:`mpnc_jax.systems.rotations.euler321_body_to_world` (note its
    argument order ``psi, theta, phi``), in this package's state order.
    """
    return euler321_body_to_world(psi, theta, phi)


def euler_rate_matrix(phi, theta) -> jax.Array:
    """``W (3, 3)`` with ``(phi, theta, psi)' = W (p, q, r)`` (singular at theta = +-90 deg)."""
    cf, sf = jnp.cos(phi), jnp.sin(phi)
    ct, tt = jnp.cos(theta), jnp.tan(theta)
    one, zero = jnp.ones_like(phi), jnp.zeros_like(phi)
    return jnp.stack([
        jnp.stack([one, sf * tt, cf * tt]),
        jnp.stack([zero, cf, -sf]),
        jnp.stack([zero, sf / ct, cf / ct]),
    ])


def mixer_scales(p: QuadrotorParams) -> jax.Array:
    """``(1, a, a, gamma) (4,)``: T, tau_x, tau_y, tau_z per unit of ``H f`` (a = arm / sqrt 2, m)."""
    a = p.arm / jnp.sqrt(2.0)
    return jnp.stack([jnp.ones_like(a), a, a, p.yaw_arm])


def wrench_from_thrusts(p: QuadrotorParams, f: jax.Array) -> jax.Array:
    """``(T, tau_x, tau_y, tau_z) (4,)`` (N, N m) from rotor thrusts ``f (4,)`` (N)."""
    return mixer_scales(p) * (jnp.asarray(HADAMARD, f.dtype) @ f)


def thrusts_from_wrench(p: QuadrotorParams, c: jax.Array) -> jax.Array:
    """Exact mixer inverse: rotor thrusts ``f (4,)`` (N) for the wrench ``c (4,)``."""
    return jnp.asarray(HADAMARD, c.dtype).T @ (c / mixer_scales(p)) / 4.0


@jax.jit
def rotor_command(p: QuadrotorParams, c: jax.Array) -> jax.Array:
    """Rotor-speed commands ``(4,)`` rad/s for the absolute command ``c (4,)``, clipped to [0, omega_max].

    ``sqrt`` with a double ``where``: a rotor asked for zero or negative thrust gets 0
    with a zero (not NaN) derivative.
    """
    f = thrusts_from_wrench(p, c)
    pos = f > 0
    om = jnp.where(pos, jnp.sqrt(jnp.where(pos, f, 1.0) / p.k_f), 0.0)
    return jnp.minimum(om, p.omega_max)


@jax.jit
def deriv(p: QuadrotorParams, s: jax.Array, omega_cmd: jax.Array) -> jax.Array:
    """Truth state derivative ``s' (16,)`` at ``s (16,)`` for rotor-speed commands ``omega_cmd (4,)``."""
    v, eta, w, om = s[3:6], s[6:9], s[9:12], s[12:16]
    phi, theta, psi = eta[0], eta[1], eta[2]
    R = rotation_body_to_ned(phi, theta, psi)
    wrench = wrench_from_thrusts(p, p.k_f * om**2)
    thrust, tau = wrench[0], wrench[1:]
    v_b = R.T @ v
    zero = jnp.zeros_like(thrust)
    F_b = jnp.stack([zero, zero, -thrust]) - jnp.sum(om) * p.k_drag * v_b
    e3 = jnp.stack([zero, zero, jnp.ones_like(thrust)])
    dv = p.g * e3 + (R @ F_b) / p.mass
    deta = euler_rate_matrix(phi, theta) @ w
    dw = gj_solve(p.inertia, tau - jnp.cross(w, p.inertia @ w))
    dom = (omega_cmd - om) / p.tau_motor
    return jnp.concatenate([v, dv, deta, dw, dom])


@functools.partial(jax.jit, static_argnames=("dt", "substeps"))
def step(p: QuadrotorParams, s: jax.Array, c: jax.Array, dt: float, substeps: int = 2) -> jax.Array:
    """One sample ``dt`` (s, a Python float) with the absolute command ``c (4,)`` held:
    the shared RK4 (:func:`mpnc_jax.systems.integrate.rk4`), ``substeps`` substeps.

    The rotor-speed command is computed once per sample (zero-order hold of ``c``).
    Stability on the negative real axis needs ``h / tau_motor < 2.785`` (``h = dt /
    substeps``; :func:`~mpnc_jax.systems.quadrotor.plant.hover_plant` checks it).
    """
    return rk4(lambda x, om_cmd: deriv(p, x, om_cmd), dt, substeps)(s, rotor_command(p, c))


def hover_state(p: QuadrotorParams, pos_ned=(0.0, 0.0, 0.0), psi=0.0) -> jax.Array:
    """Hover equilibrium ``(16,)`` at ``pos_ned`` (m) and heading ``psi`` (rad): rotors at ``omega_hover``."""
    dtype = jnp.result_type(p.mass)
    s = jnp.zeros((N_STATE,), dtype)
    s = s.at[0:3].set(jnp.asarray(pos_ned, dtype)).at[8].set(jnp.asarray(psi, dtype))
    return s.at[12:16].set(p.omega_hover)
