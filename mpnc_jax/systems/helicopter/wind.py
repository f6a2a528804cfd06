"""Wind for the truth model: Dryden turbulence, steady wind and 1-cosine discrete gusts.

Dryden continuous turbulence, low-altitude forms of MIL-F-8785C (sec. 3.7.2 /
3.7.4; the same spectra appear in MIL-HDBK-1797 with 2 L_w = h), altitude ``h``
in ft clipped to [10, 1000] ft and ``W20`` the wind speed at 20 ft
(light 15 kt, moderate 30 kt, severe 45 kt):

    L_w = h,  L_u = L_v = h / (0.177 + 0.000823 h)^1.2               (ft)
    sigma_w = 0.1 W20,  sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4   (ft/s)

Frozen turbulence carried past the aircraft at airspeed ``V`` (ft/s) gives time
constants ``T_i = L_i / V``; driven by unit-intensity white noise
(``E[n(t) n(t')] = delta(t - t')``) the shaping filters are

    H_u(s) = sigma_u sqrt(2 T_u) / (1 + T_u s)
    H_v(s) = sigma_v sqrt(T_v) (1 + sqrt(3) T_v s) / (1 + T_v s)^2      (H_w alike)

with autocorrelations ``R_u = sigma_u^2 exp(-|tau|/T_u)`` and
``R_v = sigma_v^2 (1 - |tau|/(2 T_v)) exp(-|tau|/T_v)`` (variance sigma^2). The
filters are discretized *exactly* at the sample time (Van Loan: the discrete
process has the continuous autocorrelation at the sample instants), five filter
states in all (1 for u, 2 each for v and w). ``V`` is the nominal flight speed
(the paper's path speed), floored at ``v_min`` = 10 ft/s: Dryden's time scaling
degenerates at hover, where the frozen-turbulence hypothesis does not hold.

Turbulence components are along the body axes (u forward, v right, w down, the
low-altitude convention with axes aligned with the flight path), and rotated to
NED at the current attitude. Rotary turbulence (p_g, q_g, r_g) is not modelled.

Steady wind: ``steady_ned (3,)`` ft/s (the direction the air *moves to*).
Discrete gust: full 1-cosine in time,
``v(t) = amp/2 (1 - cos(2 pi (t - t0) / T_g))`` for ``t0 <= t <= t0 + T_g``, 0
otherwise, ``amp (3,)`` ft/s NED.

Everything is a frozen pytree (:class:`WindModel`); construct it eagerly with
:func:`wind_model` (numpy/scipy at set-up, not in traced code).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from mpnc_jax import pytree

KT_TO_FTPS = 1.6878098571
#: W20 (kt) per MIL-F-8785C turbulence level.
W20_KT = {"none": 0.0, "light": 15.0, "moderate": 30.0, "severe": 45.0}
WIND_LEVELS = tuple(W20_KT)
N_FILTER = 5  # u: 1 state, v: 2, w: 2


def dryden_scales(altitude_ft: float, w20_ftps: float) -> dict:
    """Low-altitude MIL-F-8785C scale lengths (ft) and intensities (ft/s).

    Returns ``{"L_u", "L_v", "L_w", "sigma_u", "sigma_v", "sigma_w"}``.
    """
    if not (math.isfinite(altitude_ft) and math.isfinite(w20_ftps)) or w20_ftps < 0:
        raise ValueError(f"altitude and W20 must be finite and W20 >= 0, got {altitude_ft}, {w20_ftps}")
    h = min(max(float(altitude_ft), 10.0), 1000.0)
    d = 0.177 + 0.000823 * h
    L_u = h / d**1.2
    sigma_w = 0.1 * float(w20_ftps)
    sigma_u = sigma_w / d**0.4
    return {"L_u": L_u, "L_v": L_u, "L_w": h, "sigma_u": sigma_u, "sigma_v": sigma_u, "sigma_w": sigma_w}


def dryden_filters(T: tuple, sigma: tuple):
    """Continuous state-space ``(A (5,5), B (5,3), C (3,5))`` of the three shaping filters.

    ``T = (T_u, T_v, T_w)`` s, ``sigma = (sigma_u, sigma_v, sigma_w)`` ft/s; input: three
    unit-intensity white noises; output: body-axis gust velocities (u_g, v_g, w_g), ft/s.
    """
    A = np.zeros((N_FILTER, N_FILTER))
    B = np.zeros((N_FILTER, 3))
    C = np.zeros((3, N_FILTER))
    # u: x' = -x/T + n,  y = sigma sqrt(2T)/T x
    A[0, 0] = -1.0 / T[0]
    B[0, 0] = 1.0
    C[0, 0] = sigma[0] * math.sqrt(2.0 * T[0]) / T[0]
    # v, w: controllable canonical form of K (1 + a s)/(1 + T s)^2, a = sqrt(3) T, K = sigma sqrt(T)
    for j, i in ((1, 1), (2, 3)):
        Tj = T[j]
        A[i, i + 1] = 1.0
        A[i + 1, i] = -1.0 / Tj**2
        A[i + 1, i + 1] = -2.0 / Tj
        B[i + 1, j] = 1.0
        K = sigma[j] * math.sqrt(Tj) / Tj**2
        C[j, i] = K
        C[j, i + 1] = K * math.sqrt(3.0) * Tj
    return A, B, C


def discretize_noise(A, B, dt):
    """Exact discretization (Van Loan): ``(Ad, Ld, P)`` with ``x+ = Ad x + Ld n``, ``n ~ N(0, I)``.

    ``Ld Ld^T = int_0^dt e^{A t} B B^T e^{A^T t} dt``; ``P`` is the stationary covariance
    (``P = Ad P Ad^T + Ld Ld^T``).
    """
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = B @ B.T
    M[n:, n:] = A.T
    E = scipy.linalg.expm(M * dt)
    Ad = E[n:, n:].T
    Qd = Ad @ E[:n, n:]
    Qd = 0.5 * (Qd + Qd.T)
    Ld = np.linalg.cholesky(Qd + 1e-300 * np.eye(n))
    P = scipy.linalg.solve_discrete_lyapunov(Ad, Qd)
    return Ad, Ld, 0.5 * (P + P.T)


class WindModel(pytree.PyTreeNode):
    """Frozen wind description (all leaves; one compiled program serves every level).

    ``Ad (5,5)``, ``Ld (5,5)``: discrete Dryden filter; ``C (3,5)`` filter output to
    body gust velocity ft/s; ``P0_chol (5,5)``: Cholesky factor of the stationary
    filter covariance (initial filter state ``P0_chol @ N(0, I)``); ``steady_ned (3,)``
    ft/s; ``gust_amp_ned (3,)`` ft/s, ``gust_start_s``, ``gust_length_s`` (s).
    """

    Ad: jax.Array
    Ld: jax.Array
    C: jax.Array
    P0_chol: jax.Array
    steady_ned: jax.Array
    gust_amp_ned: jax.Array
    gust_start_s: jax.Array
    gust_length_s: jax.Array

    def filter_step(self, xf: jax.Array, noise: jax.Array) -> jax.Array:
        """Next filter state (5,) from ``xf (5,)`` and standard-normal ``noise (5,)``."""
        return self.Ad @ xf + self.Ld @ noise

    def turbulence_body(self, xf: jax.Array) -> jax.Array:
        """Body-axis turbulence velocity (3,), ft/s."""
        return self.C @ xf

    def gust_ned(self, t: jax.Array) -> jax.Array:
        """1-cosine discrete gust (3,) ft/s NED at time ``t`` s."""
        tau = (t - self.gust_start_s) / self.gust_length_s
        on = (tau >= 0.0) & (tau <= 1.0)
        shape = jnp.where(on, 0.5 * (1.0 - jnp.cos(2.0 * jnp.pi * tau)), 0.0)
        return self.gust_amp_ned * shape


def wind_model(level: str = "none", *, altitude_ft: float = 100.0, airspeed_ftps: float = 20.0, dt: float = 0.097,
               steady_ned=(0.0, 0.0, 0.0), gust_amp_ned=(0.0, 0.0, 0.0), gust_start_s: float = 0.0,
               gust_length_s: float = 1.0, w20_ftps: float | None = None, v_min: float = 10.0) -> WindModel:
    """Build a :class:`WindModel` (eager). ``level`` in ``WIND_LEVELS`` unless ``w20_ftps`` is given."""
    if w20_ftps is None:
        if level not in W20_KT:
            raise ValueError(f"unknown wind level {level!r}; choose from {', '.join(WIND_LEVELS)}")
        w20_ftps = W20_KT[level] * KT_TO_FTPS
    for name, v in (("airspeed_ftps", airspeed_ftps), ("dt", dt), ("gust_length_s", gust_length_s),
                    ("gust_start_s", gust_start_s)):
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v}")
    if dt <= 0 or gust_length_s <= 0:
        raise ValueError("dt and gust_length_s must be positive")
    steady = np.asarray(steady_ned, dtype=float)
    gust = np.asarray(gust_amp_ned, dtype=float)
    if steady.shape != (3,) or gust.shape != (3,) or not (np.all(np.isfinite(steady)) and np.all(np.isfinite(gust))):
        raise ValueError("steady_ned and gust_amp_ned must be finite arrays of shape (3,)")
    sc = dryden_scales(altitude_ft, w20_ftps)
    V = max(float(airspeed_ftps), v_min)
    T = (sc["L_u"] / V, sc["L_v"] / V, sc["L_w"] / V)
    A, B, C = dryden_filters(T, (sc["sigma_u"], sc["sigma_v"], sc["sigma_w"]))
    Ad, Ld, P = discretize_noise(A, B, dt)
    P0 = np.linalg.cholesky(P + 1e-300 * np.eye(N_FILTER))
    f = lambda a: jnp.asarray(a, dtype=jnp.result_type(float))  # noqa: E731
    return WindModel(f(Ad), f(Ld), f(C), f(P0), f(steady), f(gust), f(gust_start_s), f(gust_length_s))
