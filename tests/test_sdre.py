"""SDRE gain: equals LQR on linear systems; gradients; vmap; fallback."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

from mpnc_jax import SDRE, dlqr, lqr, sdre_gain
from mpnc_jax.systems.scalar import ScalarPlant


def _linear(seed=0, n=3, m=1):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= 1.05 / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(n, m))
    return A, B, np.diag(rng.uniform(0.5, 2.0, n)), np.eye(m)


def _nonlinear_sdc(x):
    """A 3-state SDC pair (discrete) depending smoothly on x."""
    A = jnp.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.1], [0.0, 0.0, 1.0]])
    A = A + 0.05 * jnp.outer(jnp.sin(x), jnp.cos(x))
    B = jnp.stack([0.0 * x[0], 0.1 + 0.02 * x[1] ** 2, 1.0 + 0.1 * jnp.tanh(x[2])])[:, None]
    return A, B


@pytest.mark.parametrize("discrete", [True, False])
def test_sdre_on_linear_system_equals_lqr(discrete):
    A, B, Q, R = _linear()
    g = sdre_gain(lambda x: (jnp.asarray(A), jnp.asarray(B)), jnp.ones(3), Q, R, discrete=discrete)
    K, P, _ = (dlqr if discrete else lqr)(A, B, Q, R)
    Pref = (sl.solve_discrete_are if discrete else sl.solve_continuous_are)(A, B, Q, R)
    assert bool(g.ok)
    np.testing.assert_allclose(g.P, Pref, rtol=1e-9)
    np.testing.assert_allclose(g.K, K, rtol=1e-12)


def test_sdre_vmaps_over_states_and_matches_per_state():
    Q, R = np.eye(3), np.eye(1)
    X = np.random.default_rng(1).uniform(-1, 1, size=(16, 3))
    batch = jax.jit(jax.vmap(lambda x: sdre_gain(_nonlinear_sdc, x, Q, R)))(X)
    assert np.all(np.asarray(batch.ok))
    for i in (0, 7):
        A, B = (np.asarray(M) for M in _nonlinear_sdc(jnp.asarray(X[i])))
        P = sl.solve_discrete_are(A, B, Q, R)
        np.testing.assert_allclose(batch.P[i], P, rtol=1e-9)
        np.testing.assert_allclose(batch.K[i], np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A), rtol=1e-9)


def test_sdre_gradients_wrt_x_q_r_vs_fd():
    x = jnp.array([0.3, -0.5, 0.8])
    Q, R = jnp.diag(jnp.array([1.0, 2.0, 0.5])), jnp.array([[0.7]])
    e = jnp.array([1.0, -2.0, 0.5])

    def u_of(x, Q, R):  # u_sd = -K(x) e
        return jnp.sum(-sdre_gain(_nonlinear_sdc, x, Q, R).K @ e)

    def u_ref(x, Q, R):  # scipy reference
        A, B = (np.asarray(M) for M in _nonlinear_sdc(jnp.asarray(x)))
        P = sl.solve_discrete_are(A, B, Q, R)
        return float(np.sum(-np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A) @ np.asarray(e)))

    gx, gQ, gR = jax.grad(u_of, argnums=(0, 1, 2))(x, Q, R)
    rng = np.random.default_rng(2)
    dx, dQ, dR = rng.normal(size=3), np.diag(rng.normal(size=3)), np.array([[0.3]])
    h = 1e-6
    xn, Qn, Rn = (np.asarray(v) for v in (x, Q, R))
    fd = (u_ref(xn + h * dx, Qn + h * dQ, Rn + h * dR) - u_ref(xn - h * dx, Qn - h * dQ, Rn - h * dR)) / (2 * h)
    ad = np.sum(np.asarray(gx) * dx) + np.sum(np.asarray(gQ) * dQ) + np.sum(np.asarray(gR) * dR)
    assert abs(ad - fd) < 1e-6 * max(1.0, abs(fd))


def test_fallback_at_uncontrollable_state_scalar_example():
    """x = 0 in x+ = sin x + x cos(x) u: Gamma = 0, Phi = 1, no stabilizing solution."""
    plant = ScalarPlant()
    Q, R = np.eye(1), np.eye(1)
    g0 = sdre_gain(plant.sdc, jnp.zeros(1), Q, R)
    assert not bool(g0.ok) and np.all(np.isnan(g0.K))
    Kfb = jnp.array([[0.5]])
    g = sdre_gain(plant.sdc, jnp.zeros(1), Q, R, fallback_K=Kfb)
    assert not bool(g.ok)
    np.testing.assert_allclose(g.K, Kfb)
    # The fallback does not stabilize the frozen pair (Phi - Gamma K = 1): P falls back to Q.
    np.testing.assert_allclose(g.P, Q)
    # At x = 1 the pair is controllable: certified, equals the scalar DARE by scipy.
    g1 = sdre_gain(plant.sdc, jnp.ones(1), Q, R, fallback_K=Kfb)
    Phi, Gam = (np.asarray(M) for M in plant.sdc(jnp.ones(1)))
    assert bool(g1.ok)
    np.testing.assert_allclose(g1.P, sl.solve_discrete_are(Phi, Gam, Q, R), rtol=1e-10)
    # Gradients through the selection stay finite at the failing state.
    gr = jax.grad(lambda x: jnp.sum(sdre_gain(plant.sdc, x, Q, R, fallback_K=Kfb).K)
                  + jnp.sum(sdre_gain(plant.sdc, x, Q, R, fallback_K=Kfb).P))(jnp.zeros(1))
    assert np.all(np.isfinite(gr))


def test_fallback_cost_is_the_fallback_gains_stein_cost():
    # Uncontrollable unstable mode, but a fallback gain cannot fix it either; use a
    # pair whose DARE fails only through the certificate: uncontrollable mode at -1.
    A = np.diag([-1.0, 0.5])
    B = np.array([[0.0], [1.0]])
    Q, R = np.eye(2), np.eye(1)
    Kfb = np.array([[0.0, 0.2]])
    g = sdre_gain(lambda x: (jnp.asarray(A), jnp.asarray(B)), jnp.zeros(2), Q, R, fallback_K=Kfb)
    assert not bool(g.ok)
    np.testing.assert_allclose(g.P, Q)  # rho(A - B Kfb) = 1: infinite cost -> Q
    A2 = np.diag([0.999999, 0.5])  # stable but the cert margin is not what fails here:
    B2 = np.array([[1e-3], [1.0]])
    g2 = sdre_gain(lambda x: (jnp.asarray(A2), jnp.asarray(B2)), jnp.zeros(2), Q, R, fallback_K=Kfb)
    assert bool(g2.ok)
    Acl = A2 - B2 @ Kfb
    Pfb = jnp.asarray(sl.solve_discrete_lyapunov(Acl.T, Q + Kfb.T @ R @ Kfb))
    from mpnc_jax.control.sdre import _fallback_cost
    np.testing.assert_allclose(_fallback_cost(A2, B2, Q, R, Kfb, True), Pfb, rtol=1e-9)


def test_sdre_config_object_matches_function_and_is_a_pytree():
    Q, R = jnp.eye(3), jnp.eye(1)
    design = SDRE(Q=Q, R=R)
    x = jnp.array([0.1, 0.2, -0.3])
    a = design.gain(_nonlinear_sdc, x)
    b = sdre_gain(_nonlinear_sdc, x, Q, R)
    np.testing.assert_allclose(a.K, b.K)
    e = jnp.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(design.control(_nonlinear_sdc, x, e), -b.K @ e)
    leaves = jax.tree_util.tree_leaves(design)
    assert len(leaves) == 2  # Q, R (fallback None); `discrete` is static
    u = jax.jit(lambda d, x: d.control(_nonlinear_sdc, x, e))(design, x)
    np.testing.assert_allclose(u, -b.K @ e, rtol=1e-12)


def test_definite_weights_leave_the_newton_fallback_out_with_the_same_gains():
    """An SDRE built from concrete Q > 0, R > 0 solves without the Riccati solver's Newton
    fallback (``fallback_newton = 0``: a smaller program); semidefinite, indefinite,
    non-square, non-finite or traced weights keep it. The gains are those of the default
    solve, bit for bit, and ``replace`` re-checks the weights."""
    from mpnc_jax.control.sdre import definite_weights
    from mpnc_jax.linalg import DEFAULT_OPTIONS

    Q, R = jnp.diag(jnp.array([1.0, 0.5, 2.0])), jnp.eye(1)
    design = SDRE(Q=Q, R=R)
    assert design.weights_definite and design.solve_options.fallback_newton == 0
    assert design.options == DEFAULT_OPTIONS           # what the user gave is kept as given
    x = jnp.array([0.1, 0.2, -0.3])
    a, b = design.gain(_nonlinear_sdc, x), sdre_gain(_nonlinear_sdc, x, Q, R)
    np.testing.assert_array_equal(a.K, b.K)
    np.testing.assert_array_equal(a.P, b.P)
    semi = design.replace(Q=jnp.diag(jnp.array([1.0, 0.0, 2.0])))
    assert not semi.weights_definite and semi.solve_options == DEFAULT_OPTIONS
    assert not definite_weights(jnp.diag(jnp.array([1.0, -1.0, 2.0])), R)
    assert not definite_weights(Q, jnp.zeros((1, 1)))
    assert not definite_weights(jnp.ones(3), R)
    assert not definite_weights(Q.at[0, 0].set(jnp.nan), R)
    seen = []
    jax.jit(lambda Q: seen.append(SDRE(Q=Q, R=R).weights_definite) or Q)(Q)
    assert seen == [False]                              # traced weights: not checked, fallback kept
    assert jax.tree_util.tree_structure(design) != jax.tree_util.tree_structure(semi)


def test_fallback_under_vmap_matches_per_state():
    """The fallback's cost runs under ``lax.cond`` (only where the solve failed); under vmap
    that is a select, and each state gets what it gets alone."""
    plant = ScalarPlant()
    Q, R, Kfb = jnp.eye(1), jnp.eye(1), jnp.array([[0.5]])
    xs = jnp.array([0.0, 1.0, -0.5])
    vm = jax.vmap(lambda x: sdre_gain(plant.sdc, x, Q, R, fallback_K=Kfb))(xs[:, None])
    for i, x in enumerate(xs):
        g = sdre_gain(plant.sdc, x[None], Q, R, fallback_K=Kfb)
        np.testing.assert_array_equal(vm.ok[i], g.ok)
        np.testing.assert_allclose(vm.K[i], g.K, rtol=1e-13)
        np.testing.assert_allclose(vm.P[i], g.P, rtol=1e-13)
    assert not bool(vm.ok[0]) and bool(vm.ok[1])
