"""Forward mode and second derivatives of the Riccati / Stein / Lyapunov solvers.

References are independent: central finite differences (float64) of scipy's
``solve_discrete_are`` / ``solve_continuous_are`` (with E and S) and
``solve_discrete_lyapunov``; the modes (jvp, jacfwd, jacrev, grad, hessian, and
vmap of each) are also checked against each other.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

from mpnc_jax.linalg import solve_care_certified, solve_dare_certified, solve_stein

n, m = 3, 2


def _problem(eq, seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    if eq == "dare":
        A *= 1.1 / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(n, m))
    Q = np.eye(n) + 0.1 * (lambda M: M @ M.T)(rng.normal(size=(n, n)))
    R = np.diag([1.0, 2.0])
    E = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    S = 0.05 * rng.normal(size=(n, m))
    return A, B, Q, R, E, S


def _ours(eq):
    solve = solve_dare_certified if eq == "dare" else solve_care_certified

    def f(A, B, Q, R, E, S):
        s = solve(A, B, Q, R, E=E, S=S)
        return s.P, s.K
    return f


def _scipy(eq, A, B, Q, R, E, S):
    if eq == "dare":
        X = sl.solve_discrete_are(A, B, Q, R, E, S)
        K = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A + S.T)
    else:
        X = sl.solve_continuous_are(A, B, Q, R, E, S)
        K = np.linalg.solve(R, B.T @ X @ E + S.T)
    return X, K


def _sym(X):
    return 0.5 * (X + X.T)


def _directions(seed):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, n)), rng.normal(size=(n, m)), _sym(rng.normal(size=(n, n))),
            _sym(rng.normal(size=(m, m))), rng.normal(size=(n, n)), rng.normal(size=(n, m)))


@pytest.mark.parametrize("eq", ["dare", "care"])
def test_jvp_matches_central_differences_in_every_argument(eq):
    p = _problem(eq, 1)
    d = _directions(2)
    (P, K), (dP, dK) = jax.jit(lambda p, d: jax.jvp(_ours(eq), p, d))(p, d)
    h = 1e-6
    plus = _scipy(eq, *(x + h * dx for x, dx in zip(p, d)))
    minus = _scipy(eq, *(x - h * dx for x, dx in zip(p, d)))
    for ad, fp, fm in zip((dP, dK), plus, minus):
        fd = (fp - fm) / (2 * h)
        assert np.linalg.norm(np.asarray(ad) - fd) <= 1e-6 * np.linalg.norm(fd)


@pytest.mark.parametrize("eq", ["dare", "care"])
def test_jacfwd_equals_jacrev_and_grad(eq):
    p = _problem(eq, 3)
    W = np.random.default_rng(4).normal(size=(n, n))

    def loss(*args):
        P, K = _ours(eq)(*args)
        return jnp.sum(W * P) + jnp.sum(K ** 2)

    argnums = tuple(range(6))
    jf = jax.jit(jax.jacfwd(loss, argnums=argnums))(*p)
    jr = jax.jit(jax.jacrev(loss, argnums=argnums))(*p)
    g = jax.jit(jax.grad(loss, argnums=argnums))(*p)
    for a, b, c in zip(jf, jr, g):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(b, c, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("eq", ["dare", "care"])
def test_second_derivative_matches_finite_differences(eq):
    """d' H d of a scalar loss along one direction in all six arguments, against the
    central second difference of the scipy loss (h = 1e-4: error ~1e-8 relative)."""
    p = _problem(eq, 5)
    d = _directions(6)
    W = np.random.default_rng(7).normal(size=(n, n))

    def loss_t(t):
        P, K = _ours(eq)(*(x + t * dx for x, dx in zip(p, d)))
        return jnp.sum(W * P) + jnp.sum(K ** 2)

    def loss_ref(t):
        X, K = _scipy(eq, *(x + t * dx for x, dx in zip(p, d)))
        return np.sum(W * X) + np.sum(K ** 2)

    h = 1e-4
    fd2 = (loss_ref(h) - 2 * loss_ref(0.0) + loss_ref(-h)) / h ** 2
    ad2 = float(jax.jit(jax.hessian(loss_t))(0.0))
    # Also forward-over-reverse and reverse-over-forward agree.
    ad2b = float(jax.jit(jax.jacrev(jax.jacfwd(loss_t)))(0.0))
    assert abs(ad2 - fd2) <= 1e-5 * abs(fd2), (ad2, fd2)
    assert abs(ad2b - ad2) <= 1e-10 * abs(ad2)


def test_vmap_of_jvp_grad_and_hessian_equals_per_item():
    probs = [_problem("dare", s) for s in (10, 11, 12)]
    stack = tuple(np.stack(x) for x in zip(*probs))
    d = _directions(13)
    f = _ours("dare")

    def jvp_P(*args):
        return jax.jvp(lambda *a: f(*a)[0], args, d)[1]

    def loss(A, B, Q, R, E, S):
        return jnp.sum(f(A, B, Q, R, E, S)[0] ** 2)

    hess_Q = jax.hessian(loss, argnums=2)
    vj = jax.jit(jax.vmap(jvp_P))(*stack)
    vg = jax.jit(jax.vmap(jax.grad(loss, argnums=(0, 5))))(*stack)
    vh = jax.jit(jax.vmap(hess_Q))(*stack)
    for i, pr in enumerate(probs):
        np.testing.assert_allclose(vj[i], jax.jit(jvp_P)(*pr), rtol=1e-9, atol=1e-12)
        g1 = jax.jit(jax.grad(loss, argnums=(0, 5)))(*pr)
        for a, b in zip(vg, g1):
            np.testing.assert_allclose(a[i], b, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(vh[i], jax.jit(hess_Q)(*pr), rtol=1e-8, atol=1e-10)


def test_forward_mode_is_nan_safe_where_the_certificate_fails():
    # Uncontrollable unstable mode: not certified; masked outputs get zero derivatives
    # in forward mode as in reverse mode.
    A = np.diag([1.2, 0.5, -0.3])
    B = np.array([[0.0], [1.0], [0.5]])
    Q, R = np.eye(3), np.eye(1)

    def loss(A, B):
        s = solve_dare_certified(A, B, Q, R)
        return jnp.sum(jnp.where(s.ok, s.P, 0.0)) + jnp.sum(jnp.where(s.ok, s.K, 0.0))

    assert not bool(solve_dare_certified(A, B, Q, R).ok)
    for jac in (jax.jacfwd, jax.jacrev):
        gA, gB = jac(loss, argnums=(0, 1))(A, B)
        assert np.all(gA == 0) and np.all(gB == 0)
    hA = jax.hessian(loss)(A, B)
    assert np.all(np.isfinite(hA)) and np.all(hA == 0)


def test_stein_forward_and_second_order_vs_fd():
    rng = np.random.default_rng(20)
    A = rng.normal(size=(4, 4))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    Q = rng.normal(size=(4, 4))
    dA, dQ = rng.normal(size=(4, 4)), rng.normal(size=(4, 4))
    W = rng.normal(size=(4, 4))

    def f(t):
        return jnp.sum(W * solve_stein(A + t * dA, Q + t * dQ))

    def fr(t):
        return np.sum(W * sl.solve_discrete_lyapunov(A + t * dA, Q + t * dQ))

    h1, h2 = 1e-6, 1e-4
    d1 = (fr(h1) - fr(-h1)) / (2 * h1)
    d2 = (fr(h2) - 2 * fr(0.0) + fr(-h2)) / h2 ** 2
    assert abs(float(jax.jacfwd(f)(0.0)) - d1) <= 1e-7 * abs(d1)
    assert abs(float(jax.hessian(f)(0.0)) - d2) <= 1e-5 * abs(d2)
