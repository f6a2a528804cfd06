"""Automatic SDC factorization: A(x) x + B(x) u == f(x, u), analytic limits."""
import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax.control.sdc import auto_sdc, auto_sdc_joint, gauss_legendre_01, sdc_matrix
from mpnc_jax.systems.pendulum import Pendulum
from mpnc_jax.systems.scalar import ScalarPlant, scalar_transition


def _affine(x, u):
    """A 3-state control-affine test system with f(0, 0) = 0 (trig + polynomial)."""
    f0 = jnp.stack([
        jnp.sin(x[0]) * x[1] + x[2] ** 3,
        jnp.tanh(x[1] - 2.0 * x[2]) + x[0] * x[1] * x[2],
        jnp.exp(x[0]) - 1.0 - 0.5 * x[2],
    ])
    g = jnp.stack([
        jnp.stack([1.0 + x[0] ** 2, 0.0 * x[0]]),
        jnp.stack([jnp.cos(x[1]), x[2]]),
        jnp.stack([0.0 * x[0], 2.0 + jnp.sin(x[0])]),
    ])
    return f0 + g @ u


def test_gauss_legendre_01_integrates_polynomials():
    s, w = gauss_legendre_01(5)
    assert abs(float(jnp.sum(w)) - 1.0) < 1e-15
    for k in range(10):  # exact up to degree 2*5 - 1
        assert abs(float(jnp.sum(w * s ** k)) - 1.0 / (k + 1)) < 1e-14


def test_auto_sdc_reproduces_control_affine_f_on_random_states():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1.5, 1.5, size=(500, 3))
    U = rng.normal(size=(500, 2))
    rhs = np.asarray(jax.vmap(_affine)(X, U))
    # One compile: 24 nodes. The error is quadrature only and falls exponentially
    # with the node count (tanh has complex poles near the ray, so this f needs
    # more nodes than the pendulum; 8 nodes give ~1e-5 here, 16 ~1e-11).
    A, B = jax.jit(jax.vmap(auto_sdc(_affine, n_u=2, n_nodes=24)))(X)
    lhs = np.einsum("bij,bj->bi", A, X) + np.einsum("bij,bj->bi", B, U)
    assert np.max(np.abs(lhs - rhs)) < 1e-13
    # A(0) is the Jacobian at the origin; B(x) = f_u(x, 0).
    A0, _ = auto_sdc(_affine, 2)(jnp.zeros(3))
    np.testing.assert_allclose(A0, jax.jacfwd(_affine)(jnp.zeros(3), jnp.zeros(2)), atol=1e-15)


def test_auto_sdc_joint_exact_for_non_affine_f():
    def f(x, u):
        return jnp.stack([jnp.sin(x[0] + u[0]) * jnp.cos(x[1]), x[0] * u[0] ** 2 + jnp.tanh(x[1])])

    sdc = jax.vmap(auto_sdc_joint(f, n_nodes=10))
    rng = np.random.default_rng(1)
    X = rng.uniform(-1, 1, size=(200, 2))
    U = rng.uniform(-1, 1, size=(200, 1))
    A, B = sdc(X, U)
    lhs = np.einsum("bij,bj->bi", A, X) + np.einsum("bij,bj->bi", B, U)
    np.testing.assert_allclose(lhs, jax.vmap(f)(X, U), atol=1e-12)


def test_scalar_hand_sdc_equals_auto_sdc():
    plant = ScalarPlant()
    auto = jax.vmap(auto_sdc(scalar_transition, n_u=1, n_nodes=10))
    hand = jax.vmap(plant.sdc)
    X = np.linspace(-3.0, 3.0, 61)[:, None]
    Ah, Bh = hand(X)
    Aa, Ba = auto(X)
    np.testing.assert_allclose(Aa, Ah, atol=1e-13)
    np.testing.assert_allclose(Ba, Bh, atol=1e-15)
    np.testing.assert_allclose(Ah[:, 0, 0], np.sinc(X[:, 0] / np.pi), atol=1e-15)


def test_pendulum_auto_sdc_matches_analytic_factor_and_converges_in_nodes():
    p = Pendulum()
    th = np.linspace(-np.pi, np.pi, 201)
    X = np.stack([th, np.linspace(-2, 2, 201)], axis=1)
    errs = []
    for n_nodes in (2, 4, 8):
        A = jax.jit(jax.vmap(lambda x: sdc_matrix(lambda z: p.vector_field(z, jnp.zeros(1)), x, n_nodes)))(X)
        F = jax.vmap(lambda x: p.vector_field(x, jnp.zeros(1)))(X)
        errs.append(np.max(np.abs(np.einsum("bij,bj->bi", A, X) - F)))
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-12, errs
    A, B = jax.jit(jax.vmap(p.continuous_sdc))(X)
    np.testing.assert_allclose(A[:, 1, 0], 9.81 * np.sinc(th / np.pi), atol=1e-12)
    np.testing.assert_allclose(A[:, 0, 1], 1.0, atol=1e-15)
    np.testing.assert_allclose(B[:, :, 0], np.tile([0.0, 1.0], (201, 1)), atol=1e-15)


def test_auto_sdc_is_differentiable_in_x():
    sdc = auto_sdc(_affine, n_u=2)
    x = jnp.array([0.3, -0.2, 0.5])
    d = jnp.array([0.1, 0.4, -0.3])
    g = jax.jit(jax.jacfwd(lambda z: sdc(z)[0]))(x) @ d
    h = 1e-6
    jsdc = jax.jit(sdc)
    fd = (jsdc(x + h * d)[0] - jsdc(x - h * d)[0]) / (2 * h)
    np.testing.assert_allclose(g, fd, atol=1e-8)
    assert np.all(np.isfinite(jax.grad(lambda z: jnp.sum(sdc(z)[0]))(jnp.zeros(3))))
