"""26-state UH-60-class truth model: continuous derivative and the discrete sample step.

State ``s`` (26,), ARCHITECTURE.md order, units ft, s, rad:
  0-2   u v w           body velocity, ft/s (x fwd, y right, z down)
  3-5   p q r           body rates, rad/s
  6-8   phi theta psi   3-2-1 Euler angles (psi unwrapped)
  9-11  x y z           NED position, ft (altitude h = -z)
  12-14 beta0 beta1c beta1s        MBC flapping, rad
  15-17 beta0_dot beta1c_dot beta1s_dot   rad/s
  18-20 lambda0 lambda1c lambda1s  Pitt-Peters inflow (positive down)
  21    lambdaT                    tail-rotor inflow (see params.tail_inflow_dynamic)
  22-25 theta0 theta1c theta1s thetaT   actual blade angles (servo outputs), rad

Control ``c`` (4,): ABSOLUTE commanded blade angles (theta0 at 0.75 R, theta1c,
theta1s, thetaT at 0.75 R_T), rad. The command is hard-clipped at the limits
(+-20, +-20, +-20, +-45 deg) before the first-order servos (jnp.clip: gradient 1
inside the limits, 0 beyond; the only non-smooth element of the model).

Wind ``wind_ned`` (3,), ft/s, optional (default None: still air, bit-identical to
the wind-free model): the air mass velocity in NED. Every aerodynamic load
(main rotor, tail rotor, airframe) sees the air-relative body velocity
``v_air = (u, v, w) - R_nb^T wind_ned``; kinematics use the inertial ``(u, v, w)``.
The wind is uniform over the airframe (no gust gradients / rotary turbulence).

Signs (checked in tests/test_trim.py): +theta0 climbs and yaws the nose right
(torque), +theta1c rolls left, +theta1s pitches nose up, +thetaT yaws left.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from mpnc_jax.systems.helicopter.airframe import airframe
from mpnc_jax.systems.helicopter.params import HelicopterParams
from mpnc_jax.systems.helicopter.rotor import main_rotor
from mpnc_jax.systems.helicopter.tail import tail_rotor
from mpnc_jax.systems.rotations import euler321_body_to_world

N_STATE = 26
N_U = 4
# index groups (truth order)
IDX_VEL = slice(0, 3)
IDX_RATE = slice(3, 6)
IDX_EULER = slice(6, 9)
IDX_POS = slice(9, 12)
IDX_BETA = slice(12, 15)
IDX_BETA_DOT = slice(15, 18)
IDX_LAMBDA = slice(18, 21)
IDX_LAMBDA_T = 21
IDX_SERVO = slice(22, 26)
STATE_NAMES = ("u", "v", "w", "p", "q", "r", "phi", "theta", "psi", "x", "y", "z",
               "beta0", "beta1c", "beta1s", "beta0_dot", "beta1c_dot", "beta1s_dot",
               "lambda0", "lambda1c", "lambda1s", "lambdaT",
               "theta0", "theta1c", "theta1s", "thetaT")


def control_limits(p: HelicopterParams) -> jnp.ndarray:
    """Symmetric limits (4,) on the commanded blade angles, rad."""
    return jnp.stack([jnp.asarray(p.limit_theta0), jnp.asarray(p.limit_theta1c),
                      jnp.asarray(p.limit_theta1s), jnp.asarray(p.limit_thetaT)])


def density(p: HelicopterParams, z) -> jnp.ndarray:
    """ISA troposphere density at NED ``z`` (altitude ``-z``), slug/ft^3."""
    return p.rho0 * (1.0 + 6.8756e-6 * z) ** 4.2559


def ned_to_body(s: jax.Array, w_ned: jax.Array) -> jax.Array:
    """``R_nb^T w_ned``: an NED vector (3,) in body axes at the attitude of state ``s``."""
    return euler321_body_to_world(s[8], s[7], s[6]).T @ w_ned


def _loads(p: HelicopterParams, s, wind_ned=None):
    vel, omega = s[IDX_VEL], s[IDX_RATE]
    if wind_ned is not None:
        vel = vel - ned_to_body(s, wind_ned)
    rho = density(p, s[11])
    mr = main_rotor(p, vel, omega, s[IDX_BETA], s[IDX_BETA_DOT], s[IDX_LAMBDA], s[22:25], rho)
    tr = tail_rotor(p, vel, omega, s[25], s[IDX_LAMBDA_T], rho)
    Fa, Ma = airframe(p, vel, omega, s[18], rho)
    return mr, tr, Fa, Ma


def deriv(p: HelicopterParams, s: jax.Array, c: jax.Array, wind_ned: jax.Array | None = None) -> jax.Array:
    """Continuous-time state derivative ``s_dot`` (26,) for state ``s`` (26,), command ``c`` (4,)
    and optional wind ``wind_ned`` (3,) ft/s (None: still air)."""
    mr, tr, Fa, Ma = _loads(p, s, wind_ned)
    F = mr.force_body + tr.force_body + Fa
    M = mr.moment_body + tr.moment_body + Ma

    u, v, w = s[0], s[1], s[2]
    pr, qr, rr = s[3], s[4], s[5]
    phi, th, psi = s[6], s[7], s[8]
    sph, cph = jnp.sin(phi), jnp.cos(phi)
    sth, cth = jnp.sin(th), jnp.cos(th)
    m, g = p.mass, p.g

    udot = F[0] / m - g * sth - (qr * w - rr * v)
    vdot = F[1] / m + g * sph * cth - (rr * u - pr * w)
    wdot = F[2] / m + g * cph * cth - (pr * v - qr * u)

    Ix, Iy, Iz, Ixz = p.Ixx, p.Iyy, p.Izz, p.Ixz
    # J = [[Ix, 0, -Ixz], [0, Iy, 0], [-Ixz, 0, Iz]];  M - omega x J omega
    Jw = (Ix * pr - Ixz * rr, Iy * qr, Iz * rr - Ixz * pr)
    gx = M[0] - (qr * Jw[2] - rr * Jw[1])
    gy = M[1] - (rr * Jw[0] - pr * Jw[2])
    gz = M[2] - (pr * Jw[1] - qr * Jw[0])
    det = Ix * Iz - Ixz * Ixz
    pdot = (Iz * gx + Ixz * gz) / det
    qdot = gy / Iy
    rdot = (Ixz * gx + Ix * gz) / det

    phidot = pr + (qr * sph + rr * cph) * sth / cth
    thdot = qr * cph - rr * sph
    psidot = (qr * sph + rr * cph) / cth

    # NED position rate R_nb v, R_nb = Rz(psi) Ry(theta) Rx(phi)
    xdot, ydot, zdot = euler321_body_to_world(psi, th, phi) @ jnp.stack([u, v, w])

    lim = control_limits(p).astype(s.dtype)
    cmd = jnp.clip(c, -lim, lim)
    servo_dot = (cmd - s[IDX_SERVO]) / p.tau_servo
    lamT_dot = tr.lambda_dot if p.tail_inflow_dynamic else jnp.zeros_like(tr.lambda_dot)

    return jnp.concatenate([
        jnp.stack([udot, vdot, wdot, pdot, qdot, rdot, phidot, thdot, psidot, xdot, ydot, zdot]),
        s[IDX_BETA_DOT], mr.beta_ddot, mr.lambda_dot, lamT_dot[None], servo_dot,
    ])


def tail_inflow_qs(p: HelicopterParams, s: jax.Array, wind_ned: jax.Array | None = None) -> jax.Array:
    """Quasi-steady tail-rotor inflow at state ``s`` (scalar), optional wind ``wind_ned`` (3,) ft/s."""
    vel = s[IDX_VEL] if wind_ned is None else s[IDX_VEL] - ned_to_body(s, wind_ned)
    return tail_rotor(p, vel, s[IDX_RATE], s[25], s[IDX_LAMBDA_T], density(p, s[11])).lambda_qs


def with_qs_tail_inflow(p: HelicopterParams, s: jax.Array, wind_ned: jax.Array | None = None) -> jax.Array:
    """``s`` with the lambdaT slot set to its quasi-steady value (no-op if the lag model is on)."""
    if p.tail_inflow_dynamic:
        return s
    return s.at[IDX_LAMBDA_T].set(tail_inflow_qs(p, s, wind_ned))


#: ``deriv`` under ``jax.checkpoint``: reverse mode through :func:`step` saves each RK
#: stage's inputs and recomputes the stage in the backward pass, instead of stacking
#: the hundreds of scalar intermediates of the rotor and airframe as scan residuals:
#: faster to compile and to run in reverse mode (``benchmarks/RESULTS.md``, "Compile
#: time"). Forward mode and plain evaluation are unchanged.
_deriv_remat = jax.checkpoint(deriv)


def step(p: HelicopterParams, s: jax.Array, c: jax.Array, wind_ned: jax.Array | None = None) -> jax.Array:
    """One sample ``p.dt`` with zero-order-hold command ``c``: ``p.n_substeps`` RK4 substeps.

    ``wind_ned`` (3,) ft/s (optional) is held constant over the sample.

    The RK4 stages run as one ``lax.scan`` over ``4 * n_substeps`` stage
    evaluations with a single ``deriv`` in its body (faster to compile and to run
    than unrolled substeps, bit-identical states; ``benchmarks/RESULTS.md``).
    """
    h = p.dt / p.n_substeps
    a = jnp.array([0.0, 0.5, 0.5, 1.0], dtype=s.dtype) * h          # stage offsets
    b = jnp.array([1.0, 2.0, 2.0, 1.0], dtype=s.dtype) * (h / 6.0)  # stage weights

    def stage(carry, i):
        x0, acc, k = carry
        j = i % 4
        k = _deriv_remat(p, x0 + a[j] * k, c, wind_ned)
        acc = acc + b[j] * k
        last = j == 3
        x0 = jnp.where(last, x0 + acc, x0)
        acc = jnp.where(last, jnp.zeros_like(acc), acc)
        k = jnp.where(last, jnp.zeros_like(k), k)
        return (x0, acc, k), None

    z = jnp.zeros_like(s)
    (x, _, _), _ = jax.lax.scan(stage, (s, z, z), jnp.arange(4 * p.n_substeps))
    return with_qs_tail_inflow(p, x, wind_ned)


def diagnostics(p: HelicopterParams, s: jax.Array) -> dict:
    """Loads at state ``s``: main/tail thrust (lb), power (hp), CT, tail inflow."""
    mr, tr, Fa, Ma = _loads(p, s)
    return {
        "thrust_main_lb": mr.thrust,
        "thrust_tail_lb": tr.thrust,
        "power_main_hp": mr.power / 550.0,
        "power_tail_hp": tr.power / 550.0,
        "power_hp": (mr.power + tr.power) / 550.0,
        "CT": mr.CT,
        "lambdaT_qs": tr.lambda_qs,
        "airframe_force_lb": Fa,
    }
