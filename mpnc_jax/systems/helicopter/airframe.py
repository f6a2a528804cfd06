"""Airframe aerodynamics: fuselage, horizontal stabilator, vertical fin (body axes).

All forms are smooth at zero airspeed: ``|x|`` is ``sqrt(x^2 + eps^2)`` and the
surfaces' angle of attack is ``(normal velocity)/sqrt(V^2 + eps^2)`` (the sine
of the flow angle) instead of an ``atan2``; loads scale with ``V^2`` so they and
their gradients vanish at rest.

Fuselage: ``F = -1/2 rho (f_x |u|u, f_y |v|v, f_z |w_d| w_d)`` at the fuselage
aerodynamic centre, with ``w_d = w - k_downwash lambda0 Omega R`` (the rotor
wake impinging on the fuselage: the hover download), plus an unstable pitching
moment ``1/2 rho M_alpha u w`` (about ``q_dyn M_alpha alpha`` at small alpha).
Stabilator: lift ``Z = -1/2 rho S_h a_h sat(alpha_h) V^2`` with
``alpha_h = (w_h - eps_h lambda0 Omega R + i_h u_h)/V``. Fin: side force
``Y = -1/2 rho S_v a_v sat(v_f/V) V^2``.
"""
from __future__ import annotations

import jax.numpy as jnp

from mpnc_jax.systems.helicopter.params import HelicopterParams
from mpnc_jax.systems.helicopter.rotor import soft_sat


def _point_velocity(vel, omega, rx, ry, rz):
    return (vel[0] + omega[1] * rz - omega[2] * ry,
            vel[1] + omega[2] * rx - omega[0] * rz,
            vel[2] + omega[0] * ry - omega[1] * rx)


def _moment(rx, ry, rz, F):
    return jnp.stack([ry * F[2] - rz * F[1], rz * F[0] - rx * F[2], rx * F[1] - ry * F[0]])


def airframe(p: HelicopterParams, vel, omega, lambda0, rho):
    """Airframe force (3,) lb and moment about the CG (3,) ft lb, body axes.

    ``lambda0``: main-rotor uniform inflow (the wake that hits fuselage and tail).
    """
    eps2 = p.air_eps ** 2
    vi = lambda0 * p.Omega * p.R
    q = 0.5 * rho

    # fuselage
    u, v, w = _point_velocity(vel, omega, p.r_fus_x, 0.0, p.r_fus_z)
    wd = w - p.k_downwash * vi
    Ff = -q * jnp.stack([p.f_x * jnp.sqrt(u * u + eps2) * u,
                         p.f_y * jnp.sqrt(v * v + eps2) * v,
                         p.f_z * jnp.sqrt(wd * wd + eps2) * wd])
    Mf = _moment(p.r_fus_x, 0.0, p.r_fus_z, Ff)
    Mf = Mf + jnp.stack([jnp.zeros_like(u), q * p.fus_M_alpha * u * w, jnp.zeros_like(u)])

    # stabilator
    uh, vh, wh = _point_velocity(vel, omega, p.r_stab_x, 0.0, p.r_stab_z)
    weff = wh - p.eps_h * vi
    V2 = uh * uh + weff * weff
    Vh = jnp.sqrt(V2 + eps2)
    Zh = -q * p.S_h * p.a_h * soft_sat((weff + p.i_h * uh) / Vh, p.surf_alpha_max) * V2
    Fh = jnp.stack([jnp.zeros_like(Zh), jnp.zeros_like(Zh), Zh])
    Mh = _moment(p.r_stab_x, 0.0, p.r_stab_z, Fh)

    # fin
    uv, vv, wv = _point_velocity(vel, omega, p.r_fin_x, 0.0, p.r_fin_z)
    V2v = uv * uv + vv * vv
    Vv = jnp.sqrt(V2v + eps2)
    Yv = -q * p.S_v * p.a_v * soft_sat(vv / Vv, p.surf_alpha_max) * V2v
    Fv = jnp.stack([jnp.zeros_like(Yv), Yv, jnp.zeros_like(Yv)])
    Mv = _moment(p.r_fin_x, 0.0, p.r_fin_z, Fv)

    return Ff + Fh + Fv, Mf + Mh + Mv
