"""dlqr / lqr in python-control's convention against scipy references."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

import mpnc_jax


def _system(rng, n=4, m=2):
    A = rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    C = rng.normal(size=(n, n))
    return A, B, C @ C.T / n + 0.1 * np.eye(n), np.eye(m) * rng.uniform(0.5, 2.0)


def test_dlqr_matches_scipy_and_convention():
    rng = np.random.default_rng(0)
    A, B, Q, R = _system(rng)
    A *= 1.1 / np.max(np.abs(np.linalg.eigvals(A)))  # open-loop unstable
    K, P, E = mpnc_jax.dlqr(A, B, Q, R)
    Pref = sl.solve_discrete_are(A, B, Q, R)
    Kref = np.linalg.solve(R + B.T @ Pref @ B, B.T @ Pref @ A)
    np.testing.assert_allclose(P, Pref, rtol=1e-9)
    np.testing.assert_allclose(K, Kref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.sort_complex(np.asarray(E)),
                               np.sort_complex(np.linalg.eigvals(A - B @ Kref)), atol=1e-9)
    assert np.all(np.abs(E) < 1)
    # u = -K x drives the state to zero.
    x = np.ones(4)
    for _ in range(300):
        x = A @ x - B @ (np.asarray(K) @ x)
    assert np.linalg.norm(x) < 1e-6


def test_lqr_matches_scipy_and_convention():
    rng = np.random.default_rng(1)
    A, B, Q, R = _system(rng)
    K, P, E = mpnc_jax.lqr(A, B, Q, R)
    Pref = sl.solve_continuous_are(A, B, Q, R)
    np.testing.assert_allclose(P, Pref, rtol=1e-9)
    np.testing.assert_allclose(K, np.linalg.solve(R, B.T @ Pref), rtol=1e-9, atol=1e-12)
    assert np.all(np.asarray(E).real < 0)
    np.testing.assert_allclose(np.sort_complex(np.asarray(E)),
                               np.sort_complex(np.linalg.eigvals(A - B @ np.asarray(K))), atol=1e-9)


def test_dlqr_under_jit_and_gradient_of_gain():
    rng = np.random.default_rng(2)
    A, B, Q, R = _system(rng)
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    K, P, E = jax.jit(mpnc_jax.dlqr)(A, B, Q, R)
    np.testing.assert_allclose(P, sl.solve_discrete_are(A, B, Q, R), rtol=1e-9)
    # Eigenvalues carry no gradient; the gain does (vs central differences on scipy).
    W = rng.normal(size=K.shape)
    g = jax.grad(lambda q: jnp.sum(W * mpnc_jax.dlqr(A, B, q, R)[0]))(Q)
    D = rng.normal(size=Q.shape)
    D = D + D.T
    h = 1e-6

    def kref(q):
        Pq = sl.solve_discrete_are(A, B, q, R)
        return np.linalg.solve(R + B.T @ Pq @ B, B.T @ Pq @ A)

    fd = (np.sum(W * kref(Q + h * D)) - np.sum(W * kref(Q - h * D))) / (2 * h)
    assert abs(np.sum(np.asarray(g) * D) - fd) < 1e-6 * abs(fd)


def test_dlqr_uncertified_raises_eagerly_and_returns_nan_under_jit():
    A = np.diag([1.2, 0.5])
    B = np.array([[0.0], [1.0]])
    with pytest.raises(mpnc_jax.linalg.RiccatiError, match="stabilizable"):
        mpnc_jax.dlqr(A, B, np.eye(2), np.eye(1))
    K, P, E = jax.jit(mpnc_jax.dlqr)(A, B, np.eye(2), np.eye(1))
    assert np.all(np.isnan(K)) and np.all(np.isnan(P)) and np.all(np.isnan(E))
    sol = mpnc_jax.solve_dare_certified(A, B, np.eye(2), np.eye(1))
    assert not bool(sol.ok)
