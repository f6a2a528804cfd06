"""Newton trim of the truth model (float64) in hover and level forward flight.

Trim condition: level flight at ``speed_ftps`` along the heading (NED north,
psi = 0), altitude ``altitude_ft``, zero body rates, flapping and inflow in
equilibrium, servo outputs equal to the commands. Unknowns (13; 12 with the
quasi-steady tail inflow): theta0, theta1c, theta1s, thetaT, phi, theta,
beta0, beta1c, beta1s, lambda0, lambda1c, lambda1s[, lambdaT]. Residuals: the
derivatives of u v w p q r, the three flap accelerations, the three inflow
rates[, lambdaT rate]. Newton with the exact Jacobian (jax.jacfwd) until the
residual reaches its round-off floor, continuation in speed if a direct solve fails.

Needs ``jax_enable_x64`` (call ``mpnc_jax.enable_x64()``); raises otherwise.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax.systems.helicopter import truth
from mpnc_jax.compile import SETUP_COMPILER_OPTIONS
from mpnc_jax.compile import jit as mjit
from mpnc_jax.systems.helicopter.linearize import setup_deriv_and_jacobians
from mpnc_jax.systems.helicopter.params import HelicopterParams

_DEG = math.pi / 180.0
_N_NEWTON = 30
RESIDUAL_TOL = 1e-8


class TrimResult(NamedTuple):
    """s (26,): trimmed truth state; c (4,): trim command (rad, absolute, = servo outputs);
    residual (n,): equilibrium residual; residual_norm: its 2-norm; converged: bool."""

    s: jax.Array
    c: jax.Array
    residual: jax.Array
    residual_norm: jax.Array
    converged: jax.Array


def _require_x64():
    if not jax.config.jax_enable_x64:
        raise RuntimeError(
            "helicopter trim needs float64: call mpnc_jax.enable_x64() "
            "(jax.config.update('jax_enable_x64', True)) before trimming.")


def _n_unknowns(p: HelicopterParams) -> int:
    return 13 if p.tail_inflow_dynamic else 12


def _default_guess(p: HelicopterParams) -> jnp.ndarray:
    g = [9.0 * _DEG, 1.0 * _DEG, -1.5 * _DEG, 10.0 * _DEG, -2.0 * _DEG, 4.0 * _DEG,
         3.0 * _DEG, 1.5 * _DEG, 1.0 * _DEG, 0.05, 0.0, 0.0]
    if p.tail_inflow_dynamic:
        g.append(0.07)
    return jnp.asarray(g, dtype=jnp.float64)


def _assemble(p: HelicopterParams, z, speed, altitude):
    """Unknowns ``z`` -> (state (26,), command (4,))."""
    c = z[0:4]
    phi, th = z[4], z[5]
    u = speed * jnp.cos(th)
    v = speed * jnp.sin(phi) * jnp.sin(th)
    w = speed * jnp.cos(phi) * jnp.sin(th)
    zero = jnp.zeros_like(phi)
    lamT = z[12] if p.tail_inflow_dynamic else zero
    s = jnp.stack([u, v, w, zero, zero, zero, phi, th, zero, zero, zero, -altitude + zero,
                   z[6], z[7], z[8], zero, zero, zero, z[9], z[10], z[11], lamT,
                   c[0], c[1], c[2], c[3]])
    return truth.with_qs_tail_inflow(p, s), c


def _residual(p: HelicopterParams, z, speed, altitude):
    s, c = _assemble(p, z, speed, altitude)
    d = truth.deriv(p, s, c)
    r = jnp.concatenate([d[0:6], d[15:21]])
    if p.tail_inflow_dynamic:
        r = jnp.concatenate([r, d[21:22]])
    return r


@mjit(compiler_options=SETUP_COMPILER_OPTIONS)
def _assemble_jacobian(p: HelicopterParams, z, speed, altitude):
    """(s, c) at the unknowns ``z`` and their Jacobians ``ds/dz`` (26, n), ``dc/dz`` (4, n)."""
    (dS, dC), (s, c) = jax.jacfwd(lambda z: (_assemble(p, z, speed, altitude),) * 2, has_aux=True)(z)
    return s, c, dS, dC


def _residual_rows(p: HelicopterParams) -> np.ndarray:
    rows = list(range(0, 6)) + list(range(15, 21))
    return np.asarray(rows + ([21] if p.tail_inflow_dynamic else []))


def _newton(p: HelicopterParams, z0, speed: float, altitude: float):
    """Damped Newton on the trim residual; returns (z, residual) as numpy arrays.

    Each iteration runs two compiled programs: :func:`_assemble_jacobian` (small)
    and :data:`~mpnc_jax.systems.helicopter.linearize.setup_deriv_and_jacobians`, the same
    program that linearizes the trimmed plant, so trim and linearization compile the
    truth model's Jacobian once. Stops at the round-off floor (``||r|| < 1e-3 *
    RESIDUAL_TOL``, or no halving of ``||r||`` over three iterations once below
    ``RESIDUAL_TOL``) or after ``_N_NEWTON`` iterations.
    """
    rows = _residual_rows(p)
    z = np.asarray(z0, dtype=np.float64)
    best, stalled = np.inf, 0
    r = None
    for _ in range(_N_NEWTON + 1):
        s, c, dS, dC = _assemble_jacobian(p, jnp.asarray(z), speed, altitude)
        d, A, B = (np.asarray(a) for a in setup_deriv_and_jacobians(p, s, c))
        r = d[rows]
        rn = float(np.linalg.norm(r)) if np.all(np.isfinite(r)) else np.inf
        if not np.isfinite(rn) or rn < 1e-3 * RESIDUAL_TOL:
            break
        if rn < RESIDUAL_TOL:
            stalled = stalled + 1 if rn > 0.5 * best else 0
            if stalled >= 3:
                break
        best = min(best, rn)
        J = (A @ np.asarray(dS) + B @ np.asarray(dC))[rows]
        try:
            dz = np.linalg.solve(J, r)
        except np.linalg.LinAlgError:
            break
        # guard against wild first steps far from trim: at most 0.5 (rad) on any unknown
        z = z - min(1.0, 0.5 / max(float(np.max(np.abs(dz))), 1e-300)) * dz
    return z, r


#: Trim speeds accepted by :func:`trim`, ft/s: level flight up to the crash monitor's
#: airspeed envelope (``HelicopterCrashMonitor.max_speed_ftps``).
MAX_TRIM_SPEED_FTPS = 250.0
#: Trim altitudes accepted by :func:`trim`, ft: from the ground to the UH-60's service
#: ceiling class (the ISA troposphere density model holds well beyond it).
MAX_TRIM_ALTITUDE_FT = 20000.0


def check_trim_point(speed_ftps: float, altitude_ft: float) -> tuple[float, float]:
    """Validate a trim point (finite, ``0 <= speed <= 250`` ft/s, ``0 <= altitude <= 20000`` ft)."""
    speed, alt = float(speed_ftps), float(altitude_ft)
    if not (math.isfinite(speed) and 0.0 <= speed <= MAX_TRIM_SPEED_FTPS):
        raise ValueError(f"trim speed must lie in [0, {MAX_TRIM_SPEED_FTPS:g}] ft/s (level flight inside the "
                         f"model's airspeed envelope), got {speed_ftps}")
    if not (math.isfinite(alt) and 0.0 <= alt <= MAX_TRIM_ALTITUDE_FT):
        raise ValueError(f"trim altitude must lie in [0, {MAX_TRIM_ALTITUDE_FT:g}] ft, got {altitude_ft}")
    return speed, alt


def trim(p: HelicopterParams, speed_ftps: float = 0.0, altitude_ft: float = 100.0,
         guess=None, status=None) -> TrimResult:
    """Trim at level ``speed_ftps`` (ft/s, along the heading) and ``altitude_ft`` (ft).

    Called eagerly (Python control flow for Newton and continuation). ``guess``:
    optional unknown vector (see module docstring) to start from. Raises
    ``ValueError`` outside ``[0, MAX_TRIM_SPEED_FTPS]`` ft/s and
    ``[0, MAX_TRIM_ALTITUDE_FT]`` ft. ``status``: optional callable told one line
    when trimming starts.
    """
    _require_x64()
    speed, alt = check_trim_point(speed_ftps, altitude_ft)
    z0 = _default_guess(p) if guess is None else jnp.asarray(guess, dtype=jnp.float64)
    if z0.shape != (_n_unknowns(p),):
        raise ValueError(f"guess must have shape ({_n_unknowns(p)},), got {z0.shape}")
    if status is not None:
        status(f"trimming the helicopter at {speed:g} ft/s, {alt:g} ft")
    z, r = _newton(p, z0, speed, alt)
    if not (np.all(np.isfinite(r)) and float(np.linalg.norm(r)) < RESIDUAL_TOL):
        # continuation from hover in 10 ft/s increments
        z = _default_guess(p)
        n = max(1, int(math.ceil(speed / 10.0)))
        for k in range(n + 1):
            z, r = _newton(p, z, speed * k / n, alt)
    s, c, _, _ = _assemble_jacobian(p, jnp.asarray(z), speed, alt)
    rn = float(np.linalg.norm(r))
    return TrimResult(s=s, c=c, residual=jnp.asarray(r), residual_norm=jnp.asarray(rn),
                      converged=jnp.asarray(bool(np.all(np.isfinite(r)) and rn < RESIDUAL_TOL)))


def trim_report(p: HelicopterParams, speed_ftps: float = 0.0, altitude_ft: float = 100.0, status=None) -> dict:
    """JSON-able trim summary (angles in deg, power in hp, thrust in lb).

    Keys: speed_ftps, altitude_ft, controls_deg {theta0 (0.75 R), theta1c,
    theta1s, thetaT (0.75 R_T)}, theta_deg, phi_deg, flapping_deg {beta0,
    beta1c, beta1s}, lambda0, lambda1c, lambda1s, lambdaT, lambda0_momentum
    (sqrt(CT/2): the hover momentum value, a reference only at speed 0), CT, thrust_main_lb, thrust_tail_lb, power_hp, power_main_hp,
    power_tail_hp, converged, residual_norm.
    """
    res = trim(p, speed_ftps, altitude_ft, status=status)
    s = np.asarray(res.s)
    d = {k: np.asarray(v) for k, v in truth.diagnostics(p, res.s).items()}
    deg = 180.0 / math.pi
    c = np.asarray(res.c)
    return {
        "speed_ftps": float(speed_ftps),
        "altitude_ft": float(altitude_ft),
        "controls_deg": {"theta0": float(c[0] * deg), "theta1c": float(c[1] * deg),
                         "theta1s": float(c[2] * deg), "thetaT": float(c[3] * deg)},
        "theta_deg": float(s[7] * deg),
        "phi_deg": float(s[6] * deg),
        "flapping_deg": {"beta0": float(s[12] * deg), "beta1c": float(s[13] * deg),
                         "beta1s": float(s[14] * deg)},
        "lambda0": float(s[18]),
        "lambda1c": float(s[19]),
        "lambda1s": float(s[20]),
        "lambdaT": float(s[21]),
        "lambda0_momentum": float(np.sqrt(d["CT"] / 2.0)),
        "CT": float(d["CT"]),
        "thrust_main_lb": float(d["thrust_main_lb"]),
        "thrust_tail_lb": float(d["thrust_tail_lb"]),
        "power_hp": float(d["power_hp"]),
        "power_main_hp": float(d["power_main_hp"]),
        "power_tail_hp": float(d["power_tail_hp"]),
        "converged": bool(res.converged),
        "residual_norm": float(res.residual_norm),
    }
