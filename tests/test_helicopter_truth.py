"""Truth model: transformations (jit/vmap/grad), integration accuracy and stability,
closed-form pieces against independent references."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mpnc_jax.systems.helicopter as H
from mpnc_jax.systems.helicopter.rotor import asin_series, pitt_peters_Linv_apply, soft_sat

DEG = math.pi / 180.0


_step = jax.jit(H.step)  # parameters as an argument: one compile serves every mass


@pytest.fixture(scope="module")
def step_jit(params):
    return lambda s, c: _step(params, s, c)


def test_isa_density_against_standard_atmosphere(params):
    # US Standard Atmosphere 1976: 0.0023769 slug/ft^3 at sea level, 0.0020482 at 5000 ft
    assert float(H.density(params, 0.0)) == pytest.approx(0.0023769, rel=1e-6)
    assert float(H.density(params, -5000.0)) == pytest.approx(0.0020482, rel=1e-3)


def test_pitt_peters_closed_form_inverse_matches_numpy():
    """Shaft-axis closed-form L^-1 vs numerical inverse of the rotated wind-axis matrix."""
    rng = np.random.default_rng(0)
    k = 15 * np.pi / 64
    for _ in range(5):
        X, bw = rng.uniform(0.0, 0.9), rng.uniform(-np.pi, np.pi)
        lam = rng.normal(size=3)  # (lambda0, lambda1c, lambda1s), shaft axes
        # wind-axis L in ordering (lambda0, lambda1s, lambda1c)
        Lw = np.array([[0.5, 0, -k * X], [0, 2 * (1 + X * X), 0], [k * X, 0, 2 * (1 - X * X)]])
        c, s = np.cos(bw), np.sin(bw)
        l1cw, l1sw = c * lam[1] - s * lam[2], s * lam[1] + c * lam[2]
        yw = np.linalg.solve(Lw, np.array([lam[0], l1sw, l1cw]))  # (0, 1s, 1c) wind
        # back to shaft axes (inverse rotation)
        y1c = c * yw[2] + s * yw[1]
        y1s = -s * yw[2] + c * yw[1]
        got = np.array(pitt_peters_Linv_apply(X * c, X * s, *lam))
        np.testing.assert_allclose(got, [yw[0], y1c, y1s], rtol=1e-12, atol=1e-12)


def test_smooth_helpers_against_exact_functions():
    x = np.linspace(-0.4, 0.4, 41)
    np.testing.assert_allclose(np.asarray(asin_series(x)), np.arcsin(x), atol=4e-5)
    a = np.linspace(-0.6, 0.6, 25) * 0.25
    np.testing.assert_allclose(np.asarray(soft_sat(a, 0.25)), a * (1 + (a / 0.25) ** 8) ** -0.125,
                               rtol=1e-12)
    np.testing.assert_allclose(np.asarray(soft_sat(a, 0.25)), a, rtol=0.6 ** 8 / 8 + 1e-6)
    assert abs(float(soft_sat(10.0, 0.25))) <= 0.25 + 1e-12


def test_hover_trim_is_equilibrium_of_step(params, hover, step_jit):
    s1 = step_jit(hover.s, hover.c)
    # only positions/psi may move, and by a trim residual of ~1e-14 they must not
    np.testing.assert_allclose(np.asarray(s1), np.asarray(hover.s), atol=1e-9)


def test_rk4_step_matches_fine_integration(params, hover):
    """2 substeps (default) vs 20 substeps over 1 s of a 2-deg control perturbation."""
    fine = params.replace(n_substeps=20)
    c = hover.c + jnp.array([2.0, -1.0, 1.5, 2.0]) * DEG

    def run(p):
        f = jax.jit(lambda s: H.step(p, s, c))
        s = hover.s
        for _ in range(10):
            s = f(s)
        return np.asarray(s)

    a, b = run(params), run(fine)
    s0 = np.asarray(hover.s)
    for grp in (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15), slice(18, 21)):
        # per group (velocities, rates, angles, positions, flapping, inflow): error within
        # 0.5% of the largest change of that group over the second
        assert np.max(np.abs(a - b)[grp]) < 5e-3 * np.max(np.abs(b - s0)[grp]), grp


def test_one_sample_map_stable_where_the_plant_is(params, hover):
    """Eigenvalues of the linearized step: every decaying continuous mode maps inside the
    unit circle, only the plant's own unstable modes (the pitch oscillation) map outside,
    and at the physical rate exp(Re(lambda) dt)."""
    A, _ = H.linearize(params, hover.s, hover.c)
    Phi, _ = H.linearize_step(params, hover.s, hover.c)
    ec = np.linalg.eigvals(np.asarray(A))
    ed = np.linalg.eigvals(np.asarray(Phi))
    n_unstable_c = int(np.sum(ec.real > 1e-6))
    n_outside_d = int(np.sum(np.abs(ed) > 1.0 + 1e-6))
    assert n_unstable_c == 2 and n_outside_d == n_unstable_c
    assert np.max(np.abs(ed)) == pytest.approx(np.exp(np.max(ec.real) * params.dt), rel=1e-4)
    # fast modes (|lambda| > 4/s: flap, inflow, servo) strongly damped by the discrete map
    fast = ec[np.abs(ec) > 4.0]
    assert fast.size >= 12 and np.all(fast.real < 0)
    assert np.sort(np.abs(ed))[-(26 - fast.size) - 1] < 0.8
    # RK4 stability function R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24: one substep per
    # sample would be unstable (|R(dt lambda)| > 1 for the advancing flap mode)
    z = ec * params.dt
    assert np.max(np.abs(1 + z + z ** 2 / 2 + z ** 3 / 6 + z ** 4 / 24)) > 2.0


def test_tail_inflow_lag_model_consistent(params, hover):
    """Lag model (tail_inflow_dynamic) at 5 substeps: same trim, stable map, -120/s pole."""
    p = params.replace(tail_inflow_dynamic=True, n_substeps=5)
    tr = H.trim(p, 0.0, 100.0)
    assert bool(tr.converged)
    np.testing.assert_allclose(np.asarray(tr.c), np.asarray(hover.c), atol=1e-8)
    assert float(tr.s[21]) == pytest.approx(float(hover.s[21]), rel=1e-8)
    A, _ = H.linearize(p, tr.s, tr.c)
    ec = np.linalg.eigvals(np.asarray(A))
    assert np.min(ec.real) < -80.0  # the stiff tail-inflow pole (reference: -119/s)

    # discrete map of RK4 on the linearization, R(h lambda)^n: stable at 5 substeps
    # (h = 0.0194 s), unstable at the default 2 (why the quasi-steady form is default)
    def amp(n):
        z = ec * p.dt / n
        return np.abs(1 + z + z ** 2 / 2 + z ** 3 / 6 + z ** 4 / 24) ** n

    assert int(np.sum(amp(5) > 1.0 + 1e-6)) == 2 and np.max(amp(2)) > 1.5


def test_vmap_over_states_and_masses(params, hover, step_jit):
    rng = np.random.default_rng(1)
    masses = params.mass * jnp.array([0.9, 1.0, 1.1])
    S = jnp.stack([hover.s, hover.s, hover.s + 1e-2 * jnp.asarray(rng.normal(size=26))])
    # one batch over (state, parameter set) pairs
    batched = jax.jit(jax.vmap(lambda m, s: H.step(params.replace(mass=m), s, hover.c)))(masses, S)
    for i in range(3):
        np.testing.assert_allclose(np.asarray(batched[i]),
                                   np.asarray(_step(params.replace(mass=masses[i]), S[i], hover.c)),
                                   rtol=1e-10, atol=1e-12)
    # at the nominal-mass trim a lighter aircraft accelerates up (w < 0); over one sample
    # w changes by about g (1 - m0/m) dt
    dw = np.asarray(batched[:2, 2])
    expected = params.g * (1.0 - params.mass / np.asarray(masses[:2])) * params.dt
    np.testing.assert_allclose(dw, expected, rtol=0.1, atol=1e-9)


def test_finite_gradients_at_exact_hover_and_at_rest(params, hover):
    """No NaN/inf derivatives at exactly zero airspeed (atan2(0,0)/norm-at-zero hazards).

    Step: the exact Jacobian (forward mode, the compile shared with the other tests).
    Reverse mode (jax.grad) of the derivative w.r.t. state, command and parameters:
    the step is RK4 over this derivative, so its reverse pass uses these same
    vector-Jacobian products.
    """
    assert float(hover.s[0]) == 0.0 and float(hover.s[1]) == 0.0 and float(hover.s[2]) == 0.0
    rest = jnp.zeros(26).at[11].set(-100.0)  # at rest: no inflow, no flapping, zero command
    grad_d = jax.jit(jax.grad(lambda p, s, c: jnp.sum(H.deriv(p, s, c) ** 2), argnums=(0, 1, 2)))
    for s, c in ((hover.s, hover.c), (rest, jnp.zeros(4))):
        Js, Jc = H.linearize_step(params, s, c)
        assert np.all(np.isfinite(np.asarray(Js))) and np.all(np.isfinite(np.asarray(Jc)))
        leaves = jax.tree_util.tree_leaves(grad_d(params, s, c))
        assert all(np.all(np.isfinite(np.asarray(v))) for v in leaves)


def test_step_jacobian_matches_finite_differences(params, hover):
    rng = np.random.default_rng(2)
    scale = np.concatenate([np.full(3, 1.0), np.full(3, 0.02), np.full(3, 0.02), np.full(3, 1.0),
                            np.full(3, 0.005), np.full(3, 0.05), np.full(4, 0.002), np.full(4, 0.005)])
    s0 = hover.s + jnp.asarray(rng.normal(size=26) * scale)
    s0 = H.with_qs_tail_inflow(params, s0)
    c0 = hover.c + jnp.asarray(rng.normal(size=4)) * 0.5 * DEG
    f = jax.jit(lambda s, c: H.step(params, s, c))
    Js, Jc = H.linearize_step(params, s0, c0)
    Js, Jc = np.asarray(Js), np.asarray(Jc)
    for j in list(rng.choice(26, size=8, replace=False)) + [2, 4, 13, 18]:
        h = 1e-6 * max(1.0, abs(float(s0[j])))
        e = jnp.zeros(26).at[j].set(h)
        fd = (np.asarray(f(s0 + e, c0)) - np.asarray(f(s0 - e, c0))) / (2 * h)
        np.testing.assert_allclose(Js[:, j], fd, rtol=1e-5, atol=1e-7 * max(1.0, np.abs(fd).max()))
    for j in range(4):
        h = 1e-7
        e = jnp.zeros(4).at[j].set(h)
        fd = (np.asarray(f(s0, c0 + e)) - np.asarray(f(s0, c0 - e))) / (2 * h)
        np.testing.assert_allclose(Jc[:, j], fd, rtol=1e-5, atol=1e-7 * max(1.0, np.abs(fd).max()))


def test_command_saturation_before_servos(params, hover):
    lim = np.asarray(H.control_limits(params))
    np.testing.assert_allclose(lim / DEG, [20, 20, 20, 45])
    big = jnp.array([0.9, -0.9, 0.9, 1.5])
    d_big = H.deriv(params, hover.s, big)
    d_lim = H.deriv(params, hover.s, jnp.asarray(lim * np.sign(np.asarray(big))))
    np.testing.assert_allclose(np.asarray(d_big), np.asarray(d_lim), rtol=0, atol=0)
    # servo first-order lag: d theta/dt = (c - theta)/tau
    d = H.deriv(params, hover.s, hover.c + 1.0 * DEG)
    np.testing.assert_allclose(np.asarray(d[22:26]), np.full(4, DEG / params.tau_servo), rtol=1e-12)


def test_float32_step_keeps_dtype_and_matches_float64(params, hover):
    p32 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), params)
    c = hover.c + jnp.array([0.01, -0.005, 0.002, 0.003])   # off trim: every state moves
    out = jax.jit(lambda s, c: H.step(p32, s, c))(hover.s.astype(jnp.float32), c.astype(jnp.float32))
    assert out.dtype == jnp.float32
    ref = np.asarray(jax.jit(lambda s, c: H.step(params, s, c))(hover.s, c))
    # every state within 16 float32 ulps (eps 1.19e-7) of the float64 step, relative to
    # max(1, |state|): observed at most 2.4e-7 (w-velocity and the inflow states)
    np.testing.assert_array_less(np.abs(np.asarray(out, np.float64) - ref), 16 * 1.19e-7 * np.maximum(1.0, np.abs(ref)))
