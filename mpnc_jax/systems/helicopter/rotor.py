"""Main rotor: blade-element quadrature, MBC rigid flapping, Pitt-Peters 3-state inflow.

Conventions (ARCHITECTURE.md, helicopter-model.md section 1.2): blade azimuth
``psi`` from the tail, rotor counter-clockwise seen from above; shaft axes are
body axes tilted forward by ``shaft_tilt``; all velocities non-dimensional by
``Omega R``. Flapping ``beta = beta0 + beta1c cos psi + beta1s sin psi``
(beta1c > 0: disc tilted forward, beta1s > 0: tilted left). Inflow
``lambda(rbar, psi) = lambda0 + rbar (lambda1c cos psi + lambda1s sin psi)``,
positive down through the disc. Blade pitch
``theta = theta0 + twist (rbar - 0.75) + theta1c cos psi + theta1s sin psi``,
so ``theta0`` is the collective at 0.75 R.

The whole blade grid (n_psi azimuths x n_r Gauss-Legendre radii) is one fused
elementwise expression followed by small reductions; there is no loop over
blades and no linear solve (the Pitt-Peters L^-1 is written in closed form, in
shaft axes, as smooth functions of the skew components X cos(beta_w),
X sin(beta_w), so there is no atan2 of the in-plane velocity and no NaN
gradient at exact hover).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from mpnc_jax.systems.helicopter.params import HelicopterParams

_K_PP = 15.0 * math.pi / 64.0
_M0_PP = 128.0 / (75.0 * math.pi)  # Pitt-Peters apparent mass, lambda0
_M1_PP = 16.0 / (45.0 * math.pi)  # Pitt-Peters apparent mass, lambda1c / lambda1s


class RotorOut(NamedTuple):
    """Main-rotor loads and rotor-state derivatives.

    force_body (3,): hub force in body axes, lb.  moment_body (3,): moment about
    the CG in body axes, ft lb.  beta_ddot (3,): (beta0, beta1c, beta1s)
    accelerations, rad/s^2.  lambda_dot (3,): (lambda0, lambda1c, lambda1s) rates,
    1/s.  thrust: lb (along -z shaft).  power: shaft power, ft lb/s.
    CT: thrust coefficient T / (rho pi R^2 (Omega R)^2).
    """

    force_body: jnp.ndarray
    moment_body: jnp.ndarray
    beta_ddot: jnp.ndarray
    lambda_dot: jnp.ndarray
    thrust: jnp.ndarray
    power: jnp.ndarray
    CT: jnp.ndarray


def soft_sat(x, limit):
    """Smooth saturation ``x / (1 + (x/limit)^8)^(1/8)``: slope 1 at 0, tends to ``+-limit``.

    Linear to within 0.21% up to 0.6 ``limit`` (relative error ~ (x/limit)^8 / 8); finite gradients everywhere. The
    eighth root is three square roots (cheaper than ``pow`` on CPU).
    """
    t = (x / limit) ** 2
    t2 = t * t
    return x / jnp.sqrt(jnp.sqrt(jnp.sqrt(1.0 + t2 * t2)))


def asin_series(x):
    """``arcsin(x)`` to O(x^9): error < 4e-5 rad for |x| <= 0.4, 2e-3 at 0.6.

    Used for the inflow angle ``phi = arcsin(U_P / U)``: cheaper than ``atan2``,
    finite everywhere (|x| <= 1 by construction).
    """
    x2 = x * x
    return x * (1.0 + x2 * (1.0 / 6.0 + x2 * (3.0 / 40.0 + x2 * (5.0 / 112.0))))


def pitt_peters_Linv_apply(Xc, Xs, l0, l1c, l1s):
    """``L^-1 lambda`` in SHAFT axes, ordering (lambda0, lambda1c, lambda1s).

    ``L`` is the Pitt-Peters matrix of helicopter-model.md 1.2 in wind axes (ordering
    (lambda0, lambda1s, lambda1c)): [[1/2, 0, -k X], [0, 2(1+X^2), 0], [k X, 0, 2(1-X^2)]],
    ``k = 15 pi/64``, ``X = tan(chi/2)``; wind axes are rotated by ``beta_w`` from the
    shaft axes. ``Xc = X cos(beta_w)``, ``Xs = X sin(beta_w)``. The rotated inverse
    is written in closed form in ``Xc, Xs`` (smooth at X = 0, where the rotation is
    undefined but irrelevant).
    """
    X2 = Xc * Xc + Xs * Xs
    D = 1.0 - X2 + _K_PP * _K_PP * X2
    kD = _K_PP / D
    gXX = (2.0 - _K_PP * _K_PP) / (2.0 * D * (1.0 + X2))
    bb = 0.5 / (1.0 + X2)
    Li0 = 2.0 * (1.0 - X2) / D * l0 + kD * (Xc * l1c - Xs * l1s)
    Li1 = -kD * Xc * l0 + (bb + gXX * Xc * Xc) * l1c - gXX * Xc * Xs * l1s
    Li2 = kD * Xs * l0 - gXX * Xc * Xs * l1c + (bb + gXX * Xs * Xs) * l1s
    return Li0, Li1, Li2


def _grid(n_psi: int, n_r: int, r0: float, r1: float):
    """Static quadrature grid (numpy, folded into the graph as constants)."""
    psi = 2.0 * np.pi * np.arange(n_psi) / n_psi
    xg, wg = np.polynomial.legendre.leggauss(n_r)
    return psi, xg, wg


def shaft_kinematics(p: HelicopterParams, vel, omega):
    """Hub advance ratios ``(mux, muy, muz)`` and scaled rates ``(pbar, qbar)`` in shaft axes."""
    ci, si = jnp.cos(p.shaft_tilt), jnp.sin(p.shaft_tilt)
    # hub velocity v + omega x r_h with r_h = (x_h, 0, z_h)
    vhx = vel[0] + omega[1] * p.r_hub_z
    vhy = vel[1] + omega[2] * p.r_hub_x - omega[0] * p.r_hub_z
    vhz = vel[2] - omega[1] * p.r_hub_x
    OR = p.Omega * p.R
    mux = (ci * vhx + si * vhz) / OR
    muy = vhy / OR
    muz = (-si * vhx + ci * vhz) / OR
    pbar = (ci * omega[0] + si * omega[2]) / p.Omega
    qbar = omega[1] / p.Omega
    return mux, muy, muz, pbar, qbar


def main_rotor(p: HelicopterParams, vel, omega, beta, beta_dot, lam, theta, rho) -> RotorOut:
    """Main-rotor loads, flap accelerations and Pitt-Peters inflow rates.

    Args:
      vel (3,): CG velocity, body axes, ft/s.  omega (3,): body rates (p, q, r), rad/s.
      beta (3,): (beta0, beta1c, beta1s), rad.  beta_dot (3,): their rates, rad/s.
      lam (3,): (lambda0, lambda1c, lambda1s).  theta (3,): actual (theta0 at 0.75 R,
      theta1c, theta1s), rad.  rho: air density, slug/ft^3.
    """
    dtype = jnp.result_type(vel, omega, beta, beta_dot, lam, theta)
    psi, xg, wg = _grid(p.n_psi, p.n_r, 0.0, 1.0)
    cpsi = jnp.asarray(np.cos(psi), dtype=dtype)[:, None]  # (n_psi, 1)
    spsi = jnp.asarray(np.sin(psi), dtype=dtype)[:, None]
    half = 0.5 * (p.tip_loss - p.root_cutout)
    r = (p.root_cutout + half * (jnp.asarray(xg, dtype=dtype) + 1.0))[None, :]  # (1, n_r)
    w = (half * jnp.asarray(wg, dtype=dtype))[None, :]  # (1, n_r)

    Om, R = p.Omega, p.R
    OR = Om * R
    mux, muy, muz, pbar, qbar = shaft_kinematics(p, vel, omega)

    b0, b1c, b1s = beta[0], beta[1], beta[2]
    bp = beta_dot / Om
    beta_psi = b0 + b1c * cpsi + b1s * spsi  # (n_psi, 1)
    beta_prime = bp[0] + (bp[1] + b1s) * cpsi + (bp[2] - b1c) * spsi
    l0, l1c, l1s = lam[0], lam[1], lam[2]

    UT = r + mux * spsi + muy * cpsi  # (n_psi, n_r)
    UP = (muz - l0 - r * (l1c * cpsi + l1s * spsi) - r * beta_prime
          - beta_psi * (mux * cpsi - muy * spsi) + r * (qbar * cpsi + pbar * spsi))
    th = theta[0] + p.twist * (r - 0.75) + theta[1] * cpsi + theta[2] * spsi
    U = jnp.sqrt(UT * UT + UP * UP + 1e-12)
    alpha = th + asin_series(UP / U)  # inflow angle phi = arcsin(U_P/U) (= atan2(U_P, U_T), U_T > 0)
    cl = p.lift_slope * soft_sat(alpha, p.alpha_stall)
    cd = p.cd0 + p.cd2 * alpha * alpha
    k = 0.5 * rho * p.chord * OR * OR * R
    kw = k * U * w  # quadrature weight folded in
    dFP = kw * (cl * UT + cd * UP)  # lb (per quadrature point), up (out of the disc)
    dFT = kw * (cd * UT - cl * UP)  # lb, opposing rotation

    ebar = p.e_hinge / R
    FP = jnp.sum(dFP, axis=1)  # (n_psi,)
    FT = jnp.sum(dFT, axis=1)
    Mr = jnp.sum(dFP * (r * R), axis=1)  # lift moment about the hub centre, ft lb
    Mf = Mr - (ebar * R) * FP  # flap moment about the hinge, ft lb
    Qb = jnp.sum(dFT * (r * R), axis=1)  # torque per blade, ft lb

    c1, s1 = cpsi[:, 0], spsi[:, 0]
    bpsi = beta_psi[:, 0]
    Nb = p.n_blades
    n = p.n_psi
    sb, cb = jnp.sin(bpsi), jnp.cos(bpsi)
    Fsx = Nb * jnp.sum(-FT * s1 + FP * sb * c1) / n
    Fsy = Nb * jnp.sum(-FT * c1 - FP * sb * s1) / n
    Fsz = -Nb * jnp.sum(FP * cb) / n
    Q = Nb * jnp.sum(Qb) / n
    K_beta = p.e_hinge * p.M_beta * Om * Om
    Msx = -0.5 * Nb * K_beta * b1s
    Msy = -0.5 * Nb * K_beta * b1c
    Msz = Q

    # shaft -> body (T_s^T) and moment transfer to the CG
    ci, si = jnp.cos(p.shaft_tilt), jnp.sin(p.shaft_tilt)
    Fx = ci * Fsx - si * Fsz
    Fy = Fsy
    Fz = si * Fsx + ci * Fsz
    Mx = ci * Msx - si * Msz
    My = Msy
    Mz = si * Msx + ci * Msz
    xh, zh = p.r_hub_x, p.r_hub_z
    force = jnp.stack([Fx, Fy, Fz])
    moment = jnp.stack([Mx - zh * Fy, My + zh * Fx - xh * Fz, Mz + xh * Fy])

    # MBC flap equations (body-rate gyroscopic terms; pdot/qdot terms neglected)
    nu2m1 = p.e_hinge * p.M_beta / p.I_beta
    Ib = p.I_beta
    ps = ci * omega[0] + si * omega[2]
    qs = omega[1]
    b0dd = jnp.sum(Mf) / n / Ib - (1.0 + nu2m1) * Om * Om * b0 - p.M_beta / Ib * p.g
    b1cdd = (2.0 * jnp.sum(Mf * c1) / n / Ib - 2.0 * Om * beta_dot[2]
             - nu2m1 * Om * Om * b1c + 2.0 * Om * ps)
    b1sdd = (2.0 * jnp.sum(Mf * s1) / n / Ib + 2.0 * Om * beta_dot[1]
             - nu2m1 * Om * Om * b1s - 2.0 * Om * qs)

    # Pitt-Peters inflow, shaft axes
    norm = rho * math.pi * R * R * OR * OR
    thrust = -Fsz
    CT = thrust / norm
    CL = -Nb * jnp.sum(s1 * Mr) / n / (norm * R)
    CM = -Nb * jnp.sum(c1 * Mr) / n / (norm * R)
    mu2 = mux * mux + muy * muy
    ln = l0 - muz
    VT = jnp.sqrt(mu2 + ln * ln + p.inflow_eps ** 2)
    Vm = (mu2 + ln * (ln + l0)) / VT
    den = VT + ln  # tan(chi/2) = mu / (V_T + lambda_net): no atan2, smooth at mu = 0
    Li0, Li1, Li2 = pitt_peters_Linv_apply(mux / den, muy / den, l0, l1c, l1s)
    l0d = Om / _M0_PP * (CT - VT * Li0)
    l1cd = Om / _M1_PP * (-CM - Vm * Li1)
    l1sd = Om / _M1_PP * (-CL - Vm * Li2)

    return RotorOut(
        force_body=force,
        moment_body=moment,
        beta_ddot=jnp.stack([b0dd, b1cdd, b1sdd]),
        lambda_dot=jnp.stack([l0d, l1cd, l1sd]),
        thrust=thrust,
        power=Q * Om,
        CT=CT,
    )
