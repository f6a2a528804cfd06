"""Physical parameters of the Bitcraze Crazyflie 2.0 nano quadrotor (SI units).

Source
------
J. Förster, *System Identification of the Crazyflie 2.0 Nano Quadrocopter*,
Bachelor thesis, ETH Zurich, Institute for Dynamic Systems and Control, 2015,
unless stated otherwise:

=====================  ==========================================  ====================
quantity               value                                       status
=====================  ==========================================  ====================
mass                   0.027 kg                                    published: manufacturer
                                                                   take-off weight (Bitcraze)
arm length             0.046 m, centre to rotor axis               published (Förster; 92 mm
                       (X configuration: +-45 deg from body x)     motor-to-motor diagonal)
inertia tensor         [[16.571710, 0.830806, 0.718277],           published (Förster,
                        [0.830806, 16.655602, 1.800197],           identified about the
                        [0.718277, 1.800197, 29.261652]] 1e-6      body axes)
                       kg m^2
thrust coefficient     C_T = 3.1582e-10 N/rpm^2                    UNVERIFIED (see below)
                       -> k_F = C_T (60 / 2 pi)^2 = 2.8799e-8 N s^2/rad^2
torque coefficient     C_D = 7.9379e-12 N m/rpm^2                  UNVERIFIED (see below)
                       -> k_M = 7.2385e-10 N m s^2/rad^2 (k_M/k_F = 0.0251 m)
rotor drag             K_aero = diag(9.1785, 9.1785, 10.311) 1e-7  published (Förster):
                       kg/rad; body drag force                     F_b = -(sum_i Omega_i)
                                                                   K_aero v_b
max rotor speed        2355 rad/s (22.5k rpm)                      derived (through C_T): PWM ->
                                                                   thrust fit at full PWM
                                                                   (65535): 0.1597 N per
                                                                   rotor = k_F Omega_max^2
motor time constant    0.03 s                                      ASSUMPTION (not identified
                                                                   in the source; typical of
                                                                   7 mm coreless motors)
gravity                9.81 m/s^2                                  standard value
=====================  ==========================================  ====================

Which values are uncertain, and why
-----------------------------------
* **C_T and C_D are not verified.** They were transcribed from memory of Förster's
  report, not read off it, and at least one public source quotes a different thrust
  coefficient, C_T = 3.25e-10 N/rpm^2 (2.9 % above the value used here: the hover
  rotor speed would be 14.27k instead of 14.48k rpm; the largest rotor thrust f_max,
  and so the thrust box, would not change, because OMEGA_MAX is derived from the
  PWM -> thrust fit through C_T). Neither C_T nor C_D
  has been checked against the report itself; re-read both (Förster 2015, the rpm
  fits of thrust and torque) before quoting any number that depends on them. The
  values are kept, as the tests and the measured costs were made with them.
* The yaw-torque ratio: firmware derived from the same report quotes a directly
  measured yaw-torque-to-thrust ratio of about 0.006 m, four times smaller than the
  C_D / C_T = 0.0251 m used here (k_M from the rpm fits). Which is right is open; it
  scales the yaw authority (``torque_limits``) and the yaw rows of the design model.
* The motor time constant (0.03 s) is an assumption, not an identified value.
* Cross-checked (against public simulation and firmware code that cites the report,
  not against the report itself): the inertia tensor, the PWM -> thrust fit (and so
  OMEGA_MAX), the rotor-drag coefficients and the arm length.

Units: m, kg, s, rad (rotor speeds rad/s). Frames: body x forward, y right, z down
(FRD); inertial NED. See :mod:`mpnc_jax.systems.quadrotor.truth` for the rotor layout.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from mpnc_jax import pytree

__all__ = ["QuadrotorParams", "RPM_TO_RADS", "OMEGA_MAX", "crazyflie2"]

#: (rad/s) per rpm.
RPM_TO_RADS = 2.0 * math.pi / 60.0

_C_T = 3.1582e-10          # N / rpm^2   (attributed to Förster 2015; UNVERIFIED, module docstring)
_C_D = 7.9379e-12          # N m / rpm^2 (attributed to Förster 2015; UNVERIFIED, module docstring)
_F_MAX_ROTOR = 2.130295e-11 * 65535.0**2 + 1.032633e-6 * 65535.0 + 5.484560e-4   # N, PWM fit at 65535

#: Default maximum rotor speed, rad/s (Python float; see the table above).
OMEGA_MAX = math.sqrt(_F_MAX_ROTOR / (_C_T / RPM_TO_RADS**2))

_INERTIA = ((16.571710e-6, 0.830806e-6, 0.718277e-6),
            (0.830806e-6, 16.655602e-6, 1.800197e-6),
            (0.718277e-6, 1.800197e-6, 29.261652e-6))


def _arr(v):
    return pytree.field(default_factory=lambda: jnp.asarray(v, dtype=jnp.result_type(float)))


class QuadrotorParams(pytree.PyTreeNode):
    """Quadrotor parameters; every field is a pytree leaf (perturb / vmap them).

    Fields (SI):
      mass: kg. g: m/s^2. arm: m, centre of mass to each rotor axis.
      inertia: (3, 3) kg m^2, body axes (symmetric positive definite).
      k_f: N s^2 / rad^2, rotor thrust ``f_i = k_f Omega_i^2``.
      k_m: N m s^2 / rad^2, rotor drag torque ``k_m Omega_i^2``.
      k_drag: (3,) kg / rad, rotor (induced) drag, body force ``-(sum Omega) k_drag * v_b``.
      tau_motor: s, first-order lag of each rotor speed behind its command.
      omega_max: rad/s, maximum rotor speed (commands are clipped to [0, omega_max]).
    """

    mass: jax.Array = _arr(0.027)
    g: jax.Array = _arr(9.81)
    arm: jax.Array = _arr(0.046)
    inertia: jax.Array = _arr(_INERTIA)
    k_f: jax.Array = _arr(_C_T / RPM_TO_RADS**2)
    k_m: jax.Array = _arr(_C_D / RPM_TO_RADS**2)
    k_drag: jax.Array = _arr((9.1785e-7, 9.1785e-7, 10.311e-7))
    tau_motor: jax.Array = _arr(0.03)
    omega_max: jax.Array = _arr(OMEGA_MAX)

    @property
    def weight(self) -> jax.Array:
        """m g, N: the hover thrust."""
        return self.mass * self.g

    @property
    def omega_hover(self) -> jax.Array:
        """Hover rotor speed ``sqrt(m g / (4 k_f))``, rad/s."""
        return jnp.sqrt(self.weight / (4.0 * self.k_f))

    @property
    def yaw_arm(self) -> jax.Array:
        """``k_m / k_f``, m: yaw torque per newton of rotor thrust."""
        return self.k_m / self.k_f

    @property
    def f_max(self) -> jax.Array:
        """Largest thrust of one rotor, ``k_f omega_max^2``, N."""
        return self.k_f * self.omega_max**2


def crazyflie2() -> QuadrotorParams:
    """The default parameters (Crazyflie 2.0, see the module docstring)."""
    return QuadrotorParams()
