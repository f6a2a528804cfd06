"""expm (no batched LAPACK call) and zero-order hold against scipy."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl
from scipy.signal import cont2discrete

from mpnc_jax import discretize, expm

_vexpm = jax.jit(jax.vmap(expm))


def test_expm_matches_scipy_over_norms():
    rng = np.random.default_rng(0)
    scales = 10.0 ** np.linspace(-6, 1.5, 40)  # 0 .. ~5 squarings; exp stays finite
    Ms = rng.normal(size=(40, 6, 6)) * scales[:, None, None]
    E = np.asarray(_vexpm(Ms))
    for M, e in zip(Ms, E):
        ref = sl.expm(M)
        # Relative to the norm of exp(M): rounding in the squarings grows with ||M||.
        assert np.linalg.norm(e - ref) <= 1e-12 * np.linalg.norm(ref) * max(1.0, np.linalg.norm(M, 1))


def test_expm_special_cases():
    np.testing.assert_allclose(expm(np.zeros((3, 3))), np.eye(3), atol=0)
    N = np.diag([1.0, 1.0], 1)  # nilpotent
    np.testing.assert_allclose(expm(N), np.eye(3) + N + N @ N / 2, atol=1e-15)
    rot = np.array([[0.0, -np.pi], [np.pi, 0.0]])
    np.testing.assert_allclose(expm(rot), -np.eye(2), atol=1e-14)
    assert np.all(np.isnan(expm(np.eye(2) * 1e8, max_squarings=4)))
    with pytest.raises(ValueError):
        expm(np.ones((2, 3)))
    with pytest.raises(ValueError, match="real"):
        expm(np.eye(2) * 1j)
    with pytest.raises(ValueError, match="max_squarings"):
        expm(np.eye(2), max_squarings=-1)


def test_expm_derivatives_match_scipy_frechet():
    """jvp (custom rule), grad (its transpose) and vmapped jvp against scipy.linalg.expm_frechet,
    at norms needing 0 to 5 squarings (the forward pass's while_loop vs the rule's masked loop)."""
    rng = np.random.default_rng(4)
    As = [rng.normal(size=(5, 5)) * sc for sc in (0.05, 1.0, 4.0, 20.0)]
    Es = [rng.normal(size=(5, 5)) for _ in As]
    for A, E in zip(As, Es):
        ref_exp, ref_L = sl.expm_frechet(A, E)
        val, L = jax.jvp(expm, (A,), (E,))
        scale = np.linalg.norm(ref_L) * max(1.0, np.linalg.norm(A, 1))
        np.testing.assert_allclose(val, ref_exp, rtol=1e-12 * max(1.0, np.linalg.norm(A, 1)))
        assert np.linalg.norm(np.asarray(L) - ref_L) <= 1e-11 * scale
        # reverse mode: <W, L(A, E)> = <grad_A <W, expm(A)>, E>
        W = rng.normal(size=A.shape)
        g = jax.grad(lambda M: jnp.sum(W * expm(M)))(A)
        np.testing.assert_allclose(np.sum(np.asarray(g) * E), np.sum(W * ref_L), rtol=1e-10)
    Lb = jax.vmap(lambda A, E: jax.jvp(expm, (A,), (E,))[1])(np.stack(As), np.stack(Es))
    for A, E, L in zip(As, Es, Lb):
        ref_L = sl.expm_frechet(A, E)[1]
        assert np.linalg.norm(np.asarray(L) - ref_L) <= 1e-11 * np.linalg.norm(ref_L) * max(1.0, np.linalg.norm(A, 1))
    # beyond the cap the tangent is NaN like the value, and so is the gradient (reverse
    # mode of a masked tangent would otherwise read zeros); a rotation keeps exp finite
    rot = np.array([[0.0, 100.0], [-100.0, 0.0]])
    val, L = jax.jvp(lambda M: expm(M, max_squarings=2), (rot,), (np.eye(2),))
    assert np.all(np.isnan(val)) and np.all(np.isnan(L))
    assert np.all(np.isnan(jax.grad(lambda M: jnp.sum(expm(M, max_squarings=2)))(rot)))
    assert np.all(np.isfinite(jax.grad(lambda M: jnp.sum(expm(M, max_squarings=5)))(rot)))


def test_discretize_matches_cont2discrete():
    rng = np.random.default_rng(1)
    for n, m, dt in [(4, 2, 0.01), (12, 4, 0.097), (3, 1, 1.0)]:
        A = rng.normal(size=(n, n))
        B = rng.normal(size=(n, m))
        Phi, Gamma = discretize(A, B, dt)
        Pr, Gr, *_ = cont2discrete((A, B, np.eye(n), np.zeros((n, m))), dt, method="zoh")
        np.testing.assert_allclose(Phi, Pr, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(Gamma, Gr, rtol=1e-12, atol=1e-14)


def test_discretize_balances_a_large_input_block():
    """``discretize`` scales ``B`` by a power of two before the exponential (a diagonal
    similarity of the augmented matrix), so a large input block costs no squarings: for the
    helicopter's design model (dt = 0.097 s, ``||A dt||_1 ~ 3.4``, ``||B dt||_1 ~ 29``) the
    exponential needs none instead of three. Checked: agreement with scipy's ZOH as the
    input block grows by 12 decades, Gamma exactly (bitwise) linear in power-of-two
    scalings of B and Phi bitwise unchanged by them (the old augmented exponential squared
    once more per doubling of B, changing both at round-off), and the gradient in B."""
    import importlib

    D = importlib.import_module("mpnc_jax.linalg.discretize")
    rng = np.random.default_rng(5)
    A = rng.normal(size=(12, 12)) * 3.0
    B = rng.normal(size=(12, 4))
    dt = 0.097
    for scale in (1.0, 30.0, 1e3, 1e6, 1e12):
        Phi, Gamma = discretize(A, scale * B, dt)
        Pr, Gr, *_ = cont2discrete((A, scale * B, np.eye(12), np.zeros((12, 4))), dt, method="zoh")
        np.testing.assert_allclose(Phi, Pr, rtol=1e-12, atol=1e-14 * np.abs(Pr).max())
        np.testing.assert_allclose(Gamma, Gr, rtol=1e-11, atol=1e-14 * np.abs(Gr).max())
    P1, G1 = discretize(A, 64.0 * B, dt)
    for k in (7, 10, 20):
        Pk, Gk = discretize(A, 2.0 ** k * B, dt)
        assert np.array_equal(np.asarray(Pk), np.asarray(P1))
        assert np.array_equal(np.asarray(Gk), np.asarray(G1) * 2.0 ** (k - 6))
    # the augmented matrix the exponential sees needs only A's squarings
    Ad, Bd = jnp.asarray(A * dt), jnp.asarray(1e6 * B * dt)
    c = D._input_scale(jnp.asarray(1e6 * B), dt)
    M = jnp.block([[Ad, c * Bd], [jnp.zeros((4, 16))]])
    assert int(D._scaling(M, 20)) == int(D._scaling(Ad, 20))
    # gradient in B (linear map; the scale is piecewise constant): against the exact one
    W = rng.normal(size=(12, 4))
    gB = jax.grad(lambda B: jnp.sum(W * discretize(A, B, dt)[1]))(1e3 * B)
    Ph, Gh, *_ = cont2discrete((A, np.eye(12), np.eye(12), np.zeros((12, 12))), dt, method="zoh")
    np.testing.assert_allclose(gB, Gh.T @ W, rtol=1e-10, atol=1e-12 * np.abs(Gh.T @ W).max())


def test_discretize_gradient_vs_fd():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(3, 3))
    B = rng.normal(size=(3, 1))
    W1, W2 = rng.normal(size=(3, 3)), rng.normal(size=(3, 1))

    def loss(A, B, dt):
        Phi, Gamma = discretize(A, B, dt)
        return jnp.sum(W1 * Phi) + jnp.sum(W2 * Gamma)

    def ref(A, B, dt):
        M = np.zeros((4, 4))
        M[:3, :3], M[:3, 3:] = A, B
        E = sl.expm(M * dt)
        return np.sum(W1 * E[:3, :3]) + np.sum(W2 * E[:3, 3:])

    gA, gB, gdt = jax.grad(loss, argnums=(0, 1, 2))(A, B, 0.3)
    dA, dB, ddt = rng.normal(size=A.shape), rng.normal(size=B.shape), 0.7
    h = 1e-6
    fd = (ref(A + h * dA, B + h * dB, 0.3 + h * ddt) - ref(A - h * dA, B - h * dB, 0.3 - h * ddt)) / (2 * h)
    ad = np.sum(np.asarray(gA) * dA) + np.sum(np.asarray(gB) * dB) + float(gdt) * ddt
    assert abs(ad - fd) < 1e-7 * max(1.0, abs(fd))


def test_discretize_vmaps_and_validates():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(5, 3, 3))
    B = rng.normal(size=(5, 3, 2))
    Phi, Gamma = jax.vmap(discretize, in_axes=(0, 0, None))(A, B, 0.1)
    for i in range(5):
        p, g = discretize(A[i], B[i], 0.1)
        np.testing.assert_allclose(Phi[i], p, rtol=1e-13)
        np.testing.assert_allclose(Gamma[i], g, rtol=1e-13, atol=1e-16)
    with pytest.raises(ValueError, match="dt"):
        discretize(A[0], B[0], -0.1)
    with pytest.raises(ValueError, match="B"):
        discretize(A[0], B[0].T, 0.1)
    text = jax.jit(jax.vmap(discretize, in_axes=(0, 0, None))).lower(A, B, 0.1).as_text()
    assert "lapack" not in text.lower()


def test_expm_wide_batch_takes_the_chunked_path():
    """A vmapped batch above RiccatiOptions.cpu_chunk (150 > 64: padded chunks, unrolled Pade solve)
    equals scipy item by item, including items needing different numbers of squarings."""
    rng = np.random.default_rng(5)
    scales = np.repeat(10.0 ** np.linspace(-3, 1.2, 15), 10)
    Ms = rng.normal(size=(150, 7, 7)) * scales[:, None, None]
    E = np.asarray(jax.jit(jax.vmap(expm))(Ms))
    for M, e in zip(Ms, E):
        ref = sl.expm(M)
        assert np.linalg.norm(e - ref) <= 1e-12 * np.linalg.norm(ref) * max(1.0, np.linalg.norm(M, 1))


def test_unbatched_expm_solves_by_lu_and_vmapped_never_holds_lapack():
    """An unbatched expm solves its Pade system by LAPACK LU (for any unbatched method of the
    default ``RiccatiOptions``); vmapped ones, and every derivative (the Frechet recurrence), use the pure-jnp elimination. Both agree
    with scipy, and with each other to round-off, on the helicopter's 16 x 16 size."""
    rng = np.random.default_rng(11)
    Ms = rng.normal(size=(6, 16, 16)) * np.array([1e-3, 0.05, 0.3, 1.0, 4.0, 20.0])[:, None, None]
    assert "lapack_dgetrf" in jax.jit(expm).lower(Ms[0]).as_text().lower()
    for text in (jax.jit(jax.vmap(expm)).lower(Ms).as_text(),
                 jax.jit(jax.jacfwd(expm)).lower(Ms[0]).as_text(),
                 jax.jit(jax.grad(lambda M: jnp.sum(expm(M)))).lower(Ms[0]).as_text()):
        assert "lapack" not in text.lower()
    batched = np.asarray(_vexpm(Ms))
    for M, b in zip(Ms, batched):
        e = np.asarray(expm(M))
        ref = sl.expm(M)
        assert np.linalg.norm(e - ref) <= 1e-12 * np.linalg.norm(ref)
        assert np.linalg.norm(e - b) <= 1e-12 * np.linalg.norm(ref)
