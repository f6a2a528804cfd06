"""Canted tail rotor: Bailey-coefficient thrust with uniform inflow (lag or quasi-steady).

Thrust direction ``n = (0, cos cant, -sin cant)`` in body axes: to the right and
up. Sign convention of ``thetaT`` (tail collective at 0.75 R_T): positive
``thetaT`` increases the thrust along ``n``, which pushes the tail to the right
and yaws the nose LEFT (negative r); the hover trim value is positive (it
balances the nose-right torque reaction of the counter-clockwise main rotor).

Inflow ``lambdaT`` (positive through the disc along ``-n``, i.e. leftwards):
momentum balance ``C_TT = 2 lambdaT V_TT`` with
``V_TT = sqrt(mu^2 + (lambdaT - mu_zT)^2)``. Either as a first-order lag
(``lambdaT_dot = (C_TT/(2 V_TT) - lambdaT)/tau_T``, ``tau_T = (128/(75 pi)) /
(2 Omega_T V_TT)``, a pole near -120 rad/s) or quasi-steady (4 Newton iterations from the exact
hover root; relative momentum residual below 2e-6 from 0 to 160 ft/s; smooth and
differentiable; default, see params).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp

from mpnc_jax.systems.helicopter.params import HelicopterParams

_N_NEWTON = 4


class TailOut(NamedTuple):
    """force_body (3,) lb; moment_body (3,) ft lb about the CG; lambda_qs: quasi-steady
    inflow; lambda_dot: lag-model rate (1/s) at the given state inflow; thrust lb;
    power ft lb/s."""

    force_body: jnp.ndarray
    moment_body: jnp.ndarray
    lambda_qs: jnp.ndarray
    lambda_dot: jnp.ndarray
    thrust: jnp.ndarray
    power: jnp.ndarray


def _coeffs(p: HelicopterParams, vel, omega, thetaT):
    """Non-dimensional tail-rotor kinematics and the affine thrust law C_TT = A0 + A1 (mu_z - lam)."""
    rT = (p.r_tr_x, p.r_tr_y, p.r_tr_z)
    vx = vel[0] + omega[1] * rT[2] - omega[2] * rT[1]
    vy = vel[1] + omega[2] * rT[0] - omega[0] * rT[2]
    vz = vel[2] + omega[0] * rT[1] - omega[1] * rT[0]
    cg, sg = jnp.cos(p.cant_T), jnp.sin(p.cant_T)
    OR = p.Omega_T * p.R_T
    vn = vy * cg - vz * sg
    muz = -vn / OR
    mu2 = (vx * vx + vy * vy + vz * vz - vn * vn) / (OR * OR)
    B = p.tip_loss_T
    th_root = thetaT - 0.75 * p.twist_T
    as2 = 0.5 * p.lift_slope_T * p.sigma_T
    A0 = as2 * (th_root * (B ** 3 / 3.0 + mu2 * B / 2.0) + p.twist_T * (B ** 4 / 4.0 + mu2 * B * B / 4.0))
    A1 = as2 * (B * B / 2.0 + mu2 / 4.0)
    return muz, mu2, A0, A1, (vx, vy, vz)


def tail_rotor(p: HelicopterParams, vel, omega, thetaT, lamT_state, rho) -> TailOut:
    """Tail-rotor loads. ``lamT_state`` is used only by the lag model's rate and, if
    ``p.tail_inflow_dynamic``, for the loads; otherwise the loads use the
    quasi-steady inflow."""
    muz, mu2, A0, A1, (vx, vy, vz) = _coeffs(p, vel, omega, thetaT)
    eps2 = p.inflow_eps ** 2

    # quasi-steady inflow: g(l) = 2 l V(l) - A0 - A1 (muz - l) = 0. Start from the
    # exact root at mu = mu_z = 0 (2 l^2 + A1 l - A0 = 0, smooth for A0 > -A1^2/8),
    # then a fixed number of Newton steps (jit/grad friendly).
    lam = 0.25 * (jnp.sqrt(A1 * A1 + 8.0 * jnp.maximum(A0, 0.0) + 1e-12) - A1)
    for _ in range(_N_NEWTON):
        d = lam - muz
        V = jnp.sqrt(mu2 + d * d + eps2)
        g = 2.0 * lam * V - A0 - A1 * (muz - lam)
        dg = 2.0 * V + 2.0 * lam * d / V + A1
        lam = lam - g / dg
    lam_qs = lam

    lam_use = lamT_state if p.tail_inflow_dynamic else lam_qs
    d = lam_use - muz
    VTT = jnp.sqrt(mu2 + d * d + eps2)
    CTT = A0 + A1 * (muz - lam_use)
    tau = (128.0 / (75.0 * math.pi)) / (2.0 * p.Omega_T * VTT)
    lam_dot = (CTT / (2.0 * VTT) - lamT_state) / tau

    OR = p.Omega_T * p.R_T
    area = math.pi * p.R_T ** 2
    V2 = vx * vx + vy * vy
    k_blk = 1.0 - (1.0 - p.blockage_hover) / (1.0 + V2 / p.blockage_speed ** 2)
    T = k_blk * CTT * rho * area * OR * OR
    cg, sg = jnp.cos(p.cant_T), jnp.sin(p.cant_T)
    F = jnp.stack([jnp.zeros_like(T), T * cg, -T * sg])
    rx, ry, rz = p.r_tr_x, p.r_tr_y, p.r_tr_z
    M = jnp.stack([ry * F[2] - rz * F[1], rz * F[0] - rx * F[2], rx * F[1] - ry * F[0]])
    power = rho * area * OR ** 3 * (CTT * (lam_use - muz) + p.sigma_T * p.cd0_T / 8.0 * (1.0 + 4.6 * mu2))
    return TailOut(F, M, lam_qs, lam_dot, T, power)
