"""The quadrotor's 3-D test path: a climbing figure-eight, as a :class:`Task`.

Geometry (NED, m), phase ``sigma`` from 0 to 2 pi (one figure-eight)::

    x = x0 + A sin(sigma)                       north, half-length A
    y = y0 + B sin(2 sigma)                     east, half-width B
    z = z0 - climb * S(sigma / 2 pi)            climbs by ``climb`` (z down)
    psi_des = yaw_amp * sin(sigma)              heading sweep, rad

``S(t) = 3 t^2 - 2 t^3`` (zero slope at both ends). Timing: the phase rate
``sigma'`` rises from 0 to ``omega = 2 pi / period`` over ``ramp`` seconds along the
smooth step ``3 tau^2 - 2 tau^3``, stays there, falls back to 0 over the last
``ramp`` seconds (total moving time ``period + ramp``), then the target holds for
``hold`` seconds. ``sigma''`` is continuous and bounded, so the target velocity is
C^1 and its acceleration is continuous and bounded (:attr:`FigureEightPath.accel_bound`).
Defaults: A = 1.5 m, B = 0.75 m, climb 1 m, start 1 m above ground, period 5 s,
ramp 2 s, hold 2 s (9 s, 450 samples of 0.02 s), peak speed about 2.7 m/s, peak
acceleration 5.0 m/s^2 (about 27 deg of tilt), yaw sweep +-1.5 rad (+-86 deg: a
hover LQ gain designed at the initial heading degrades badly there, the SDRE
re-solves at the current heading).

Speed parameter (``mpnc ... --system quadrotor --speed V``, ``mpnc sweep``): ``speed``
(:attr:`FigureEightPath.speed`) is the cruise speed through the figure-eight's crossing
point, ``omega sqrt(A^2 + 4 B^2)`` m/s (2.67 m/s for the defaults; the path's peak speed
is 0.6 % higher, where the climb adds to it). :func:`figure_eight` with ``speed=V``
scales the moving time: ``period = 2 pi sqrt(A^2 + 4 B^2) / V`` and ``ramp = 0.4 period``
(the default ratio 2 s / 5 s), so the geometry is the same, velocities scale with ``V``
and accelerations with ``V^2``; the final hold stays ``hold`` seconds.

Desired state (controller order, ``x_des`` does not depend on ``x``):
target position and NED velocity; roll and pitch from differential flatness (the
attitude whose thrust axis delivers the target acceleration at the desired
heading: ``R e3 ~ g e3 - a``); heading ``psi_des``; body rates ``(0, 0, psi_des')``
(exact at level attitude; the small roll/pitch rates of the flat trajectory are
left to feedback). :meth:`FigureEightTask.error` wraps the yaw error to (-pi, pi].
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from mpnc_jax import pytree
from mpnc_jax.systems.base import Task

__all__ = ["FigureEightPath", "FigureEightTask", "figure_eight", "period_for_speed", "wrap_angle", "n_samples",
           "DEFAULT_SPEED", "RAMP_RATIO"]


def wrap_angle(a: jax.Array) -> jax.Array:
    """Wrap to (-pi, pi]; derivative 1 almost everywhere."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2.0 * jnp.pi)


class FigureEightPath(pytree.PyTreeNode):
    """Climbing figure-eight (module docstring); every field a leaf (vmap over them).

    start (3,) NED m; half_length, half_width, climb m; yaw_amp rad; period, ramp, hold s; g m/s^2.
    """

    start: jax.Array
    half_length: jax.Array
    half_width: jax.Array
    climb: jax.Array
    yaw_amp: jax.Array
    period: jax.Array
    ramp: jax.Array
    hold: jax.Array
    g: jax.Array

    @property
    def omega(self) -> jax.Array:
        """Cruise phase rate, rad/s."""
        return 2.0 * jnp.pi / self.period

    @property
    def speed(self) -> jax.Array:
        """Cruise speed through the crossing point, ``omega sqrt(A^2 + 4 B^2)``, m/s."""
        return self.omega * jnp.sqrt(self.half_length**2 + 4.0 * self.half_width**2)

    @property
    def waypoints(self) -> jax.Array:
        """``(4, 3)`` NED m, for plots: the start, the two lobe tips (north, south), the end."""
        pts = [self._geometry(jnp.asarray(sig, self.period.dtype))[0]
               for sig in (0.0, 0.5 * math.pi, 1.5 * math.pi, 2.0 * math.pi)]
        return jnp.stack(pts)

    @property
    def t_move(self) -> jax.Array:
        """Moving time ``period + ramp``, s."""
        return self.period + self.ramp

    @property
    def duration(self) -> jax.Array:
        """Moving time plus the final hold, s."""
        return self.t_move + self.hold

    def phase(self, t) -> tuple[jax.Array, jax.Array, jax.Array]:
        """``(sigma, sigma', sigma'')`` at time ``t`` (s), rad, rad/s, rad/s^2."""
        t = jnp.asarray(t, self.period.dtype)
        w, T = self.omega, self.ramp
        tm = self.t_move
        tc = jnp.clip(t, 0.0, tm)
        up, down = tc < T, tc > tm - T
        tau_u = tc / T
        tau_d = (tm - tc) / T
        ramp_s = lambda tau: w * T * (tau**3 - 0.5 * tau**4)        # noqa: E731
        ramp_r = lambda tau: w * (3 * tau**2 - 2 * tau**3)          # noqa: E731
        ramp_a = lambda tau: (w / T) * (6 * tau - 6 * tau**2)       # noqa: E731
        s_mid = ramp_s(1.0) + w * (tc - T)
        sig = jnp.where(up, ramp_s(tau_u), jnp.where(down, 2.0 * jnp.pi - ramp_s(tau_d), s_mid))
        sd = jnp.where(up, ramp_r(tau_u), jnp.where(down, ramp_r(tau_d), w))
        sdd = jnp.where(up, ramp_a(tau_u), jnp.where(down, -ramp_a(tau_d), 0.0))
        moving = (t >= 0.0) & (t <= tm)
        return sig, jnp.where(moving, sd, 0.0), jnp.where(moving, sdd, 0.0)

    def _geometry(self, sig):
        """Position, d/dsigma, d2/dsigma2 (3,) each, and psi, dpsi/dsigma."""
        A, B, c = self.half_length, self.half_width, self.climb
        q = sig / (2.0 * jnp.pi)
        pos = self.start + jnp.stack([A * jnp.sin(sig), B * jnp.sin(2 * sig), -c * (3 * q**2 - 2 * q**3)])
        d1 = jnp.stack([A * jnp.cos(sig), 2 * B * jnp.cos(2 * sig), -c * (6 * q - 6 * q**2) / (2 * jnp.pi)])
        d2 = jnp.stack([-A * jnp.sin(sig), -4 * B * jnp.sin(2 * sig), -c * (6 - 12 * q) / (2 * jnp.pi) ** 2])
        return pos, d1, d2, self.yaw_amp * jnp.sin(sig), self.yaw_amp * jnp.cos(sig)

    def target(self, t):
        """``(pos (3,) m, vel (3,) m/s, acc (3,) m/s^2, psi rad, psi' rad/s)`` at time ``t`` (s)."""
        sig, sd, sdd = self.phase(t)
        pos, d1, d2, psi, dpsi = self._geometry(sig)
        return pos, d1 * sd, d2 * sd**2 + d1 * sdd, psi, dpsi * sd

    def accel_bound(self, n: int = 2001) -> float:
        """Largest target acceleration norm on a fine time grid, m/s^2 (eager)."""
        ts = jnp.linspace(0.0, self.duration, n)
        acc = jax.vmap(lambda t: self.target(t)[2])(ts)
        return float(jnp.max(jnp.linalg.norm(acc, axis=1)))


#: Moving-time ratio ``ramp / period`` kept when the path is given by its speed.
RAMP_RATIO = 0.4


def period_for_speed(speed: float, half_length: float = 1.5, half_width: float = 0.75) -> float:
    """Cruise period (s) giving crossing-point speed ``speed`` (m/s): ``2 pi sqrt(A^2 + 4 B^2) / speed``."""
    speed = float(speed)
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"figure_eight: speed must be finite and positive, got {speed}")
    return 2.0 * math.pi * math.hypot(float(half_length), 2.0 * float(half_width)) / speed


#: Crossing-point speed of the default path (period 5 s), m/s (about 2.67).
DEFAULT_SPEED = 2.0 * math.pi * math.hypot(1.5, 1.5) / 5.0


def figure_eight(start=(0.0, 0.0, -1.0), half_length=1.5, half_width=0.75, climb=1.0, yaw_amp=1.5,
                 period=5.0, ramp=2.0, hold=2.0, g=9.81, *, speed=None) -> FigureEightPath:
    """The default test path (module docstring); ``start`` NED m (z = -1: 1 m above ground).

    ``speed`` (m/s, optional): set the crossing-point speed instead of ``period`` and
    ``ramp`` (``period = period_for_speed(speed)``, ``ramp = RAMP_RATIO period``; both
    arguments are then ignored).
    """
    if speed is not None:
        period = period_for_speed(speed, half_length, half_width)
        ramp = RAMP_RATIO * period
    if not (float(period) > 0 and 0 < float(ramp) <= float(period) and float(hold) >= 0):
        raise ValueError(f"figure_eight: need period > 0, 0 < ramp <= period, hold >= 0; got {period}, {ramp}, {hold}")
    f = jnp.result_type(float)
    a = lambda v: jnp.asarray(v, f)  # noqa: E731
    return FigureEightPath(a(start), a(half_length), a(half_width), a(climb), a(yaw_amp),
                           a(period), a(ramp), a(hold), a(g))


def n_samples(path: FigureEightPath, dt: float) -> int:
    """``ceil(duration / dt)`` samples (needs a concrete path)."""
    return int(math.ceil(float(path.duration) / float(dt) - 1e-9))


def flat_attitude(acc: jax.Array, psi: jax.Array, g) -> tuple[jax.Array, jax.Array]:
    """Roll and pitch (rad) whose thrust axis gives NED acceleration ``acc (3,)`` at heading ``psi``.

    Thrust along body -z: ``-(T/m) R e3 + g e3 = acc``, so ``R e3 = b = (g e3 - acc)/|.|``;
    with ``Rz(psi)' b = (cphi stheta, -sphi, cphi ctheta)``: ``phi = -asin(b_y')``,
    ``theta = atan2(b_x', b_z')``.
    """
    b = jnp.stack([-acc[0], -acc[1], g - acc[2]])
    b = b / jnp.linalg.norm(b)
    c, s = jnp.cos(psi), jnp.sin(psi)
    bx, by = c * b[0] + s * b[1], -s * b[0] + c * b[1]
    return -jnp.arcsin(by), jnp.arctan2(bx, b[2])


class FigureEightTask(Task):
    """The figure-eight as a :class:`mpnc_jax.systems.base.Task`, target sampled at ``k dt``.

    ``position_index = (0, 1, 2)`` and ``heading_index = 8`` locate NED position (m)
    and heading (rad) in the controller state / tracking error (for metrics and the
    heading-scheduled LQ); ``position_units = "m"``, ``position_frame = "NED"`` and
    :attr:`waypoints` are for plots.
    """

    path: FigureEightPath
    dt: float = pytree.field(pytree_node=False, default=0.02)
    position_index: tuple = pytree.field(pytree_node=False, default=(0, 1, 2))
    heading_index: int = pytree.field(pytree_node=False, default=8)

    position_units = "m"
    position_frame = "NED"

    @property
    def waypoints(self) -> jax.Array:
        """The path's numbered points for plots (:attr:`FigureEightPath.waypoints`), NED m."""
        return self.path.waypoints

    def desired_at(self, t, dtype=None) -> jax.Array:
        """``x_des (12,)`` at time ``t`` (s)."""
        pos, vel, acc, psi, dpsi = self.path.target(t)
        phi, theta = flat_attitude(acc, psi, self.path.g)
        z = jnp.zeros_like(psi)
        x = jnp.concatenate([pos, vel, jnp.stack([phi, theta, psi, z, z, dpsi])])
        return x if dtype is None else x.astype(dtype)

    def desired(self, x, k):
        return self.desired_at(k * self.dt, x.dtype)

    def error(self, x, x_des):
        e = x - x_des
        i = self.heading_index
        return e.at[i].set(wrap_angle(e[i]))
