"""SDRE design model: SDC factorization, Figure 4 structure, discretization, quasi-steady Gamma."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.signal
from scipy.spatial.transform import Rotation

from mpnc_jax.systems.helicopter import design as d
from mpnc_jax.systems.helicopter.params import HelicopterParams

P = HelicopterParams()
DT = 0.097
SCALE = np.array([40.0, 15.0, 0.6, 0.4, 15.0, 0.6, 0.5, 0.6, 4.0, 300.0, 300.0, 300.0])


def random_states(n, seed=0, scale=SCALE):
    return np.random.default_rng(seed).normal(size=(n, 12)) * scale


@jax.jit
@jax.vmap
def _sdc_residuals(x):
    """(A(x) x, drift6(x)) for the default model and for Figure 4 verbatim."""
    out = []
    for exact in (True, False):
        out += [d.sdc_A(P, x, exact_heave_gravity=exact) @ x, d.drift6(P, x, exact_heave_gravity=exact)]
    return tuple(out)


_sdc_A_batch = jax.jit(jax.vmap(lambda x: d.sdc_A(P, x)))


def test_sdc_reproduces_drift_random_and_small():
    X = random_states(64)
    # small angles around the series threshold of sin(a)/a, and x = 0
    small = np.zeros((6, 12))
    for i, a in enumerate([0.0, 1e-8, 0.99e-4, 1.01e-4, 1e-3, 1e-2]):
        small[i] = a
    X = np.concatenate([X, small, small * 1e3 * SCALE / SCALE.max()])
    Ax, fx, Ax4, fx4 = (np.asarray(a) for a in _sdc_residuals(X))
    # absolute 1e-9 on values of order 1e2..1e3 (position rates): rounding only
    np.testing.assert_allclose(Ax, fx, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(Ax4, fx4, rtol=1e-12, atol=1e-9)
    assert np.max(np.abs(fx - fx4)) > 1.0  # the two drifts really differ (heave gravity)
    np.testing.assert_array_equal(fx[64], 0.0)


def test_drift_rigid_body_physics_independent():
    """drift6 against the paper's printed moment equations, gravity and kinematics."""
    X = random_states(8, seed=1)
    F = np.asarray(jax.jit(jax.vmap(lambda x: d.drift6(P, x)))(X))
    u, w, q, th, v, p, ph, r, ps = X[:, :9].T
    ud, wd, qd, thd, vd, pd, phd, rd, psd = F[:, :9].T
    Ixx, Iyy, Izz, Ixz = P.Ixx, P.Iyy, P.Izz, P.Ixz
    # method.md: Ixx p' = (Iyy - Izz) q r + Ixz (r' + p q), etc.
    np.testing.assert_allclose(Ixx * pd, (Iyy - Izz) * q * r + Ixz * (rd + p * q), rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(Iyy * qd, (Izz - Ixx) * r * p + Ixz * (r ** 2 - p ** 2), rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(Izz * rd, (Ixx - Iyy) * p * q + Ixz * (pd - q * r), rtol=1e-10, atol=1e-9)
    for k in range(len(X)):
        R = Rotation.from_euler("ZYX", [ps[k], th[k], ph[k]]).as_matrix()  # R_nb, 3-2-1
        # translational: -(omega x v) + R^T g_ned - (0, 0, g) level-hover balance
        vb = np.array([u[k], v[k], w[k]])
        om = np.array([p[k], q[k], r[k]])
        acc = -np.cross(om, vb) + R.T @ np.array([0, 0, P.g]) - np.array([0, 0, P.g])
        np.testing.assert_allclose([ud[k], vd[k], wd[k]], acc, rtol=1e-12, atol=1e-10)
        # navigation
        np.testing.assert_allclose(F[k, 9:], R @ vb, rtol=1e-12, atol=1e-9)
        # Euler rates: R(e + h e') ~ R (I + h [omega]x)  (central difference)
        h = 1e-6
        eul = np.array([ps[k], th[k], ph[k]])
        edot = np.array([psd[k], thd[k], phd[k]])
        Rdot = (Rotation.from_euler("ZYX", eul + h * edot).as_matrix()
                - Rotation.from_euler("ZYX", eul - h * edot).as_matrix()) / (2 * h)
        skew = np.array([[0, -r[k], q[k]], [r[k], 0, -p[k]], [-q[k], p[k], 0]])
        np.testing.assert_allclose(Rdot, R @ skew, atol=1e-7)


def test_figure4_sparsity_and_entries():
    x = random_states(1, seed=2)[0]
    A4 = np.asarray(d.sdc_A(P, x, exact_heave_gravity=False))
    # Figure 4 nonzero pattern (columns in controller order u w q th v p ph r ps x y z)
    U, W, Q, TH, V, Pp, PH, R_, PS, X, Y, Z = range(12)
    fig4 = {
        U: {W, Q, TH, V, R_}, W: {U, Q, V, Pp}, Q: {Pp, R_}, TH: {Q, R_},
        V: {U, W, Pp, PH, R_}, Pp: {Q, Pp, R_}, PH: {Q, Pp, R_}, R_: {Q, Pp, R_},
        PS: {Q, R_}, X: {U, W, V}, Y: {U, W, V}, Z: {U, W, V},
    }
    mask = np.zeros((12, 12), bool)
    for i, cols in fig4.items():
        mask[i, list(cols)] = True
    assert np.all(A4[~mask] == 0.0)
    assert np.all(A4[mask] != 0.0)
    A = np.asarray(d.sdc_A(P, x))
    diff = A != A4
    assert set(zip(*np.nonzero(diff))) == {(W, TH), (W, PH)}
    # a few printed entries
    u, w, q, th, v, p, ph, r = x[:8]
    a = np.asarray(d.inertia_coefficients(P))
    assert A4[U, Q] == pytest.approx(-w / 2) and A4[U, TH] == pytest.approx(-P.g * np.sin(th) / th)
    assert A4[V, PH] == pytest.approx(P.g * np.cos(th) * np.sin(ph) / ph)
    assert A4[Q, Pp] == pytest.approx(a[0] * r - a[1] * p)
    assert A4[Pp, Q] == pytest.approx(a[2] * p + a[3] * r)
    assert A4[R_, R_] == pytest.approx(a[5] * q)
    assert A[W, TH] == pytest.approx(P.g * np.cos(ph) * (np.cos(th) - 1) / th)


def test_gradients_finite_at_zero_and_smooth_across_threshold():
    x0 = jnp.zeros(12)
    J = jax.jit(jax.jacfwd(lambda x: d.sdc_A(P, x)))(x0)
    # (gradients through expm itself are mpnc_jax.linalg.discretize's tests; compiling
    # grad-of-expm here costs ~10 s)
    assert np.all(np.isfinite(np.asarray(J)))
    # d A[u, theta] / d theta = -g d(sinc)/dtheta -> 0 at 0; -g (-theta/3) near 0
    dA = jax.jit(jax.grad(lambda t: d.sdc_A(P, jnp.zeros(12).at[d.ITHETA].set(t))[d.IU, d.ITHETA]))
    for t in [0.0, 0.99e-4, 1.01e-4, 0.3]:
        t = float(t)
        ref = -P.g * (np.cos(t) / t - np.sin(t) / t ** 2) if t > 0 else 0.0
        assert float(dA(t)) == pytest.approx(ref, rel=1e-6, abs=1e-12)
    # d A[w, phi]/d phi = g d((cos phi - 1)/phi)/dphi = -g/2 at 0
    dB = jax.jit(jax.grad(lambda t: d.sdc_A(P, jnp.zeros(12).at[d.IPHI].set(t))[d.IW, d.IPHI]))
    assert float(dB(0.0)) == pytest.approx(-P.g / 2)


def test_phi_and_design_pair_vs_scipy():
    X = random_states(4, seed=3)
    B_r = np.random.default_rng(4).normal(size=(12, 4))
    pair = jax.jit(jax.vmap(lambda x: d.design_sdc(P, x, B_r, DT)))
    Phis, Gams = pair(X)
    Phis_alone = jax.jit(jax.vmap(lambda x: d.sdc_Phi(P, x, DT)))(X)
    As = np.asarray(_sdc_A_batch(X))
    for k, A in enumerate(As):
        Phi_ref, Gam_ref, *_ = scipy.signal.cont2discrete((A, B_r, np.eye(12), 0), DT, method="zoh")
        np.testing.assert_allclose(Phis[k], scipy.linalg.expm(A * DT), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(Phis_alone[k], Phi_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(Gams[k], Gam_ref, rtol=1e-11, atol=1e-12)


def _actuated_double_integrator(tau):
    """States (pos, vel, actuator), actuator' = (u - actuator)/tau, vel' = actuator."""
    A = np.array([[0, 1, 0], [0, 0, 1], [0, 0, -1 / tau]], float)
    B = np.array([[0], [0], [1 / tau]], float)
    return A, B


def test_quasi_steady_gamma_actuator_limit():
    A_di = np.array([[0.0, 1.0], [0.0, 0.0]])
    zoh_di = np.array([[DT ** 2 / 2], [DT]])  # actuator-free ZOH of the double integrator
    idx = np.array([0, 1])
    qs_input = jax.jit(lambda A, B: d.quasi_steady_input(A, B, idx))
    qs_gamma = jax.jit(lambda A, B: d.quasi_steady_gamma(A, B, idx, A_di, DT))
    errs = []
    for tau in [1e-2, 1e-3, 1e-4]:
        A, B = _actuated_double_integrator(tau)
        B_r = np.asarray(qs_input(A, B))
        np.testing.assert_allclose(B_r, [[0.0], [1.0]], atol=1e-12)
        G = np.asarray(qs_gamma(A, B))
        np.testing.assert_allclose(G, zoh_di, rtol=1e-12)
        # the one-sample map of the full system (slow rows) converges to it, O(tau)
        G1 = scipy.signal.cont2discrete((A, B, np.eye(3), 0), DT, method="zoh")[1][:2]
        errs.append(np.max(np.abs(G1 - G) / np.abs(G)))
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-2
    assert errs[1] / errs[2] == pytest.approx(10.0, rel=0.05)  # first order in tau
    # a lag comparable to the sample: the one-sample map under-states control power
    A, B = _actuated_double_integrator(DT)
    G1 = scipy.signal.cont2discrete((A, B, np.eye(3), 0), DT, method="zoh")[1][:2]
    ratio = G1[:, 0] / zoh_di[:, 0]
    assert np.all(ratio < 0.6) and np.all(ratio > 0.2)


def test_quasi_steady_singular_perturbation_general():
    """Slow rows of the exact ZOH with fast block / eps -> reduced-model ZOH as eps -> 0."""
    rng = np.random.default_rng(5)
    ns, nf, m = 4, 3, 2
    A = rng.normal(size=(ns + nf, ns + nf)) * 0.3
    A[ns:, ns:] = -np.eye(nf) * 2.0 + rng.normal(size=(nf, nf)) * 0.2
    B = rng.normal(size=(ns + nf, m))
    perm = rng.permutation(ns + nf)  # scramble the state order
    inv = np.argsort(perm)
    slow_idx = inv[:ns]              # positions of the original slow states
    Ass, Asf, Afs, Aff = A[:ns, :ns], A[:ns, ns:], A[ns:, :ns], A[ns:, ns:]
    A_red = Ass - Asf @ np.linalg.solve(Aff, Afs)
    qs_input = jax.jit(lambda A, B: d.quasi_steady_input(A, B, slow_idx))
    qs_gamma = jax.jit(lambda A, B: d.quasi_steady_gamma(A, B, slow_idx, A_red, DT))
    errs = []
    for eps in [1e-2, 1e-3]:
        S = np.diag(np.concatenate([np.ones(ns), np.ones(nf) / eps]))
        Ae, Be = (S @ A)[np.ix_(perm, perm)], (S @ B)[perm]
        B_r = np.asarray(qs_input(Ae, Be))
        np.testing.assert_allclose(B_r, B[:ns] - Asf @ np.linalg.solve(Aff, B[ns:]), rtol=1e-10, atol=1e-12)
        G = np.asarray(qs_gamma(Ae, Be))
        G1 = scipy.signal.cont2discrete((Ae, Be, np.eye(ns + nf), np.zeros((ns + nf, m))), DT,
                                        method="zoh")[1][slow_idx]
        errs.append(np.max(np.abs(G1 - G)) / np.max(np.abs(G)))
    assert errs[1] < errs[0] / 5 and errs[1] < 1e-2


def test_controller_state_and_indices():
    s = jnp.arange(26.0)
    x = np.asarray(d.controller_state(s))
    # truth: u0 v1 w2 p3 q4 r5 phi6 theta7 psi8 x9 y10 z11
    expect = {d.IU: 0, d.IW: 2, d.IQ: 4, d.ITHETA: 7, d.IV: 1, d.IP: 3, d.IPHI: 6,
              d.IR: 5, d.IPSI: 8, d.IX: 9, d.IY: 10, d.IZ: 11}
    for i, j in expect.items():
        assert x[i] == j
    assert sorted(np.concatenate([d.TRUTH_TO_CONTROLLER, d.TRUTH_FAST]).tolist()) == list(range(26))
    with pytest.raises(ValueError):
        d.controller_state(jnp.zeros(12))


def test_bad_input():
    with pytest.raises(ValueError):
        d.sdc_A(P, jnp.zeros(11))
    with pytest.raises(ValueError):
        d.drift6(P, jnp.full(12, jnp.nan))
    A, B = _actuated_double_integrator(0.01)
    with pytest.raises(ValueError):
        d.quasi_steady_input(A, B, np.array([0, 0]))
    with pytest.raises(ValueError):
        d.quasi_steady_gamma(A, B, np.array([0, 1]), np.eye(3), DT)
