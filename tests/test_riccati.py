"""Riccati, Stein/Lyapunov and Gauss-Jordan solvers against scipy / numpy / finite differences."""
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

from mpnc_jax.linalg import (
    gj_inv,
    gj_solve,
    solve_care,
    solve_care_certified,
    solve_dare,
    solve_dare_certified,
    solve_lyapunov,
    solve_stein,
    spectral_radius,
)

N_PER_CLASS = 60  # systems per class and size: 8 DARE + 8 CARE batches -> 960 scipy references


# ----------------------------------------------------------------------------- generators


def _spd(rng, k, cond=10.0):
    U, _ = np.linalg.qr(rng.normal(size=(k, k)))
    d = np.exp(rng.uniform(0.0, np.log(cond), size=k))
    return (U * d) @ U.T


def _qr_pair(rng, n, m):
    return _spd(rng, n), _spd(rng, m)


def dare_system(kind, rng, n, m):
    """One stabilizable + detectable (A, B, Q, R) of the given class (numpy)."""
    if kind == "random":  # rho(A) in 0.8..1.3
        A = rng.normal(size=(n, n))
        A *= rng.uniform(0.8, 1.3) / np.max(np.abs(np.linalg.eigvals(A)))
        B = rng.normal(size=(n, m))
        Q, R = _qr_pair(rng, n, m)
    elif kind == "c2d":  # continuous plant, ZOH dt = 0.01: closed-loop rho ~ 0.99
        Ac = rng.normal(size=(n, n))
        Bc = rng.normal(size=(n, m))
        M = np.zeros((n + m, n + m))
        M[:n, :n], M[:n, n:] = Ac, Bc
        E = sl.expm(0.01 * M)
        A, B = E[:n, :n], E[:n, n:]
        Q, R = _qr_pair(rng, n, m)
    elif kind == "lowrankQ":  # Q = C'C with 2 outputs
        A = rng.normal(size=(n, n))
        A *= rng.uniform(0.8, 1.3) / np.max(np.abs(np.linalg.eigvals(A)))
        B = rng.normal(size=(n, m))
        C = rng.normal(size=(min(2, n), n))
        Q, R = C.T @ C, _spd(rng, m)
    elif kind == "illcond":
        # State scaling 1e+-1, cond(Q) 1e4, cond(R) 1e3 times 1e+-3: cond(P) up to
        # ~1e7. (With scaling 1e+-2, cond(P) ~1e9 and two Newton-refined scipy
        # references already disagree by ~1e-9, so 1e-9 is not testable there.)
        A = rng.normal(size=(n, n))
        A *= rng.uniform(0.8, 1.3) / np.max(np.abs(np.linalg.eigvals(A)))
        B = rng.normal(size=(n, m))
        Q = _spd(rng, n, cond=1e4)
        R = _spd(rng, m, cond=1e3) * 10.0 ** rng.uniform(-3, 3)
        T = np.diag(10.0 ** rng.uniform(-1, 1, size=n))
        Ti = np.linalg.inv(T)
        A, B, Q = T @ A @ Ti, T @ B, Ti.T @ Q @ Ti
    else:
        raise ValueError(kind)
    return A, B, Q, R


def care_system(kind, rng, n, m):
    if kind == "random":
        A = rng.normal(size=(n, n)) + rng.uniform(-1.0, 1.0) * np.eye(n)
        B = rng.normal(size=(n, m))
        Q, R = _qr_pair(rng, n, m)
    elif kind == "stiff":  # eigenvalues spread 1e-2..1e2
        V = rng.normal(size=(n, n))
        lam = -np.sign(rng.normal(size=n)) * 10.0 ** rng.uniform(-2, 2, size=n)
        A = V @ np.diag(lam) @ np.linalg.inv(V)
        B = rng.normal(size=(n, m))
        Q, R = _qr_pair(rng, n, m)
    elif kind == "lowrankQ":
        A = rng.normal(size=(n, n))
        B = rng.normal(size=(n, m))
        C = rng.normal(size=(min(2, n), n))
        Q, R = C.T @ C, _spd(rng, m)
    elif kind == "illcond":
        A = rng.normal(size=(n, n))
        B = rng.normal(size=(n, m))
        Q = _spd(rng, n, cond=1e4)
        R = _spd(rng, m, cond=1e3) * 10.0 ** rng.uniform(-2, 2)
        T = np.diag(10.0 ** rng.uniform(-1, 1, size=n))
        Ti = np.linalg.inv(T)
        A, B, Q = T @ A @ Ti, T @ B, Ti.T @ Q @ Ti
    else:
        raise ValueError(kind)
    return A, B, Q, R


def batch(gen, kind, seed, n, m, count=N_PER_CLASS):
    rng = np.random.default_rng(seed)
    systems = [gen(kind, rng, n, m) for _ in range(count)]
    return tuple(np.stack(x) for x in zip(*systems))


_vdare = jax.jit(jax.vmap(solve_dare_certified))
_vcare = jax.jit(jax.vmap(solve_care_certified))

SIZES = [(12, 4), (4, 2)]  # few shapes: each one is a compile


def _scipy_dare(A, B, Q, R, newton_steps=2):
    """scipy's DARE, then Newton-Hewer steps (scipy Stein solves) as the reference.

    On the c2d class scipy's Schur solution alone has residuals up to ~1e-10
    and differs from its own Newton-refined value by up to ~1e-9, while the
    refined values of scipy and of SDA agree to ~1e-12: compare against the
    refined reference so the test measures our error, not scipy's.
    """
    P = sl.solve_discrete_are(A, B, Q, R)
    for _ in range(newton_steps):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        Ac = A - B @ K
        P = sl.solve_discrete_lyapunov(Ac.T, Q + K.T @ R @ K)
        P = 0.5 * (P + P.T)
    return P


def _scipy_care(A, B, Q, R, newton_steps=2):
    """scipy's CARE, then Newton-Kleinman steps (scipy Lyapunov solves); see _scipy_dare."""
    P = sl.solve_continuous_are(A, B, Q, R)
    for _ in range(newton_steps):
        K = np.linalg.solve(R, B.T @ P)
        Ac = A - B @ K
        P = sl.solve_continuous_lyapunov(Ac.T, -(Q + K.T @ R @ K))
        P = 0.5 * (P + P.T)
    return P


def _relerr(P, Pref):
    return np.linalg.norm(P - Pref, axis=(-2, -1)) / np.linalg.norm(Pref, axis=(-2, -1))


def _dare_relres(A, B, Q, R, P):
    """Normwise backward-error residual: ||res|| / sum of the terms' norms (numpy)."""
    S = R + B.T @ P @ B
    terms = [A.T @ P @ A, -P, -A.T @ P @ B @ np.linalg.solve(S, B.T @ P @ A), Q]
    return np.linalg.norm(sum(terms)) / sum(np.linalg.norm(t) for t in terms)


def _care_relres(A, B, Q, R, P):
    terms = [A.T @ P, P @ A, -P @ B @ np.linalg.solve(R, B.T @ P), Q]
    return np.linalg.norm(sum(terms)) / sum(np.linalg.norm(t) for t in terms)


# ----------------------------------------------------------------------------- DARE vs scipy


@pytest.mark.parametrize("n,m", SIZES)
@pytest.mark.parametrize("kind", ["random", "c2d", "lowrankQ", "illcond"])
def test_dare_matches_scipy(kind, n, m):
    A, B, Q, R = batch(dare_system, kind, 1000 + n, n, m)
    sol = _vdare(A, B, Q, R)
    P = np.asarray(sol.P)
    K = np.asarray(sol.K)
    assert np.all(np.asarray(sol.ok)), f"{np.sum(~np.asarray(sol.ok))} not certified"
    Pref = np.stack([_scipy_dare(*s) for s in zip(A, B, Q, R)])
    err = _relerr(P, Pref)
    assert err.max() <= 1e-9, f"max relative error {err.max():.3g}"
    for i in range(len(A)):
        # Independent residual (numpy) and closed-loop stability by eigenvalues.
        assert _dare_relres(A[i], B[i], Q[i], R[i], P[i]) < 1e-12
        Kref = np.linalg.solve(R[i] + B[i].T @ P[i] @ B[i], B[i].T @ P[i] @ A[i])
        np.testing.assert_allclose(K[i], Kref, rtol=1e-8, atol=1e-10 * np.abs(Kref).max())
        rho = np.max(np.abs(np.linalg.eigvals(A[i] - B[i] @ K[i])))
        assert rho < 1.0
        assert abs(float(sol.spectral_radius[i]) - rho) < 1e-8
    assert np.all(np.asarray(sol.iterations) < 60)
    assert np.all(np.asarray(sol.residual) < 1e-12)


@pytest.mark.parametrize("n,m", SIZES)
@pytest.mark.parametrize("kind", ["random", "stiff", "lowrankQ", "illcond"])
def test_care_matches_scipy(kind, n, m):
    A, B, Q, R = batch(care_system, kind, 2000 + n, n, m)
    sol = _vcare(A, B, Q, R)
    P = np.asarray(sol.P)
    K = np.asarray(sol.K)
    assert np.all(np.asarray(sol.ok)), f"{np.sum(~np.asarray(sol.ok))} not certified"
    Pref = np.stack([_scipy_care(*s) for s in zip(A, B, Q, R)])
    err = _relerr(P, Pref)
    assert err.max() <= 1e-9, f"max relative error {err.max():.3g}"
    for i in range(len(A)):
        assert _care_relres(A[i], B[i], Q[i], R[i], P[i]) < 1e-12
        np.testing.assert_allclose(K[i], np.linalg.solve(R[i], B[i].T @ P[i]),
                                   rtol=1e-8, atol=1e-10 * np.abs(K[i]).max())
        assert np.max(np.linalg.eigvals(A[i] - B[i] @ K[i]).real) < 0.0


def _numpy_sda(A, B, Q, R, iters=30):
    """Plain SDA in numpy (LAPACK solves): the relative increments ``d_k`` and the iterates."""
    n = A.shape[0]
    Ak, Gk, Hk = A, B @ np.linalg.solve(R, B.T), Q
    d, Hs = [], []
    for _ in range(iters):
        Sol = np.linalg.solve(np.eye(n) + Gk @ Hk, np.concatenate([Ak, Gk], axis=1))
        WA, WG = Sol[:, :n], Sol[:, n:]
        D = Ak.T @ Hk @ WA
        D = 0.5 * (D + D.T)
        Gk = Gk + Ak @ WG @ Ak.T
        Gk, Hk, Ak = 0.5 * (Gk + Gk.T), Hk + D, Ak @ WA
        d.append(np.linalg.norm(D) / np.linalg.norm(Hk))
        Hs.append(Hk)
    return np.array(d), Hs


def test_doubling_stops_one_iteration_early_where_quadratic_convergence_predicts_tol():
    """The stopping test (``convergence.doubling_converged``): besides ``d_k <= tol``, it
    stops where ``d_k <= sqrt(tol)`` and ``d_k^3 / d_k-1^2 <= tol``. Against a plain numpy
    doubling run far past convergence: the solver stops no later than the plain rule, on
    these classes one iteration earlier on most systems, and stopping there loses nothing:
    the numpy iterate after that many iterations is within 10 tol of the fully converged
    one (the truncation error), and the solver's P has an independent residual at
    round-off and equals the converged iterate within 1e-10 relative (round-off times
    cond(P), up to ~1e7 in the illcond class: observed up to 4e-13 there, ~1e-15 on c2d)."""
    from mpnc_jax.linalg.convergence import doubling_converged

    tol = 1e-14
    # the rule itself, on increments the helicopter's flight DAREs and the c2d class show
    assert bool(doubling_converged(2.2e-8, 1.0, 3.8e-4, tol))       # next ~7e-17: stop
    assert not bool(doubling_converged(2.3e-6, 1.0, 3.7e-3, tol))   # next ~9e-13: go on
    assert not bool(doubling_converged(2.0e-7, 1.0, 1.0, tol))      # d > sqrt(tol): go on
    assert not bool(doubling_converged(1e-9, 1.0, 0.0, tol))        # one increment: no prediction
    assert bool(doubling_converged(1e-15, 1.0, 0.0, tol))           # the plain rule
    saved = []
    for kind, n, m in (("c2d", 12, 4), ("random", 12, 4), ("c2d", 4, 2), ("illcond", 4, 2)):
        A, B, Q, R = batch(dare_system, kind, 3000 + n, n, m, count=12)
        sol = _vdare(A, B, Q, R)
        assert np.all(np.asarray(sol.ok)), kind
        for i in range(len(A)):
            d, Hs = _numpy_sda(A[i], B[i], Q[i], R[i])
            plain = int(np.argmax(d <= tol)) + 1          # iterations the plain rule takes
            k = int(sol.iterations[i])
            assert k <= plain, (kind, i, k, plain)
            saved.append(plain - k)
            assert _relerr(Hs[k - 1], Hs[-1]) <= 10 * tol, (kind, i, k, _relerr(Hs[k - 1], Hs[-1]))
            P = np.asarray(sol.P[i])
            assert _dare_relres(A[i], B[i], Q[i], R[i], P) < 1e-14, (kind, i)
            assert _relerr(P, Hs[-1]) < 1e-10, (kind, i, _relerr(P, Hs[-1]))
    assert np.mean(np.asarray(saved) == 1) >= 0.75, saved


def test_single_eager_call_matches_vmapped_batch():
    A, B, Q, R = batch(dare_system, "c2d", 7, 4, 2)
    bsol = _vdare(A, B, Q, R)
    # The batched program is fused differently from the single one: agreement
    # to round-off amplified by cond(P) (~1e-12 relative), not bit equality.
    for i in range(4):
        s = solve_dare_certified(A[i], B[i], Q[i], R[i])
        np.testing.assert_allclose(s.P, bsol.P[i], rtol=1e-10, atol=0)
        np.testing.assert_allclose(s.K, bsol.K[i], rtol=1e-10, atol=1e-12)
        assert bool(s.ok) and int(s.iterations) == int(bsol.iterations[i])
    A, B, Q, R = batch(care_system, "random", 8, 4, 2)
    bsol = _vcare(A, B, Q, R)
    for i in range(3):
        np.testing.assert_allclose(solve_care(A[i], B[i], Q[i], R[i]), bsol.P[i], rtol=1e-10)


def test_no_recompilation():
    traces = []

    def f(A, B, Q, R):
        traces.append(1)
        return solve_dare(A, B, Q, R)

    jf = jax.jit(f)
    A, B, Q, R = batch(dare_system, "random", 9, 4, 2, count=3)
    for i in range(3):
        jf(A[i], B[i], Q[i], R[i]).block_until_ready()
    assert len(traces) == 1
    assert jf._cache_size() == 1
    # The module-level vmapped solver: same shapes, new values, no new compile.
    before = _vdare._cache_size()
    A, B, Q, R = batch(dare_system, "random", 10, 12, 4)
    _vdare(A, B, Q, R)
    assert _vdare._cache_size() == before or before == 0


def test_float32_runs_and_is_close():
    A, B, Q, R = batch(dare_system, "random", 11, 4, 2, count=1)
    args = [jnp.asarray(x[0], jnp.float32) for x in (A, B, Q, R)]
    sol = solve_dare_certified(*args)
    assert sol.P.dtype == jnp.float32
    assert bool(sol.ok)
    Pref = sl.solve_discrete_are(A[0], B[0], Q[0], R[0])
    assert _relerr(np.asarray(sol.P, np.float64), Pref) < 1e-4


# ----------------------------------------------------------------------------- gradients


def _fd_loss_dare(A, B, Q, R, W, V):
    P = sl.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return np.sum(W * P) + np.sum(V * K)


def _fd_loss_care(A, B, Q, R, W, V):
    P = sl.solve_continuous_are(A, B, Q, R)
    K = np.linalg.solve(R, B.T @ P)
    return np.sum(W * P) + np.sum(V * K)


def _sym(X):
    return 0.5 * (X + X.T)


@pytest.mark.parametrize("eq", ["dare", "care"])
def test_gradients_match_central_differences(eq):
    rng = np.random.default_rng(123)
    solve = solve_dare_certified if eq == "dare" else solve_care_certified
    fd_loss = _fd_loss_dare if eq == "dare" else _fd_loss_care
    gen = dare_system if eq == "dare" else care_system
    kinds = ["random", "c2d", "lowrankQ"] if eq == "dare" else ["random", "stiff", "lowrankQ"]
    n, m = 4, 2

    def loss(A, B, Q, R, W, V):
        s = solve(A, B, Q, R)
        return jnp.sum(W * s.P) + jnp.sum(V * s.K)

    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))
    errs = []
    for i in range(9):
        A, B, Q, R = gen(kinds[i % 3], rng, n, m)
        W, V = rng.normal(size=(n, n)), rng.normal(size=(m, n))
        gA, gB, gQ, gR = (np.asarray(g) for g in grad(A, B, Q, R, W, V))
        dA, dB = rng.normal(size=A.shape), rng.normal(size=B.shape)
        dQ, dR = _sym(rng.normal(size=Q.shape)), _sym(rng.normal(size=R.shape))
        h = 1e-6
        fp = fd_loss(A + h * dA, B + h * dB, Q + h * dQ, R + h * dR, W, V)
        fm = fd_loss(A - h * dA, B - h * dB, Q - h * dQ, R - h * dR, W, V)
        fd = (fp - fm) / (2 * h)
        ad = np.sum(gA * dA) + np.sum(gB * dB) + np.sum(gQ * dQ) + np.sum(gR * dR)
        errs.append(abs(ad - fd) / max(abs(fd), 1e-8))
    # FD with h = 1e-6 on scipy solves is accurate to ~1e-8 relative (riccati.md 3.2).
    assert max(errs) < 1e-6, errs


def test_gradient_of_vmapped_batch_equals_per_item():
    A, B, Q, R = batch(dare_system, "c2d", 12, 4, 2, count=3)

    def loss(A, B, Q, R):
        return jnp.sum(solve_dare(A, B, Q, R) ** 2)

    g_batch = jax.jit(jax.vmap(jax.grad(loss)))(A, B, Q, R)
    g_one = jax.jit(jax.grad(loss))
    for i in range(3):
        np.testing.assert_allclose(g_one(A[i], B[i], Q[i], R[i]), g_batch[i], rtol=1e-10)


def test_large_vmapped_batch_runs_in_chunks_and_matches_scipy():
    """Batches above RiccatiOptions.cpu_chunk take the lax.map-over-chunks rule (padding
    path: 150 = 2 x 64 + 22); results match scipy and the per-item solve, shared
    (unbatched) Q and R broadcast, and the batched gradient equals the per-item one."""
    from mpnc_jax.linalg import DEFAULT_OPTIONS

    assert DEFAULT_OPTIONS.cpu_chunk is not None and 150 > DEFAULT_OPTIONS.cpu_chunk
    A, B, Q, R = batch(dare_system, "c2d", 21, 3, 1, count=150)
    sol = _vdare(A, B, Q, R)
    assert bool(np.all(sol.ok))
    for i in (0, 63, 64, 127, 128, 149):
        np.testing.assert_allclose(sol.P[i], _scipy_dare(A[i], B[i], Q[i], R[i]), rtol=1e-9)
    if jax.default_backend() == "cpu":
        jaxpr = str(jax.make_jaxpr(jax.vmap(solve_dare))(A, B, Q, R))
        assert "scan" in jaxpr   # the chunk loop (lax.map)
    shared = jax.jit(jax.vmap(solve_dare, in_axes=(0, 0, None, None)))(A, B, Q[0], R[0])
    for i in (5, 140):
        np.testing.assert_allclose(shared[i], solve_dare(A[i], B[i], Q[0], R[0]), rtol=1e-10)

    def loss(A, B, Q, R):
        return jnp.sum(solve_dare(A, B, Q, R) ** 2)

    g_batch = jax.jit(jax.vmap(jax.grad(loss)))(A, B, Q, R)
    g_one = jax.jit(jax.grad(loss))
    for i in (0, 100, 149):
        np.testing.assert_allclose(g_one(A[i], B[i], Q[i], R[i]), g_batch[i], rtol=1e-9)


def test_batch_matches_single_solves_within_documented_tolerance():
    """batching.py documents: a (chunked, unrolled) vmapped batch is not bit-identical to
    single solves, but agrees to normwise relative 1e-11 in P (and K) on these classes."""
    for kind, seed in (("c2d", 31), ("random", 32)):
        A, B, Q, R = batch(dare_system, kind, seed, 4, 2, count=150)
        bsol = _vdare(A, B, Q, R)
        single = jax.jit(solve_dare_certified)
        worst = 0.0
        for i in range(0, 150, 7):
            s = single(A[i], B[i], Q[i], R[i])
            assert bool(s.ok) and bool(bsol.ok[i])
            worst = max(worst, float(_relerr(np.asarray(bsol.P[i]), np.asarray(s.P))),
                        float(_relerr(np.asarray(bsol.K[i]), np.asarray(s.K))))
        assert worst <= 1e-11, worst


def test_unbatched_methods_match_the_elimination_and_stay_out_of_vmapped_programs():
    """Single solves use LAPACK LU with fused products (``RiccatiOptions.unbatched``,
    default ``"fused"``); vmapped ones never use LU. The default agrees with the looped
    pure-jnp elimination to round-off on the DARE and CARE classes (and in certificate and
    iteration count), n = 12 included; ``"unrolled"`` and ``"lu"`` too, checked on the
    n = 12 class only (the one size where all four differ; each method is a compile)."""
    from mpnc_jax.linalg import RiccatiOptions

    gj = RiccatiOptions(unbatched="looped")
    more = {k: RiccatiOptions(unbatched=k) for k in ("unrolled", "lu")}
    for solve, gen, kind, seed, n, m in ((solve_dare_certified, dare_system, "c2d", 41, 12, 4),
                                         (solve_dare_certified, dare_system, "random", 42, 4, 2),
                                         (solve_care_certified, care_system, "random", 43, 6, 2)):
        others = more if n == 12 else {}
        A, B, Q, R = batch(gen, kind, seed, n, m, count=6)
        default_fn = jax.jit(solve)
        gj_fn = jax.jit(lambda *a, solve=solve: solve(*a, options=gj))
        assert "lapack" in default_fn.lower(A[0], B[0], Q[0], R[0]).as_text().lower()
        assert "custom_call" not in gj_fn.lower(A[0], B[0], Q[0], R[0]).as_text()
        assert "lapack" not in jax.jit(jax.vmap(solve)).lower(A, B, Q, R).as_text().lower()
        # Forward mode vmaps the tangents: the unbatched primal may use LU, but no getrf is batched.
        P_of = lambda *a, solve=solve: solve(*a).P  # noqa: E731
        text = jax.jit(jax.jacfwd(P_of)).lower(A[0], B[0], Q[0], R[0]).as_text()
        batch_dims = re.findall(r'lapack_dgetrf_ffi[^\n]*?num_batch_dims = "(\d+)"', text)
        assert batch_dims and all(d == "0" for d in batch_dims), batch_dims
        text = jax.jit(jax.vmap(jax.jacfwd(P_of))).lower(A[:2], B[:2], Q[:2], R[:2]).as_text()
        assert "lapack" not in text.lower()
        fns = {"default": default_fn, **{k: jax.jit(lambda *a, solve=solve, o=o: solve(*a, options=o))
                                    for k, o in others.items()}}
        for i in range(6):
            b = gj_fn(A[i], B[i], Q[i], R[i])
            for a in (f(A[i], B[i], Q[i], R[i]) for f in fns.values()):
                assert bool(a.ok) and bool(b.ok) and int(a.iterations) == int(b.iterations)
                assert _relerr(np.asarray(a.P), np.asarray(b.P)) < 1e-11
                assert _relerr(np.asarray(a.K), np.asarray(b.K)) < 1e-11


def _region(text, i):
    """The text of the brace-delimited region whose ``{`` is at or after ``i``."""
    i = text.index("{", i)
    depth, j = 1, i + 1
    while depth:
        depth += {"{": 1, "}": -1}.get(text[j], 0)
        j += 1
    return text[i:j]


def _loops_with_lapack(text):
    """(loops, of which reach a LAPACK call) in a lowered module's text: the ``do`` region of
    every ``stablehlo.while``, a LAPACK call counted where the region holds one directly or
    through the functions it calls (``jnp.linalg.solve`` is a private function of its own)."""
    funcs = {m.group(1): _region(text, m.end()) for m in re.finditer(r"func\.func \w* ?@([\w.$-]+)\(", text)}
    memo = {}

    def reaches(region, seen=()):
        if "lapack" in region:
            return True
        for name in re.findall(r"call @([\w.$-]+)\(", region):
            if name not in memo and name not in seen:
                memo[name] = reaches(funcs.get(name, ""), seen + (name,))
            if memo.get(name):
                return True
        return False

    bodies = [_region(text, text.index("} do {", m.end()) + 4) for m in re.finditer(r"stablehlo\.while", text)]
    return len(bodies), sum(reaches(b) for b in bodies)


def test_unrolled_unbatched_solve_keeps_library_calls_out_of_the_doubling_loop():
    """``unbatched="unrolled"`` (the SDRE controller's flight setting): no while loop of a
    single certified DARE holds a LAPACK call, so XLA:CPU can compile the doubling iteration
    into one function; ``"fused"`` (the default) solves inside its doubling loop by LAPACK LU.
    Both agree to round-off (``test_unbatched_methods_match_the_elimination...``). Without the
    Newton fallback, as an SDRE design with definite weights solves (``SDRE.solve_options``):
    that loop, run only where the doubling breaks down, solves by LU in both."""
    from mpnc_jax.linalg import RiccatiOptions

    A, B, Q, R = batch(dare_system, "c2d", 45, 12, 4, count=1)
    text = {k: jax.jit(lambda *a, o=RiccatiOptions(unbatched=k, fallback_newton=0):
                       solve_dare_certified(*a, options=o).K)
            .lower(A[0], B[0], Q[0], R[0]).as_text() for k in ("fused", "unrolled")}
    loops, with_lapack = _loops_with_lapack(text["fused"])
    assert with_lapack >= 1, (loops, with_lapack)
    loops, with_lapack = _loops_with_lapack(text["unrolled"])
    assert loops >= 1 and with_lapack == 0, (loops, with_lapack)
    assert "lapack" in text["unrolled"]   # the one-off solves (gain, refinement, proof) stay LAPACK


def _dots(text):
    return text.count("stablehlo.dot_general")


def test_fused_products_only_in_small_unbatched_programs():
    """``unbatched="fused"`` writes the unbatched solve's products as multiply-reduce
    (at least 20 fewer ``dot_general`` than ``"lu"``: 45 here) for n <= FUSED_MAX only; a vmapped program and a
    larger n keep the library products (the same dot count as ``"lu"``)."""
    from mpnc_jax.linalg import RiccatiOptions
    from mpnc_jax.linalg.options import FUSED_MAX

    fused, lu = RiccatiOptions(unbatched="fused"), RiccatiOptions(unbatched="lu")
    for n, m in ((FUSED_MAX, 4), (FUSED_MAX + 1, 4)):
        A, B, Q, R = batch(dare_system, "c2d", 44, n, m, count=2)

        def lowered(o, vmapped):
            f = lambda *a: solve_dare_certified(*a, options=o).K  # noqa: E731
            args = (A, B, Q, R) if vmapped else (A[0], B[0], Q[0], R[0])
            return jax.jit(jax.vmap(f) if vmapped else f).lower(*args).as_text()

        single_f, single_l = _dots(lowered(fused, False)), _dots(lowered(lu, False))
        if n <= FUSED_MAX:
            # the doubling body, residual, gains, refinement and Lyapunov proof: > 20 product sites
            # (the unrolled spectral-radius squarings, dead code here, stay dots in both)
            assert single_f <= single_l - 20, (single_f, single_l)
        else:
            assert single_f == single_l, (single_f, single_l)
        assert _dots(lowered(fused, True)) == _dots(lowered(lu, True))


def test_small_matmul_fused_equals_the_product():
    from mpnc_jax.linalg.solve import FUSED, UNROLLED, small_matmul

    rng = np.random.default_rng(5)
    X, Y = rng.normal(size=(7, 5)), rng.normal(size=(5, 3))
    for method in (FUSED, UNROLLED, False, "lu"):
        np.testing.assert_allclose(np.asarray(small_matmul(jnp.asarray(X), jnp.asarray(Y), method)), X @ Y,
                                   rtol=1e-14, atol=1e-14)


def test_unknown_unbatched_method_is_refused():
    from mpnc_jax.linalg import RiccatiOptions

    with pytest.raises(ValueError, match="unbatched must be one of"):
        RiccatiOptions(unbatched="fast")


# ----------------------------------------------------------------------------- degenerate cases


def _uncontrollable(lam, n=4, m=2, seed=0):
    rng = np.random.default_rng(seed)
    A = np.diag(np.r_[lam, rng.uniform(-0.5, 0.5, n - 1)])
    A[1:, 1:] += 0.1 * rng.normal(size=(n - 1, n - 1))
    B = np.vstack([np.zeros((1, m)), rng.normal(size=(n - 1, m))])
    return A, B, np.eye(n), np.eye(m)


@pytest.mark.parametrize("lam", [1.2, 1.0, -1.0])
def test_uncontrollable_unstable_or_marginal_mode_is_flagged(lam):
    sol = solve_dare_certified(*_uncontrollable(lam))
    assert not bool(sol.ok)
    assert np.all(np.isnan(sol.P)) and np.all(np.isnan(sol.K))


def test_undetectable_unstable_mode_is_flagged():
    # Q = 0 with unstable A: SDA returns X = 0 (a non-stabilizing solution).
    A = np.diag([1.3, 0.5, -0.2])
    B = np.eye(3)[:, :2] + 0.1
    sol = solve_dare_certified(A, B, np.zeros((3, 3)), np.eye(2))
    assert not bool(sol.ok)
    assert float(sol.spectral_radius) > 1.0
    assert np.all(np.isnan(solve_dare(A, B, np.zeros((3, 3)), np.eye(2))))


def test_care_uncontrollable_unstable_mode_is_flagged():
    A = np.diag([0.7, -1.0, -2.0])
    B = np.array([[0.0], [1.0], [1.0]])
    sol = solve_care_certified(A, B, np.eye(3), np.eye(1))
    assert not bool(sol.ok)
    assert np.all(np.isnan(sol.P))


def test_masked_failure_has_finite_zero_gradient():
    A, B, Q, R = _uncontrollable(1.2)

    def loss(A, B):
        s = solve_dare_certified(A, B, Q, R)
        return jnp.sum(jnp.where(s.ok, s.P, 0.0)) + jnp.sum(jnp.where(s.ok, s.K, 0.0))

    gA, gB = jax.grad(loss, argnums=(0, 1))(A, B)
    assert np.all(gA == 0) and np.all(gB == 0)


def test_mixed_batch_flags_only_the_bad_item():
    A, B, Q, R = batch(dare_system, "random", 3, 4, 2)
    bad = _uncontrollable(1.2)
    for M, b in zip((A, B, Q, R), bad):
        M[5] = b
    sol = _vdare(A, B, Q, R)
    ok = np.asarray(sol.ok)
    assert not ok[5] and ok.sum() == len(ok) - 1
    np.testing.assert_allclose(sol.P[0], sl.solve_discrete_are(A[0], B[0], Q[0], R[0]), rtol=1e-10)


# ----------------------------------------------------------------------------- input validation


def _good(n=3, m=2):
    return dare_system("random", np.random.default_rng(0), n, m)


@pytest.mark.parametrize("solver", [solve_dare, solve_care, solve_dare_certified])
def test_value_errors(solver):
    A, B, Q, R = _good()
    with pytest.raises(ValueError, match="2-D"):
        solver(A[0], B, Q, R)
    with pytest.raises(ValueError, match="square"):
        solver(A[:, :2], B, Q, R)
    with pytest.raises(ValueError, match="Q must be"):
        solver(A, B, Q[:2, :2], R)
    with pytest.raises(ValueError, match="R must be"):
        solver(A, B, Q, np.eye(3))
    Qa = Q.copy()
    Qa[0, 1] += 0.1
    with pytest.raises(ValueError, match="symmetric"):
        solver(A, B, Qa, R)
    Ra = R.copy()
    Ra[0, 1] += 0.1
    with pytest.raises(ValueError, match="symmetric"):
        solver(A, B, Q, Ra)
    # -R is indefinite: the CARE needs R > 0, the DARE R >= 0 (singular R is solved).
    with pytest.raises(ValueError, match="positive (semi)?definite"):
        solver(A, B, Q, -R)
    An = A.copy()
    An[1, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        solver(An, B, Q, R)
    Bi = B.copy()
    Bi[0, 0] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        solver(A, Bi, Q, R)


def test_validation_skipped_under_jit():
    # Traced inputs: no ValueError; a non-PD R then simply fails the certificate or not.
    A, B, Q, R = _good()
    P = jax.jit(solve_dare)(A, B, Q, R)
    np.testing.assert_allclose(P, sl.solve_discrete_are(A, B, Q, R), rtol=1e-10)


def test_no_lapack_in_vmapped_programs():
    """The batched-LU deadlock cannot happen if no LAPACK custom call is lowered."""
    A, B, Q, R = batch(dare_system, "random", 1, 4, 2, count=2)
    for fn in (jax.vmap(solve_dare_certified), jax.vmap(solve_care_certified),
               jax.vmap(jax.grad(lambda *a: jnp.sum(solve_dare(*a)), argnums=(0, 1, 2, 3))),
               jax.vmap(jax.grad(lambda *a: jnp.sum(solve_care(*a)), argnums=(0, 1, 2, 3)))):
        text = jax.jit(fn).lower(A, B, Q, R).as_text()
        assert "lapack" not in text.lower()
        assert "custom_call" not in text


# ----------------------------------------------------------------------------- Stein / Lyapunov


def test_stein_and_lyapunov_match_scipy():
    rng = np.random.default_rng(5)
    for _ in range(10):
        n = 6
        A = rng.normal(size=(n, n))
        A *= 0.97 / np.max(np.abs(np.linalg.eigvals(A)))
        Q = rng.normal(size=(n, n))  # non-symmetric allowed
        X = solve_stein(A, Q)
        Xref = sl.solve_discrete_lyapunov(A, Q)
        np.testing.assert_allclose(X, Xref, rtol=1e-10, atol=1e-11 * np.abs(Xref).max())
        Ac = rng.normal(size=(n, n))
        Ac -= (np.max(np.linalg.eigvals(Ac).real) + rng.uniform(0.01, 1.0)) * np.eye(n)
        Y = solve_lyapunov(Ac, Q)
        Yref = sl.solve_continuous_lyapunov(Ac, -Q)
        np.testing.assert_allclose(Y, Yref, rtol=1e-9, atol=1e-10 * np.abs(Yref).max())


def test_stein_unstable_returns_nan():
    assert np.all(np.isnan(solve_stein(np.diag([1.1, 0.5]), np.eye(2))))
    assert np.all(np.isnan(solve_lyapunov(np.diag([0.1, -0.5]), np.eye(2))))


def test_stein_lyapunov_gradients_vs_fd():
    rng = np.random.default_rng(6)
    n = 4
    A = rng.normal(size=(n, n))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    Ac = A - 2.0 * np.eye(n)
    Q = rng.normal(size=(n, n))
    W = rng.normal(size=(n, n))
    dA, dQ = rng.normal(size=(n, n)), rng.normal(size=(n, n))
    h = 1e-6
    for jfn, ref, A0 in ((solve_stein, lambda a, q: sl.solve_discrete_lyapunov(a, q), A),
                         (solve_lyapunov, lambda a, q: sl.solve_continuous_lyapunov(a, -q), Ac)):
        gA, gQ = jax.grad(lambda a, q: jnp.sum(W * jfn(a, q)), argnums=(0, 1))(A0, Q)
        fd = (np.sum(W * ref(A0 + h * dA, Q + h * dQ)) - np.sum(W * ref(A0 - h * dA, Q - h * dQ))) / (2 * h)
        ad = np.sum(np.asarray(gA) * dA) + np.sum(np.asarray(gQ) * dQ)
        assert abs(ad - fd) < 1e-6 * abs(fd)


def test_spectral_radius_estimate():
    rng = np.random.default_rng(7)
    Ms = rng.normal(size=(200, 8, 8)) * rng.uniform(0.1, 2.0, size=(200, 1, 1))
    est = np.asarray(jax.jit(jax.vmap(spectral_radius))(Ms))
    ref = np.max(np.abs(np.linalg.eigvals(Ms)), axis=-1)
    assert np.max(np.abs(est - ref) / ref) < 1e-9
    for sq in (31, 40, 41):   # the estimate normalizes before every second squaring: odd counts too
        est = np.asarray(jax.vmap(lambda M, sq=sq: spectral_radius(M, squarings=sq))(Ms[:20]))
        assert np.max(np.abs(est - ref[:20]) / ref[:20]) < 1e-8
    J = 0.999 * np.eye(6) + np.diag(np.ones(5), 1)  # non-normal Jordan block
    assert abs(float(spectral_radius(J)) - 0.999) < 1e-6
    assert float(spectral_radius(np.zeros((3, 3)))) == 0.0


def test_gelfand_bound_decides_as_the_estimate_and_stops_early():
    """The certificate's fallback (:func:`riccati._radius_below`) decides ``rho < threshold`` as
    the full estimate :func:`spectral_radius` does, away from a 1e-9 band around the threshold
    (round-off), proves nothing for radii above it, and stops after few squarings where rho is
    well below: a normal matrix of radius 0.5 in <= 3, a non-normal Jordan block of radius 0.9
    (transient growth) later, but before the cap."""
    from mpnc_jax.linalg.riccati import _radius_below

    rng = np.random.default_rng(8)
    Ms = rng.normal(size=(40, 7, 7)) * rng.uniform(0.1, 2.0, size=(40, 1, 1))
    ref = np.max(np.abs(np.linalg.eigvals(Ms)), axis=-1)
    below = jax.jit(jax.vmap(lambda M, t, sq: _radius_below(M, t, sq)[0], in_axes=(0, 0, None)), static_argnums=2)
    for sq in (31, 40, 41):
        est = np.asarray(jax.vmap(lambda M, sq=sq: spectral_radius(M, squarings=sq))(Ms))
        for f in (0.5, 0.999, 1.0 - 1e-6, 1.0 + 1e-6, 1.001, 2.0):
            thr = ref * f
            got = np.asarray(below(Ms, thr, sq))
            far = np.abs(est - thr) > 1e-9 * thr
            np.testing.assert_array_equal(got[far], (est < thr)[far], err_msg=f"squarings {sq}, threshold {f} rho")
            if f < 1.0:
                assert not got.any()                       # never "proven" for a radius above the threshold
    D = np.diag(rng.uniform(-0.5, 0.5, 6)); D[0, 0] = 0.5                      # normal, rho 0.5
    ok, k = _radius_below(D, 0.9, 40)
    assert bool(ok) and int(k) <= 3
    J = 0.9 * np.eye(6) + np.diag(np.ones(5), 1)                                # non-normal, rho 0.9
    ok, k = _radius_below(J, 0.95, 40)
    assert bool(ok) and 3 < int(k) < 40
    ok, k = _radius_below(J, 0.89, 40)
    assert not bool(ok) and int(k) == 40
    assert bool(_radius_below(np.zeros((3, 3)), 1e-3, 40)[0])
    assert not bool(_radius_below(np.full((3, 3), np.nan), 2.0, 40)[0])


def _lyapunov_cases(n=6, count=60, seed=9):
    """Closed loops Ac with spectral radii from 0.3 to 1.3 and a symmetric X: the Stein
    solution of Ac'XAc - X + I = 0 where Ac is stable (so X - Ac'XAc = I), else a random
    positive definite X."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        M = rng.normal(size=(n, n))
        if i % 3 == 0:                       # non-normal: a scaled Jordan-like block on top
            M = M + 3.0 * np.diag(np.ones(n - 1), 1)
        rho = np.linspace(0.3, 1.3, count)[i]
        Ac = M * rho / np.max(np.abs(np.linalg.eigvals(M)))
        if rho < 1.0:
            X = sl.solve_discrete_lyapunov(Ac.T, np.eye(n))
        else:
            L = rng.normal(size=(n, n))
            X = L @ L.T + np.eye(n)
        out.append((Ac, 0.5 * (X + X.T), np.max(np.abs(np.linalg.eigvals(Ac)))))
    return out


@pytest.mark.parametrize("method", ["lu", True, False])
def test_lyapunov_proof_is_sound_and_proves_well_margined_loops(method):
    """The DARE certificate's stability proof (X > 0 and X - Ac'XAc - delta X > 0, with room
    for round-off) never passes where rho(Ac) >= 1 - margin (checked against eigenvalues),
    and it passes where the margin is ample and X - Ac'XAc is the identity. All three
    factorizations (LAPACK Cholesky, unrolled and looped elimination) agree."""
    from mpnc_jax.linalg.riccati import _exceeds, _lyapunov_proves

    rng = np.random.default_rng(3)
    exceeds = jax.jit(lambda M, tau: _exceeds(M, tau, method))
    for _ in range(40):                      # the factorization's test against eigenvalues
        G = rng.normal(size=(6, 6))
        M = G @ G.T + rng.uniform(-3.0, 3.0) * np.eye(6)
        lam = np.linalg.eigvalsh(M)
        assert bool(exceeds(M, 0.0)) == bool(lam[0] > 0)
        assert bool(exceeds(M, lam[0] - 1e-6)) and not bool(exceeds(M, lam[0] + 1e-6))
    margin = float(np.sqrt(np.finfo(float).eps))
    proves = jax.jit(lambda Ac, X: _lyapunov_proves(Ac, X, margin, method))
    n_proved = 0
    for Ac, X, rho in _lyapunov_cases():
        p = bool(proves(Ac, X))
        if rho >= 1.0 - margin:
            assert not p, rho
        if rho <= 0.95:
            assert p, rho
        n_proved += p
    assert n_proved >= 35
    # Right at the margin: rho = 1 - margin / 2 is inside the unit circle but not by the margin.
    Ac = np.diag([1.0 - margin / 2, 0.5, -0.3])
    X = sl.solve_discrete_lyapunov(Ac.T, np.eye(3))
    assert not bool(proves(Ac, X))
    assert bool(proves(np.diag([1.0 - 4 * margin, 0.5, -0.3]), sl.solve_discrete_lyapunov(
        np.diag([1.0 - 4 * margin, 0.5, -0.3]), np.eye(3))))
    # A semidefinite or indefinite X proves nothing; neither does a non-finite one.
    assert not bool(proves(np.diag([0.5, 0.1, 0.2]), np.diag([1.0, 0.0, 1.0])))
    assert not bool(proves(np.diag([0.5, 0.1, 0.2]), np.diag([1.0, -1.0, 1.0])))
    assert not bool(proves(np.diag([0.5, 0.1, 0.2]), np.diag([1.0, np.nan, 1.0])))


def test_certificate_uses_the_estimate_where_the_proof_fails():
    """Where the Lyapunov proof cannot pass (Q = 0: X = 0, or Q + K'RK singular) the
    certificate falls back to the spectral-radius estimate, single and batched alike."""
    from mpnc_jax.linalg.riccati import _lyapunov_proves

    margin = float(np.sqrt(np.finfo(float).eps))
    A = np.diag([0.9, 0.5, -0.2])
    B = np.eye(3)[:, :2] + 0.1
    sol = solve_dare_certified(A, B, np.zeros((3, 3)), np.eye(2))      # X = 0, K = 0, stable A
    assert bool(sol.ok) and np.all(np.asarray(sol.P) == 0.0) and np.all(np.asarray(sol.K) == 0.0)
    assert not bool(_lyapunov_proves(jnp.asarray(A), jnp.asarray(sol.P), margin, "lu"))
    # Low-rank Q: the proof fails on some items; each item is still certified as scipy solves it.
    A4, B4, Q4, R4 = batch(dare_system, "lowrankQ", 11, 5, 2, count=12)
    A4[0], B4[0], Q4[0], R4[0] = np.pad(A, ((0, 2), (0, 2))) + np.diag([0, 0, 0, 0.3, 0.1]), \
        np.pad(B, ((0, 2), (0, 0))), np.zeros((5, 5)), np.eye(2)
    batched = _vdare(A4, B4, Q4, R4)
    proofs = []
    for i in range(len(A4)):
        single = solve_dare_certified(A4[i], B4[i], Q4[i], R4[i])
        assert bool(single.ok) == bool(batched.ok[i]), i
        if bool(single.ok):
            Ac = A4[i] - B4[i] @ np.asarray(single.K)
            assert np.max(np.abs(np.linalg.eigvals(Ac))) < 1.0 - margin
            proofs.append(bool(_lyapunov_proves(jnp.asarray(Ac), single.P, margin, "lu")))
            np.testing.assert_allclose(single.P, sl.solve_discrete_are(A4[i], B4[i], Q4[i], R4[i]),
                                       rtol=1e-8, atol=1e-10)
    assert not all(proofs), "no item exercised the estimate"


def test_care_certificate_proves_stability_on_the_cayley_image():
    """The CARE certificate's proof: with X from scipy (an independent solve), the balanced
    Cayley image C of the closed loop has X as Lyapunov function,
    X - C'XC = 2g (Ac - gI)^-T (Q + K'RK) (Ac - gI)^-1, and the proof passes on every
    definite-weight item of the random and stiff classes, single and batched; where Q = 0
    (X = 0) it proves nothing and the estimate certifies, as scipy solves it."""
    from mpnc_jax.linalg.lyapunov import balanced_gamma
    from mpnc_jax.linalg.riccati import _cayley, _lyapunov_proves

    margin = float(np.sqrt(np.finfo(float).eps))
    cayley = jax.jit(lambda Ac: _cayley(Ac, "lu"))
    proves = jax.jit(lambda C, X: _lyapunov_proves(C, X, margin, "lu"))
    for kind, seed in (("random", 31), ("stiff", 32)):
        A, B, Q, R = batch(care_system, kind, seed, 6, 2, count=8)
        batched = _vcare(A, B, Q, R)
        for i in range(len(A)):
            X = sl.solve_continuous_are(A[i], B[i], Q[i], R[i])
            K = np.linalg.solve(R[i], B[i].T @ X)
            Ac = A[i] - B[i] @ K
            g = float(balanced_gamma(jnp.asarray(Ac)))
            C = np.asarray(cayley(jnp.asarray(Ac)))
            np.testing.assert_allclose(C, np.linalg.solve(Ac - g * np.eye(6), Ac + g * np.eye(6)), rtol=1e-9, atol=1e-12)
            Mi = np.linalg.inv(Ac - g * np.eye(6))
            np.testing.assert_allclose(X - C.T @ X @ C, 2 * g * Mi.T @ (Q[i] + K.T @ R[i] @ K) @ Mi,
                                       rtol=1e-7, atol=1e-9 * np.linalg.norm(X))
            assert np.max(np.abs(np.linalg.eigvals(C))) < 1.0 - margin
            assert bool(proves(C, X)), (kind, i)
            single = solve_care_certified(A[i], B[i], Q[i], R[i])
            assert bool(single.ok) and bool(batched.ok[i]), (kind, i)
    # Q = 0 with a stable A: X = 0, K = 0; the proof fails, the estimate certifies.
    A0 = np.diag([-1.0, -0.5, -2.0]) + np.diag([0.3, 0.2], 1)
    B0 = np.eye(3)[:, :2] + 0.1
    assert not bool(proves(cayley(jnp.asarray(A0)), np.zeros((3, 3))))
    for sol in (solve_care_certified(A0, B0, np.zeros((3, 3)), np.eye(2)),
                jax.tree.map(lambda a: a[1], _vcare(np.stack([A0 - 0.1 * np.eye(3), A0]), np.stack([B0, B0]),
                                                    np.stack([np.eye(3), np.zeros((3, 3))]),
                                                    np.stack([np.eye(2), np.eye(2)])))):
        assert bool(sol.ok)
        np.testing.assert_allclose(sol.P, np.zeros((3, 3)), atol=1e-12)


@pytest.mark.parametrize("care", [False, True], ids=["dare", "care"])
def test_programs_that_do_not_read_the_estimate_leave_it_out(care):
    """The unrolled spectral-radius estimate is only reported: a program that uses P or K
    (the SDRE, the flights, ``lqr``) compiles without its ~40 squarings (XLA's dead-code
    pass), and its certificate is the Lyapunov proof. For the CARE this holds since the
    proof judges its Cayley image (before, its certificate read the estimate)."""
    n, m = 6, 2
    A, B, Q, R = _good(n, m)
    solve = solve_care_certified if care else solve_dare_certified
    if care:
        A = A - 1.5 * np.eye(n)

    def flops(f):
        ca = jax.jit(f).lower(A, B, Q, R).compile().cost_analysis()
        return float((ca[0] if isinstance(ca, (list, tuple)) else ca)["flops"])

    without = flops(lambda *a: solve(*a).K)
    with_rho = flops(lambda *a: (lambda s: (s.K, s.spectral_radius))(solve(*a)))
    squarings = 40 * 2 * n ** 3
    assert with_rho - without > 0.5 * squarings, (without, with_rho)


# ----------------------------------------------------------------------------- Gauss-Jordan


def test_gj_solve_matches_numpy_and_vmaps():
    rng = np.random.default_rng(8)
    A = rng.normal(size=(50, 8, 8))
    B = rng.normal(size=(50, 8, 5))
    X = jax.jit(jax.vmap(gj_solve))(A, B)
    np.testing.assert_allclose(X, np.linalg.solve(A, B), rtol=1e-9, atol=1e-11)
    x = gj_solve(A[0], B[0, :, 0])
    assert x.shape == (8,)
    np.testing.assert_allclose(x, np.linalg.solve(A[0], B[0, :, 0]), rtol=1e-10)
    np.testing.assert_allclose(gj_inv(A[1]) @ A[1], np.eye(8), atol=1e-12)
    # Needs pivoting: zero leading entry.
    P = np.array([[0.0, 1.0], [1.0, 0.0]])
    np.testing.assert_allclose(gj_solve(P, np.array([2.0, 3.0])), [3.0, 2.0])
    # Both code paths (loop: the default; unrolled: explicit, static argument).
    ref = np.linalg.solve(A[2], B[2])
    for unroll in (True, False):
        np.testing.assert_allclose(gj_solve(A[2], B[2], unroll=unroll), ref, rtol=1e-9, atol=1e-11)

    def has_loop(**kw):
        # A fresh lambda each time: make_jaxpr caches traces per function object.
        text = str(jax.make_jaxpr(lambda a, b: gj_solve(a, b, **kw))(A[2], B[2]))
        return re.search(r"\b(scan|while)\[", text) is not None

    assert has_loop()
    assert has_loop(unroll=False)
    assert not has_loop(unroll=True)
    A40 = rng.normal(size=(40, 40))
    b40 = rng.normal(size=(40, 2))
    np.testing.assert_allclose(gj_solve(A40, b40, unroll=True), np.linalg.solve(A40, b40), rtol=1e-8, atol=1e-10)
    assert not np.all(np.isfinite(gj_solve(np.zeros((2, 2)), np.ones(2))))
    with pytest.raises(ValueError):
        gj_solve(np.ones((2, 3)), np.ones(2))


def test_gj_solve_gradient_vs_fd():
    rng = np.random.default_rng(9)
    A = rng.normal(size=(5, 5))
    b = rng.normal(size=(5,))
    w = rng.normal(size=(5,))
    gA = jax.grad(lambda a: jnp.dot(w, gj_solve(a, b)))(A)
    # Analytic: d/dA w' A^-1 b = -A^-T w (A^-1 b)'
    np.testing.assert_allclose(gA, -np.outer(np.linalg.solve(A.T, w), np.linalg.solve(A, b)), rtol=1e-9)
