"""The paper's helicopter test path (Figure 5) and the desired state (eqs. 14, 15).

Path
----
Vertical rise, climbing forward flight north, left turn (west), U-turn
(south, then east), forward flight to hover; NED, ft, z down. Built from the
corner polyline ``PAPER_CORNERS`` with every corner rounded by a circular fillet
(radii ``PAPER_FILLET_RADII``). Its 12 numbered waypoints are the start, the
ten line/arc junctions and the end (``ReferencePath.waypoints``):

    1 (  0,    0, -100)  start, hover at 100 ft
    2 (  0,    0, -119)  vertical rise ends, pull-over arc (R 50)
    3 ( 28,    0, -164)  climbing forward flight north
    4 ( 79,    0, -189)  level-off arc (R 100)
    5 (124,    0, -200)  level flight north
    6 (150,    0, -200)  left turn (R 50)
    7 (200,  -50, -200)  flight west
    8 (200, -130, -200)  U-turn, first quarter (R 70)
    9 (130, -200, -200)  short leg south
   10 (120, -200, -200)  U-turn, second quarter (R 70)
   11 ( 50, -130, -200)  flight east, decelerating to
   12 ( 50,  -30, -200)  hover at 200 ft

all inside x in [0, 200], y in [-200, 0], z in [-200, -100] (a 200 x 200 x 100 ft
box, altitude 100 to 200 ft). Length 692.96 ft.

Timing and acceleration bound
-----------------------------
The target moves along the path with a trapezoidal speed profile: from rest at
constant ``ramp_accel`` up to ``speed``, constant ``speed``, constant
deceleration to rest at the end point, then holds for ``hold`` seconds. With
fillets of radius >= ``R_min = 50 ft`` the target's inertial acceleration is
bounded by ``accel_bound = sqrt(ramp_accel^2 + (speed^2 / R_min)^2)`` (the
tangential part ``s''`` and the centripetal part ``s'^2 kappa`` are orthogonal),
with continuous velocity everywhere, no jumps. Defaults: 20 ft/s, 4 ft/s^2 ramps,
4 s final hold: centripetal 8 ft/s^2 (0.25 g) on the 50 ft arcs, 8.94 ft/s^2
bound, 43.65 s in all, 450 samples of 0.097 s. The geometry is fixed; the
centripetal part grows as speed^2 (18 ft/s^2 at 30 ft/s). If
``speed^2 > ramp_accel * length`` the profile becomes triangular with peak
speed ``sqrt(ramp_accel * length)``.

Desired heading: along the horizontal velocity where the path has a horizontal
tangent; held (the value of the neighbouring forward-flight segment) through the
vertical rise and the final hover; unwrapped, accumulating -270 deg (north 0,
west -90, south -180, east -270). It is a function of the arc length, so it is
continuous in time.

Desired state
-------------
:func:`desired_state` is eq. 14, ``x_des = T(x) x_tar``: the target's NED velocity
rotated into the body frame through the current attitude of ``x`` for (u, v, w),
roll and pitch at the hover trim attitude, zero rates, the desired heading, the
target position. :func:`tracking_error` wraps the yaw error to (-pi, pi];
:func:`error_jacobian` is eq. 15, ``de/dx = I - d(T(x) x_tar)/dx`` by forward
mode.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax import pytree
from mpnc_jax.systems.base import Task
from mpnc_jax.systems.helicopter.design import (
    IP, IPHI, IPSI, IQ, IR, ITHETA, IU, IV, IW, IX, IY, IZ, N_X, rotation_body_to_ned, safe_sinc,
)

__all__ = [
    "PAPER_CORNERS", "PAPER_FILLET_RADII", "PAPER_DT",
    "ReferencePath", "paper_path", "paper_path_length", "paper_max_speed", "n_samples",
    "wrap_angle", "desired_state", "tracking_error", "error_jacobian", "PathTask",
]

#: The paper's sample time, s.
PAPER_DT = 0.097

#: Corner polyline of the test path, NED ft (see module docstring).
PAPER_CORNERS = np.array([
    [0.0, 0.0, -100.0],      # start
    [0.0, 0.0, -150.0],      # vertical rise -> climbing forward flight
    [100.0, 0.0, -200.0],    # climb -> level
    [200.0, 0.0, -200.0],    # left turn: north -> west
    [200.0, -200.0, -200.0],  # U-turn: west -> south
    [50.0, -200.0, -200.0],  # U-turn: south -> east
    [50.0, -30.0, -200.0],   # final hover point
])
#: Fillet radius at each interior corner, ft.
PAPER_FILLET_RADII = np.array([50.0, 100.0, 50.0, 70.0, 70.0])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _fillet_geometry(corners: np.ndarray, radii: np.ndarray):
    """Line/arc segments of a polyline with filleted corners (numpy, construction time).

    Returns per-segment arrays: start arc length (K+1,), start point (K, 3),
    start unit tangent (K, 3), unit normal toward the arc centre (K, 3; zero for
    lines), curvature (K,), heading at the start (K,) and heading rate per unit
    arc length (K,); plus the junction points (waypoints).
    """
    corners = np.asarray(corners, float)
    radii = np.asarray(radii, float)
    if corners.ndim != 2 or corners.shape[1] != 3 or len(corners) < 2:
        raise ValueError(f"corners must be (M >= 2, 3), got {corners.shape}")
    if radii.shape != (len(corners) - 2,):
        raise ValueError(f"radii must be ({len(corners) - 2},), got {radii.shape}")
    legs = np.diff(corners, axis=0)
    leg_len = np.linalg.norm(legs, axis=1)
    if np.any(leg_len <= 0):
        raise ValueError("corners: repeated point")
    d = legs / leg_len[:, None]
    # Tangent length of each interior fillet.
    ang = np.arccos(np.clip(np.sum(d[:-1] * d[1:], axis=1), -1.0, 1.0))
    if np.any(ang > np.pi - 1e-9):
        raise ValueError("corners: reversal (180 deg corner) cannot be filleted")
    tan_len = radii * np.tan(ang / 2)
    used = np.concatenate([[0.0], tan_len]) + np.concatenate([tan_len, [0.0]])
    if np.any(used > leg_len + 1e-9):
        raise ValueError(f"fillets overlap: tangent lengths {used} exceed legs {leg_len}")

    segs = []  # (p0, t0, n0, kappa, length)
    points = [corners[0]]
    p = corners[0]
    for i in range(len(legs)):
        end = corners[i + 1] - (tan_len[i] * d[i] if i < len(tan_len) else 0.0)
        length = np.linalg.norm(end - p)
        if length > 1e-9:
            segs.append((p, d[i], np.zeros(3), 0.0, length))
            points.append(end)
        p = end
        if i < len(tan_len) and ang[i] > 1e-12:
            n0 = _unit(d[i + 1] - np.dot(d[i + 1], d[i]) * d[i])
            segs.append((p, d[i], n0, 1.0 / radii[i], radii[i] * ang[i]))
            p = corners[i + 1] + tan_len[i] * d[i + 1]
            points.append(p)

    p0 = np.array([s[0] for s in segs])
    t0 = np.array([s[1] for s in segs])
    n0 = np.array([s[2] for s in segs])
    kappa = np.array([s[3] for s in segs])
    length = np.array([s[4] for s in segs])
    s_break = np.concatenate([[0.0], np.cumsum(length)])

    # Heading: horizontal arcs turn it linearly in arc length (rate kappa * b_z,
    # b = t0 x n0, positive = nose right about z down); lines and vertical-plane
    # arcs keep it. Other arcs (climbing turns) are not supported.
    bz = np.cross(t0, n0)[:, 2]
    horiz_arc = (kappa > 0) & (np.abs(np.abs(bz) - 1.0) < 1e-9)
    vert_arc = (kappa > 0) & (np.abs(bz) < 1e-9)
    if np.any((kappa > 0) & ~horiz_arc & ~vert_arc):
        raise ValueError("only horizontal and vertical-plane fillets are supported")
    dpsi = np.where(horiz_arc, kappa * bz, 0.0)
    # Segments whose horizontal tangent is defined somewhere fix the heading.
    t_end = np.where((kappa > 0)[:, None],
                     np.cos(kappa * length)[:, None] * t0 + np.sin(kappa * length)[:, None] * n0, t0)
    h_start = np.linalg.norm(t0[:, :2], axis=1) > 1e-9
    h_end = np.linalg.norm(t_end[:, :2], axis=1) > 1e-9
    first = next(k for k in range(len(segs)) if h_start[k] or h_end[k])
    tdir = t0[first] if h_start[first] else t_end[first]
    psi = math.atan2(tdir[1], tdir[0]) - (dpsi[first] * length[first] if not h_start[first] else 0.0)
    psi0 = np.empty(len(segs))
    for k in range(len(segs)):
        if k > first and h_start[k]:
            # Continuity check against the geometric tangent.
            ref = math.atan2(t0[k, 1], t0[k, 0])
            if abs((psi - ref + np.pi) % (2 * np.pi) - np.pi) > 1e-9:
                raise ValueError(f"heading bookkeeping broke at segment {k}: {psi} vs {ref}")
        psi0[k] = psi
        psi = psi + dpsi[k] * length[k]
    return s_break, p0, t0, n0, kappa, psi0, dpsi, np.array(points)


class ReferencePath(pytree.PyTreeNode):
    """A filleted polyline flown with a trapezoidal speed profile; a frozen pytree.

    Leaves: ``speed`` (ft/s), ``ramp_accel`` (ft/s^2), ``hold`` (s, hover at the
    end) and the fixed geometry arrays (K segments). Build with :func:`paper_path`.
    Methods work under ``jit``/``vmap`` (e.g. vmap a function of ``speed`` that
    calls ``paper_path(speed)``); no Python branching on traced values.
    """

    speed: jax.Array
    ramp_accel: jax.Array
    hold: jax.Array
    s_break: jax.Array   # (K+1,) arc length at segment starts, ft
    p0: jax.Array        # (K, 3) segment start point, NED ft
    t0: jax.Array        # (K, 3) unit tangent at segment start
    n0: jax.Array        # (K, 3) unit normal toward the arc centre (0 for lines)
    kappa: jax.Array     # (K,) curvature, 1/ft
    psi0: jax.Array      # (K,) desired heading at segment start, rad (unwrapped)
    dpsi: jax.Array      # (K,) heading change per ft of arc length, rad/ft
    waypoints: jax.Array  # (P, 3) numbered waypoints (junctions), NED ft
    r_min: float = pytree.field(pytree_node=False, default=50.0)

    @property
    def length(self) -> jax.Array:
        """Total path length, ft."""
        return self.s_break[-1]

    def _profile(self):
        L, a = self.length, self.ramp_accel
        vp = jnp.minimum(self.speed, jnp.sqrt(a * L))
        t_ramp = vp / a
        t_move = L / vp + t_ramp
        return vp, t_ramp, t_move

    @property
    def duration(self) -> jax.Array:
        """Moving time plus the final hover hold, s."""
        return self._profile()[2] + self.hold

    @property
    def accel_bound(self) -> jax.Array:
        """Upper bound on the target's inertial acceleration, ft/s^2."""
        vp = self._profile()[0]
        return jnp.sqrt(self.ramp_accel ** 2 + (vp ** 2 / self.r_min) ** 2)

    def arc_length(self, t) -> tuple[jax.Array, jax.Array, jax.Array]:
        """``(s, s_dot, s_ddot)`` at time ``t`` (s; scalar), ft, ft/s, ft/s^2."""
        t = jnp.asarray(t, dtype=self.s_break.dtype)
        L, a = self.length, self.ramp_accel
        vp, t_ramp, t_move = self._profile()
        tc = jnp.clip(t, 0.0, t_move)
        tau = t_move - tc
        up, down = tc < t_ramp, tc > t_move - t_ramp
        s = jnp.where(up, 0.5 * a * tc ** 2,
                      jnp.where(down, L - 0.5 * a * tau ** 2, 0.5 * a * t_ramp ** 2 + vp * (tc - t_ramp)))
        sd = jnp.where(up, a * tc, jnp.where(down, a * tau, vp))
        moving = (t >= 0.0) & (t <= t_move)
        sdd = jnp.where(moving, jnp.where(up, a, jnp.where(down, -a, 0.0)), 0.0)
        return s, sd, sdd

    def _geometry(self, s):
        """Point, unit tangent, curvature vector (d2p/ds2) and heading at arc length s."""
        K = self.p0.shape[0]
        k = jnp.clip(jnp.searchsorted(self.s_break, s, side="right") - 1, 0, K - 1)
        sig = s - self.s_break[k]
        kap = self.kappa[k]
        t0, n0 = self.t0[k], self.n0[k]
        ks = kap * sig
        h = safe_sinc(0.5 * ks)
        pos = self.p0[k] + sig * safe_sinc(ks) * t0 + (0.5 * kap * sig ** 2 * h * h) * n0
        tan = jnp.cos(ks) * t0 + jnp.sin(ks) * n0
        curv = kap * (-jnp.sin(ks) * t0 + jnp.cos(ks) * n0)
        psi = self.psi0[k] + self.dpsi[k] * sig
        return pos, tan, curv, psi

    def target(self, t) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Target at time t (s, scalar): ``(pos_ned (3,) ft, vel_ned (3,) ft/s, psi_des rad)``."""
        s, sd, _ = self.arc_length(t)
        pos, tan, _, psi = self._geometry(s)
        return pos, sd * tan, psi

    def target_acceleration(self, t) -> jax.Array:
        """Target inertial acceleration ``(3,)`` at time t, ft/s^2 (analytic)."""
        s, sd, sdd = self.arc_length(t)
        _, tan, curv, _ = self._geometry(s)
        return sdd * tan + sd ** 2 * curv


def paper_path(speed=20.0, ramp_accel=4.0, hold=4.0) -> ReferencePath:
    """The paper's Figure 5 test path (module docstring) at target ``speed`` (ft/s).

    ``ramp_accel`` (ft/s^2): start/stop acceleration; ``hold`` (s): final hover.
    Scalars may be traced (vmap over speeds).
    """
    for name, val in (("speed", speed), ("ramp_accel", ramp_accel)):
        if pytree.is_concrete(val) and not (np.ndim(val) == 0 and float(val) > 0 and np.isfinite(float(val))):
            raise ValueError(f"paper_path: {name} must be a finite positive scalar, got {val!r}")
    if pytree.is_concrete(hold) and not (np.ndim(hold) == 0 and float(hold) >= 0):
        raise ValueError(f"paper_path: hold must be a scalar >= 0, got {hold!r}")
    s_break, p0, t0, n0, kappa, psi0, dpsi, pts = _fillet_geometry(PAPER_CORNERS, PAPER_FILLET_RADII)
    f = jnp.result_type(float)
    arr = lambda v: jnp.asarray(v, dtype=f)  # noqa: E731
    return ReferencePath(
        speed=arr(speed), ramp_accel=arr(ramp_accel), hold=arr(hold),
        s_break=arr(s_break), p0=arr(p0), t0=arr(t0), n0=arr(n0), kappa=arr(kappa),
        psi0=arr(psi0), dpsi=arr(dpsi), waypoints=arr(pts),
        r_min=float(PAPER_FILLET_RADII.min()),
    )


def paper_path_length() -> float:
    """Arc length of the paper's test path, ft (692.96)."""
    return float(_fillet_geometry(PAPER_CORNERS, PAPER_FILLET_RADII)[0][-1])


def paper_max_speed(ramp_accel: float = 4.0) -> float:
    """Highest target speed the paper path's profile reaches, ft/s: ``sqrt(ramp_accel * length)``.

    Above it the trapezoidal profile is triangular and peaks at this value, so a
    requested ``speed`` beyond it would not be flown (52.64 ft/s with the default
    4 ft/s^2 ramps).
    """
    return math.sqrt(float(ramp_accel) * paper_path_length())


_duration = jax.jit(lambda path: path.duration)


def n_samples(path: ReferencePath, dt: float = PAPER_DT) -> int:
    """Number of samples of ``dt`` (s) covering ``path.duration``: ``ceil(duration / dt)``.

    Needs a concrete path (it sizes a ``lax.scan``).
    """
    return int(math.ceil(float(_duration(path)) / float(dt) - 1e-9))


def wrap_angle(a: jax.Array) -> jax.Array:
    """Wrap to (-pi, pi]; derivative 1 (almost everywhere)."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2.0 * jnp.pi)


def desired_state(x: jax.Array, target, trim_attitude) -> jax.Array:
    """Eq. 14, ``x_des = T(x) x_tar`` (12,), controller order.

    Args:
      x: (12,) current controller state; its attitude (theta, phi, psi) projects
        the target velocity into the body frame.
      target: ``(pos_ned (3,), vel_ned (3,), psi_des)`` from ``ReferencePath.target``.
      trim_attitude: ``(theta_trim, phi_trim)``, rad: the hover trim pitch and
        roll (about +4.5 and -2 deg), the roll/pitch reference.

    Returns:
      x_des with (u, v, w) = R_nb(psi, theta, phi)^T vel_ned, (p, q, r) = 0,
      (theta, phi) = trim attitude, psi = psi_des, (x, y, z) = pos_ned.
    """
    x = jnp.asarray(x)
    if x.shape != (N_X,):
        raise ValueError(f"desired_state: x must be ({N_X},), got {x.shape}")
    pos, vel, psi_des = target
    pos, vel = jnp.asarray(pos), jnp.asarray(vel)
    if pos.shape != (3,) or vel.shape != (3,) or jnp.ndim(psi_des) != 0:
        raise ValueError("desired_state: target must be (pos (3,), vel (3,), psi scalar)")
    theta_trim, phi_trim = trim_attitude
    vb = rotation_body_to_ned(x[IPSI], x[ITHETA], x[IPHI]).T @ vel
    zero = jnp.zeros((), x.dtype)
    out = [zero] * N_X
    out[IU], out[IV], out[IW] = vb[0], vb[1], vb[2]
    out[IP] = out[IQ] = out[IR] = zero
    out[ITHETA] = jnp.asarray(theta_trim, x.dtype)
    out[IPHI] = jnp.asarray(phi_trim, x.dtype)
    out[IPSI] = jnp.asarray(psi_des, x.dtype)
    out[IX], out[IY], out[IZ] = pos[0], pos[1], pos[2]
    return jnp.stack([jnp.asarray(o, x.dtype) for o in out])


def tracking_error(x: jax.Array, x_des: jax.Array) -> jax.Array:
    """``e = x - x_des`` (12,) with the yaw error wrapped to (-pi, pi]."""
    x, x_des = jnp.asarray(x), jnp.asarray(x_des)
    if x.shape != (N_X,) or x_des.shape != (N_X,):
        raise ValueError(f"tracking_error: need ({N_X},) vectors, got {x.shape}, {x_des.shape}")
    e = x - x_des
    return e.at[IPSI].set(wrap_angle(e[IPSI]))


def error_jacobian(x: jax.Array, target, trim_attitude) -> jax.Array:
    """Eq. 15, ``de/dx = I - d(T(x) x_tar)/dx`` (12, 12), by ``jax.jacfwd``.

    Only the (u, w, v) rows differ from I, in the (theta, phi, psi) columns.
    """
    return jax.jacfwd(lambda y: tracking_error(y, desired_state(y, target, trim_attitude)))(x)


class PathTask(Task):
    """The test path as a :class:`mpnc_jax.systems.base.Task`: target sampled at ``k dt``.

    Metrics read the inertial position ``x[9:12]`` (ft) and heading ``x[8]``.
    """

    path: ReferencePath
    trim_attitude: jax.Array  # (2,) theta_trim, phi_trim, rad
    dt: float = pytree.field(pytree_node=False, default=PAPER_DT)

    position_index = (IX, IY, IZ)
    heading_index = IPSI
    position_units = "ft"

    def desired(self, x, k):
        return desired_state(x, self.path.target(k * self.dt), (self.trim_attitude[0], self.trim_attitude[1]))

    def error(self, x, x_des):
        return tracking_error(x, x_des)
