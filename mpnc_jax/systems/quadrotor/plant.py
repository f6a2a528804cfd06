"""The quadrotor as a :class:`mpnc_jax.systems.base.Plant`: truth model + SDC design model.

* ``step(s, u)``: the 16-state truth model (:mod:`.truth`) with the absolute command
  ``c = commanded(u) = clip(u_trim + u, u_min, u_max)`` (the core's one saturation),
  then mixed to rotor-speed commands clipped to ``[0, omega_max]`` (the physical
  limit: the box holds the wrench, the rotor clip each rotor); ``dt = 0.02`` s, 2 RK4
  substeps of the shared :func:`mpnc_jax.systems.integrate.rk4` (h = 0.01 s,
  ``h / tau_motor = 0.33``, well inside RK4's region).
* ``observe(s)``: ``x = s[:12]`` (position, velocity, Euler angles, body rates).
* ``sdc(x)``: :func:`.design.design_sdc` (rigid body, no motor lag), ZOH over ``dt``.

:class:`QuadrotorPlant` is its own truth (``measure`` is the identity: the 16-state
model, rotor speeds included, is what MPNC rolls its horizon out on).
:class:`QuadrotorTruth` is a truth plant with other parameters (a parameter Monte
Carlo): it keeps the *model's* trim and box (:class:`~mpnc_jax.systems.base.TruthOf`),
so a heavier truth vehicle is flown with the model's hover thrust, as a real
controller would fly it.

Controls (n_u = 4): collective thrust T (N, along body -z) and body torques
tau_x, tau_y, tau_z (N m, FRD: + rolls right, + pitches nose up, + yaws nose right),
as deviations from the hover trim ``u_trim = (m g, 0, 0, 0)``.

Limits: the absolute command box ``[u_min, u_max]``. Thrust in ``[0, 4 k_f
omega_max^2]`` (0.639 N, 2.41 m g, for the default Crazyflie), and per torque axis the
largest magnitude the mixer delivers *at hover thrust* with every rotor inside
``[0, f_max]``: ``4 a delta`` (roll, pitch) and ``4 gamma delta`` (yaw), ``delta =
min(m g / 4, f_max - m g / 4)`` (8.6e-3 and 6.7e-3 N m). The MPNC network's output
scale is then half the span, ``(0.32 N, 8.6e-3, 8.6e-3, 6.7e-3 N m)``.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from mpnc_jax import pytree
from mpnc_jax.systems.base import Plant, TruthOf
from mpnc_jax.systems.envelope import (
    CRASH_ATTITUDE, CRASH_ENVELOPE, CRASH_GROUND, CRASH_NONFINITE, CRASH_TRACKING, CrashMonitor,
)
from mpnc_jax.systems.quadrotor import design, truth
from mpnc_jax.systems.quadrotor.params import OMEGA_MAX, QuadrotorParams

__all__ = ["QuadrotorPlant", "QuadrotorTruth", "hover_plant", "QuadrotorCrashMonitor"]

_DEG = math.pi / 180.0


class QuadrotorPlant(Plant):
    """Quadrotor truth model and design model (units: m, kg, s, rad, N, N m).

    Fields: ``params`` (:class:`QuadrotorParams`, leaves); static ``dt`` (s) and
    ``substeps`` (RK4 substeps per sample).
    """

    params: QuadrotorParams = pytree.field(default_factory=QuadrotorParams)
    n_state: int = pytree.field(pytree_node=False, default=truth.N_STATE)
    n_x: int = pytree.field(pytree_node=False, default=truth.N_X)
    n_u: int = pytree.field(pytree_node=False, default=truth.N_U)
    dt: float = pytree.field(pytree_node=False, default=0.02)
    substeps: int = pytree.field(pytree_node=False, default=2)

    #: For plots of the commanded controls (``mpnc fly/compare``).
    control_names = ("T [N]", "tau_x [N m]", "tau_y [N m]", "tau_z [N m]")

    @property
    def u_trim(self) -> jax.Array:
        """Hover trim ``(m g, 0, 0, 0)`` (N, N m)."""
        w = self.params.weight
        z = jnp.zeros_like(w)
        return jnp.stack([w, z, z, z])

    @property
    def torque_limits(self) -> jax.Array:
        """``(tau_x, tau_y, tau_z)`` magnitudes (N m) deliverable at hover thrust (module docstring)."""
        p = self.params
        f_h = p.weight / 4.0
        delta = jnp.minimum(f_h, p.f_max - f_h)
        return 4.0 * delta * truth.mixer_scales(p)[1:]

    @property
    def u_max(self) -> jax.Array:
        """Upper corner of the absolute command box ``(T_max, tau_max (3,))``."""
        return jnp.concatenate([(4.0 * self.params.f_max)[None], self.torque_limits])

    @property
    def u_min(self) -> jax.Array:
        """Lower corner of the absolute command box ``(0, -tau_max (3,))``."""
        return jnp.concatenate([jnp.zeros((1,), self.u_max.dtype), -self.torque_limits])

    def step(self, s, u):
        return truth.step(self.params, s, self.commanded(u), self.dt, self.substeps)

    def observe(self, s):
        return design.controller_state(s)

    def continuous_sdc(self, x):
        """Continuous design pair ``(A(x), B(x))``, :func:`.design.continuous_sdc`."""
        return design.continuous_sdc(self.params, x)

    def sdc(self, x):
        return design.design_sdc(self.params, x, self.dt)

    def initial_state(self, pos_ned, psi=0.0) -> jax.Array:
        """Hover at ``pos_ned (3,)`` m with heading ``psi`` rad, rotors at hover speed (16,)."""
        return truth.hover_state(self.params, pos_ned, psi)


class QuadrotorTruth(TruthOf):
    """A truth quadrotor with its own parameters, flown by controllers designed on ``model``.

    Fields: ``model`` (:class:`QuadrotorPlant`, the controller's plant: trim, box,
    ``dt``, SDC design model are all inherited from it) and ``params``
    (:class:`QuadrotorParams` of the vehicle actually flown, e.g. a perturbed mass).
    The truth step receives the control deviation ``u`` from the *model's* trim, so a
    vehicle heavier than the model sinks until feedback makes up the difference.
    Same 16-state layout as the model: ``measure`` is the identity (rotor speeds
    included, read as the model's rotor states).
    """

    model: QuadrotorPlant
    params: QuadrotorParams
    n_state: int = pytree.field(pytree_node=False, default=truth.N_STATE)

    def step(self, s, u):
        return truth.step(self.params, s, self.model.commanded(u), self.model.dt, self.model.substeps)

    def measure(self, s):
        return s

    def initial_state(self, pos_ned, psi=0.0) -> jax.Array:
        """Hover at ``pos_ned (3,)`` m, heading ``psi`` rad, rotors at *this* vehicle's hover speed."""
        return truth.hover_state(self.params, pos_ned, psi)


def hover_plant(params: QuadrotorParams | None = None, *, dt: float = 0.02, substeps: int = 2) -> QuadrotorPlant:
    """The Crazyflie 2.0 plant (or ``params``) at sample time ``dt`` (s).

    Hover trim is analytic (``u_trim``, rotors at ``sqrt(m g / (4 k_f))``); no solve.
    Raises ``ValueError`` when the RK4 substep would not resolve the motor lag
    (``h / tau_motor >= 2.785``) or the vehicle cannot hover (``4 f_max <= m g``).
    """
    params = QuadrotorParams() if params is None else params
    h = float(dt) / int(substeps)
    if not h / float(params.tau_motor) < 2.785:
        raise ValueError(f"hover_plant: RK4 substep {h} s is unstable for tau_motor {float(params.tau_motor)} s")
    if not 4.0 * float(params.f_max) > float(params.weight):
        raise ValueError("hover_plant: maximum thrust does not exceed the weight")
    return QuadrotorPlant(params=params, dt=float(dt), substeps=int(substeps))


class QuadrotorCrashMonitor(CrashMonitor):
    """Crash / envelope tests for quadrotor flights (thresholds are documented choices).

    * non-finite truth state;
    * ground: altitude ``-z`` below ``min_altitude_m`` (0 m, the ground plane);
    * attitude: ``|phi|`` or ``|theta|`` above ``max_attitude_rad`` (60 deg; the
      3-2-1 Euler angles are singular at 90 deg pitch);
    * lost tracking: position error above ``max_position_error_m`` (1 m);
    * model envelope: speed above ``max_speed_mps`` (4 m/s, the range of Förster's
      linear rotor-drag fit is low speed), body-rate norm above ``max_rate_rps``
      (20 rad/s, rotor gyroscopic effects are not modelled), or a rotor speed outside
      ``[0, omega_max]`` (by more than 1e-6 relative).

    ``omega_max`` (rad/s): the plant's (the Crazyflie default; :func:`quadrotor_scenario` sets it
    from the plant's parameters).
    """

    max_position_error_m: float = 1.0
    max_attitude_rad: float = 60.0 * _DEG
    min_altitude_m: float = 0.0
    max_speed_mps: float = 4.0
    max_rate_rps: float = 20.0
    omega_max: float = OMEGA_MAX

    def check(self, s, x, e):
        pos_err = jnp.sqrt(jnp.sum(e[0:3] ** 2))
        speed = jnp.sqrt(jnp.sum(s[3:6] ** 2))
        rate = jnp.sqrt(jnp.sum(s[9:12] ** 2))
        om = s[12:16]
        tol = 1e-6 * self.omega_max
        rotors = jnp.any(om < -tol) | jnp.any(om > self.omega_max + tol)
        envelope = (speed > self.max_speed_mps) | (rate > self.max_rate_rps) | rotors
        code = jnp.int32(0)
        code = jnp.where(envelope, CRASH_ENVELOPE, code)
        code = jnp.where(pos_err > self.max_position_error_m, CRASH_TRACKING, code)
        code = jnp.where((jnp.abs(s[6]) > self.max_attitude_rad) | (jnp.abs(s[7]) > self.max_attitude_rad),
                         CRASH_ATTITUDE, code)
        code = jnp.where(-s[2] < self.min_altitude_m, CRASH_GROUND, code)
        code = jnp.where(jnp.all(jnp.isfinite(s)), code, CRASH_NONFINITE)
        return code.astype(jnp.int32)
