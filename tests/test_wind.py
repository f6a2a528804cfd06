"""Wind: Dryden turbulence statistics against the spectrum, gust shape, wind in the truth model."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate
from scipy.spatial.transform import Rotation

from mpnc_jax.systems.helicopter import truth
from mpnc_jax.systems.helicopter.params import HelicopterParams
from mpnc_jax.systems.helicopter.wind import KT_TO_FTPS, dryden_scales, wind_model

ALT, V, DT = 100.0, 20.0, 0.097


def test_dryden_scales_published_values():
    # MIL-F-8785C low altitude at h = 100 ft, W20 = 30 kt (moderate)
    sc = dryden_scales(100.0, 30.0 * KT_TO_FTPS)
    d = 0.177 + 0.000823 * 100.0
    assert sc["L_w"] == 100.0
    np.testing.assert_allclose(sc["L_u"], 100.0 / d**1.2, rtol=1e-14)
    np.testing.assert_allclose(sc["L_u"], 505.4, rtol=1e-3)  # ~505 ft, the tabulated order at 100 ft
    np.testing.assert_allclose(sc["sigma_w"], 0.1 * 30 * KT_TO_FTPS)
    np.testing.assert_allclose(sc["sigma_u"] / sc["sigma_w"], 1.0 / d**0.4)
    with pytest.raises(ValueError):
        wind_model("hurricane")
    with pytest.raises(ValueError):
        wind_model("light", steady_ned=(np.nan, 0.0, 0.0))


def _spectrum_refs(kind, sigma, T):
    """Variance and autocorrelation of the Dryden form from its two-sided PSD |H(j w)|^2 (quad)."""
    if kind == "u":
        S = lambda w: sigma**2 * 2 * T / (1 + (T * w) ** 2)  # noqa: E731
    else:
        S = lambda w: sigma**2 * T * (1 + 3 * (T * w) ** 2) / (1 + (T * w) ** 2) ** 2  # noqa: E731
    def R(tau):
        if tau == 0:
            return integrate.quad(S, 0, np.inf)[0] / np.pi
        return integrate.quad(S, 0, np.inf, weight="cos", wvar=tau, limit=400)[0] / np.pi
    return S, R


@pytest.fixture(scope="module")
def realization():
    wm = wind_model("moderate", altitude_ft=ALT, airspeed_ftps=V, dt=DT)
    R_, N = 32, 40000

    def one(key):
        x0 = wm.P0_chol @ jax.random.normal(jax.random.fold_in(key, 10**6), (5,))

        def body(x, k):
            n = jax.random.normal(jax.random.fold_in(key, k), (5,))
            return wm.filter_step(x, n), wm.turbulence_body(x)

        return jax.lax.scan(body, x0, jnp.arange(N, dtype=jnp.uint32))[1]

    keys = jax.random.split(jax.random.PRNGKey(3), R_)
    y = np.asarray(jax.jit(jax.vmap(one))(keys))  # (R, N, 3)
    return y


@pytest.mark.parametrize("axis,kind", [(0, "u"), (1, "v"), (2, "w")])
def test_dryden_variance_and_correlation_match_spectrum(realization, axis, kind):
    sc = dryden_scales(ALT, 30.0 * KT_TO_FTPS)
    L = {"u": sc["L_u"], "v": sc["L_v"], "w": sc["L_w"]}[kind]
    sigma = {"u": sc["sigma_u"], "v": sc["sigma_v"], "w": sc["sigma_w"]}[kind]
    T = L / V
    S, Rf = _spectrum_refs(kind, sigma, T)
    y = realization[:, :, axis]
    Rn, N = y.shape
    Ntot = Rn * N
    # analytic Dryden autocorrelation (closed form), checked against the spectrum's transform
    tau = np.arange(0, int(12 * T / DT)) * DT
    rho = np.exp(-tau / T) if kind == "u" else (1 - tau / (2 * T)) * np.exp(-tau / T)
    for lag in (0.0, 0.5 * T, T, 2 * T):
        j = int(round(lag / DT))
        np.testing.assert_allclose(Rf(j * DT) / sigma**2, rho[j], atol=2e-6)
    Rj = sigma**2 * rho
    Rsym = np.concatenate([Rj[:0:-1], Rj])  # R_{-J..J}

    # variance: E[y^2] = sigma^2; Var of the mean of y^2 (Gaussian) = 2/Ntot sum_j R_j^2
    c0 = np.mean(y**2)
    se0 = math.sqrt(2.0 * np.sum(Rsym**2) / Ntot)
    assert abs(c0 - sigma**2) < 4 * se0, (c0, sigma**2, se0)
    assert se0 < 0.05 * sigma**2  # the test resolves the variance to better than 5 %

    # autocorrelation at lags T/2, T, 2T (Bartlett's variance of the sample autocovariance)
    J = len(Rj)
    for lag in (0.5 * T, T, 2 * T):
        m = int(round(lag / DT))
        cm = np.mean(y[:, :-m] * y[:, m:])
        Rp = lambda i: Rsym[i + J - 1] if abs(i) < J else 0.0  # noqa: E731
        var = sum(Rp(i) ** 2 + Rp(i + m) * Rp(i - m) for i in range(-J + 1, J)) / (Ntot - Rn * m)
        assert abs(cm - Rj[m]) < 4 * math.sqrt(var), (kind, lag, cm / sigma**2, rho[m])

    # correlation time: integral scale int_0^inf rho = S(0) / (2 sigma^2) (T for u, T/2 for v, w),
    # estimated by batch means (blocks of 20 T), against the exact expectation for that block length
    B = int(20 * T / DT)
    blocks = y[:, : (N // B) * B].reshape(Rn, -1, B).mean(axis=2).ravel()
    est = np.mean(blocks**2)
    jj = np.arange(-B + 1, B)
    expect = np.sum((B - np.abs(jj)) * np.where(np.abs(jj) < J, Rsym[np.clip(jj + J - 1, 0, 2 * J - 2)], 0.0)) / B**2
    se = expect * math.sqrt(2.0 / blocks.size)
    assert abs(est - expect) < 4 * se
    t_int = S(0.0) / (2 * sigma**2)
    np.testing.assert_allclose(t_int, T if kind == "u" else T / 2, rtol=1e-12)
    np.testing.assert_allclose(est * B * DT / (2 * sigma**2), t_int, rtol=0.35)  # finite-block bias ~T/B + noise


def test_gust_one_minus_cosine():
    wm = wind_model("none", gust_amp_ned=(3.0, -6.0, 1.5), gust_start_s=2.0, gust_length_s=4.0)
    amp = np.array([3.0, -6.0, 1.5])
    np.testing.assert_allclose(np.asarray(wm.gust_ned(4.0)), amp, atol=1e-14)
    np.testing.assert_allclose(np.asarray(wm.gust_ned(3.0)), 0.5 * amp, atol=1e-14)
    for t in (0.0, 1.99, 6.01, 100.0):
        np.testing.assert_allclose(np.asarray(wm.gust_ned(t)), 0.0, atol=1e-14)


def test_truth_wind_is_air_relative_velocity():
    p = HelicopterParams()
    rng = np.random.default_rng(0)
    s = np.zeros(26)
    s[0:3] = [30.0, 2.0, -1.0]
    s[3:6] = [0.02, -0.01, 0.03]
    s[6:9] = np.radians([4.0, 5.0, 90.0])  # roll 4, pitch 5, nose east
    s[11] = -100.0
    s[12:15] = [0.05, 0.01, -0.02]
    s[18] = 0.05
    s[22:26] = np.radians([12.0, 1.0, -2.0, 10.0]) + 0.01 * rng.standard_normal(4)
    c = s[22:26].copy()
    W = np.array([3.0, 10.0, -2.0])  # NED, ft/s
    # independent rotation: scipy's intrinsic z-y-x Euler = 3-2-1 body -> NED
    R_nb = Rotation.from_euler("ZYX", [s[8], s[7], s[6]]).as_matrix()
    s_air = s.copy()
    s_air[0:3] = s[0:3] - R_nb.T @ W
    f = jax.jit(truth.deriv)
    d_w = np.asarray(f(p, jnp.asarray(s), jnp.asarray(c), jnp.asarray(W)))
    d_air = np.asarray(f(p, jnp.asarray(s_air), jnp.asarray(c)))

    def kin(x):  # -(omega x v): the inertial (kinematic) part of the translational equations
        return -np.cross(x[3:6], x[0:3])

    np.testing.assert_allclose(d_w[0:3] - kin(s), d_air[0:3] - kin(s_air), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(d_w[3:6], d_air[3:6], rtol=1e-10, atol=1e-12)  # moments: aero only
    np.testing.assert_allclose(d_w[12:26], d_air[12:26], rtol=1e-10, atol=1e-10)  # rotor, inflow, servos
    assert np.max(np.abs(d_w[9:12] - d_air[9:12])) > 1.0  # position rates use the inertial velocity
    # no wind argument == zero wind, to the bit
    d0 = np.asarray(f(p, jnp.asarray(s), jnp.asarray(c)))
    dz = np.asarray(f(p, jnp.asarray(s), jnp.asarray(c), jnp.zeros(3)))
    np.testing.assert_array_equal(d0, dz)
