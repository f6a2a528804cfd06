"""Algebraic Riccati equations in pure JAX: SDA (DARE), SDA-C (CARE), certificates.

Equations (``'`` is transpose; all matrices real):

* DARE: ``A'PA - P - A'PB (R + B'PB)^-1 B'PA + Q = 0``,
  gain ``K = (R + B'PB)^-1 B'PA``, closed loop ``A - BK`` Schur stable.
* CARE: ``A'P + PA - PBR^-1B'P + Q = 0``, gain ``K = R^-1 B'P``, closed loop
  ``A - BK`` Hurwitz.

Gains follow python-control's convention ``u = -K x`` (ARCHITECTURE.md).

Algorithms (numerics in ``shared/reference/riccati.md``):

* DARE by the structure-preserving doubling algorithm (SDA; Chu, Fan, Lin,
  Wang 2004) in a ``lax.while_loop``: quadratic convergence, 7-20 iterations on
  realistic systems; relative tolerance 1e-14, at most 60 iterations.
* CARE by SDA-C (Chu, Fan, Lin 2005): a Cayley transform with shift
  ``gamma = ||H||_F / sqrt(2n)`` maps the CARE to a DARE-form doubling.
* Linear solves are ``gj_solve`` (pure ``jnp``), never LAPACK LU: vmapped
  programs with two batched ``getrf`` calls deadlock on a 2-thread CPU.
* Gradients by implicit differentiation (``jax.custom_vjp``). The backward pass
  solves one adjoint equation in the closed-loop matrix ``Ac = A - BK``:
  DARE: ``Y = Ac Y Ac' + G`` (Stein), ``Abar = 2 P Ac Y``, ``Bbar = -2 P Ac Y K'``;
  CARE: ``Ac Y + Y Ac' + G = 0`` (Lyapunov), ``Abar = 2 P Y``,
  ``Bbar = -2 P Y K'``; both ``Qbar = Y``, ``Rbar = K Y K'``, with
  ``G = (Pbar + Pbar')/2``. The loop itself is never differentiated.
  Being a ``custom_vjp``, the solvers support reverse mode (``grad``, ``vjp``,
  ``jacrev``) only: ``jvp``/``jacfwd``/``hessian`` through them raise a
  ``TypeError`` (a ``custom_jvp`` variant is not implemented yet).

Certificate (every solve carries one; ``ok`` is a boolean array):

    ok = converged (increment < tol within maxit)
         & residual < residual_tol        (normwise relative, see below)
         & spectral_radius < 1 - sqrt(eps)

``spectral_radius`` is ``rho(A - BK)`` for the DARE and ``rho`` of the Cayley
image ``(Ac - gI)^-1 (Ac + gI)`` for the CARE (``< 1`` iff ``Re eig(Ac) < 0``),
estimated eig-free by 40 normalized repeated squarings. The margin ``sqrt(eps)``
flags numerically marginal closed loops (e.g. an uncontrollable mode on the unit
circle) that would otherwise pass on round-off. ``residual`` is the Frobenius
norm of the Riccati residual divided by the sum of the norms of its terms (a
backward-error measure, independent of the scaling of P). Where ``ok`` is False,
``P`` and ``K`` are NaN: SDA (and scipy) can return a plausible non-stabilizing
"solution" in degenerate cases, and these functions never do.

Called eagerly with concrete arrays, malformed input raises ``ValueError``
(shapes, square, symmetric Q and R, R positive definite, finite entries);
under ``jit``/``vmap`` the checks are skipped (values are not known).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mpnc_jax.linalg.batching import cpu_chunked
from mpnc_jax.linalg.lyapunov import solve_lyapunov, solve_stein
from mpnc_jax.linalg.solve import gj_solve

__all__ = [
    "RiccatiSolution",
    "solve_dare",
    "solve_care",
    "solve_dare_certified",
    "solve_care_certified",
    "spectral_radius",
    "MAXITER",
]

#: Default maximum number of doubling iterations.
MAXITER = 60
#: Newton refinement steps after the doubling (one step takes the residual of
#: ill-conditioned problems from ~1e-10 to round-off, riccati.md 3.1).
NEWTON_STEPS = 1
_RHO_SQUARINGS = 40


class RiccatiSolution(NamedTuple):
    """Result of a certified Riccati solve (all fields are arrays; vmap adds a batch axis).

    Attributes:
      P: (n, n) stabilizing solution; NaN where ``ok`` is False.
      K: (m, n) optimal gain, ``u = -K x``; NaN where ``ok`` is False.
      residual: () normwise relative residual of the returned (unmasked) iterate.
      spectral_radius: () ``rho(A - BK)`` (DARE) or ``rho`` of its Cayley image (CARE).
      iterations: () int, doubling iterations taken.
      ok: () bool certificate.
    """

    P: jax.Array
    K: jax.Array
    residual: jax.Array
    spectral_radius: jax.Array
    iterations: jax.Array
    ok: jax.Array


# --------------------------------------------------------------------------- helpers


def _sym(X: jax.Array) -> jax.Array:
    return 0.5 * (X + X.T)


def _eps(dtype) -> float:
    return float(jnp.finfo(dtype).eps)


def _default_tol(dtype) -> float:
    return max(1e-14, 50.0 * _eps(dtype))


def _residual_tol(dtype) -> float:
    return float(np.sqrt(_eps(dtype)))


def spectral_radius(M: jax.Array, *, squarings: int = _RHO_SQUARINGS) -> jax.Array:
    """Eig-free estimate of the spectral radius ``rho(M)`` of an (n, n) matrix.

    Repeated normalized squaring: ``M <- (M / ||M||)^2`` while accumulating
    ``log ||M|| / 2^k``, so ``rho ~ ||M^(2^k)||^(1/2^k)``; error ~1e-12 for
    n = 12 in float64 (riccati.md 3.4). Not differentiated (stop_gradient).
    """
    M = lax.stop_gradient(jnp.asarray(M))
    tiny = jnp.finfo(M.dtype).tiny

    def body(k, c):
        M, logr = c
        nrm = jnp.linalg.norm(M)
        safe = jnp.maximum(nrm, tiny)
        logr = logr + jnp.log(safe) / (2.0 ** k)
        Mn = M / safe
        return Mn @ Mn, logr

    M, logr = lax.fori_loop(0, squarings, body, (M, jnp.zeros((), M.dtype)))
    logr = logr + jnp.log(jnp.maximum(jnp.linalg.norm(M), tiny)) / (2.0 ** squarings)
    return jnp.where(jnp.all(jnp.isfinite(M)), jnp.exp(logr), jnp.inf)


def _is_concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _prepare(name: str, A, B, Q, R) -> tuple[jax.Array, ...]:
    """Convert to one float dtype; eager validation with clear ValueErrors."""
    arrs = [jnp.asarray(x) for x in (A, B, Q, R)]
    for label, x in zip("ABQR", arrs):
        if x.ndim != 2:
            raise ValueError(
                f"{name}: {label} must be a 2-D matrix, got shape {x.shape} "
                "(use jax.vmap for batches)")
    A_, B_, Q_, R_ = arrs
    n, m = B_.shape
    if A_.shape != (n, n):
        raise ValueError(f"{name}: A must be square ({n}, {n}) to match B {B_.shape}, got {A_.shape}")
    if Q_.shape != (n, n):
        raise ValueError(f"{name}: Q must be ({n}, {n}), got {Q_.shape}")
    if R_.shape != (m, m):
        raise ValueError(f"{name}: R must be ({m}, {m}), got {R_.shape}")
    dtype = jnp.result_type(*arrs)
    if jnp.issubdtype(dtype, jnp.complexfloating):
        raise ValueError(f"{name}: complex matrices are not supported")
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    arrs = [x.astype(dtype) for x in arrs]
    if _is_concrete(*arrs):
        npa = [np.asarray(x, dtype=np.float64) for x in arrs]
        for label, x in zip("ABQR", npa):
            if not np.all(np.isfinite(x)):
                raise ValueError(f"{name}: {label} has non-finite entries")
        for label, x in (("Q", npa[2]), ("R", npa[3])):
            scale = max(np.max(np.abs(x)), np.finfo(np.float64).tiny)
            asym = np.max(np.abs(x - x.T))
            if asym > 100 * _eps(dtype) * scale:
                raise ValueError(f"{name}: {label} must be symmetric (max |{label} - {label}'| = {asym:.3g})")
        try:
            np.linalg.cholesky(0.5 * (npa[3] + npa[3].T))
        except np.linalg.LinAlgError:
            raise ValueError(f"{name}: R must be positive definite") from None
    return tuple(arrs)


# --------------------------------------------------------------------------- doubling


def _sda(A0, G0, H0, tol, maxiter):
    """Structure-preserving doubling: returns (H_inf, iterations, converged).

    ``A <- A W^-1 A``, ``G <- G + A W^-1 G A'``, ``H <- H + A' H W^-1 A`` with
    ``W = I + G H``; ``H -> X``. One (n, 2n) Gauss-Jordan solve per iteration.
    """
    n = A0.shape[0]
    eye = jnp.eye(n, dtype=A0.dtype)

    def cond(c):
        k, _, _, _, inc, nrm = c
        return (k < maxiter) & (inc > tol * nrm) & jnp.isfinite(inc)

    def body(c):
        k, Ak, Gk, Hk, _, _ = c
        W = eye + Gk @ Hk
        S = gj_solve(W, jnp.concatenate([Ak, Gk], axis=1))
        WA, WG = S[:, :n], S[:, n:]
        D = _sym(Ak.T @ Hk @ WA)
        Hn = Hk + D
        Gn = _sym(Gk + Ak @ WG @ Ak.T)
        An = Ak @ WA
        return k + 1, An, Gn, Hn, jnp.linalg.norm(D), jnp.linalg.norm(Hn)

    big = jnp.asarray(jnp.finfo(A0.dtype).max, A0.dtype)
    init = (jnp.asarray(0, jnp.int32), A0, G0, H0, big, jnp.linalg.norm(H0))
    k, _, _, H, inc, nrm = lax.while_loop(cond, body, init)
    converged = (inc <= tol * nrm) & jnp.all(jnp.isfinite(H))
    return H, k, converged


def _dare_gain(A, B, R, X):
    """K = (R + B'XB)^-1 B'XA, (m, n)."""
    XB = X @ B
    return gj_solve(_sym(R + B.T @ XB), XB.T @ A)


def _care_gain(B, R, X):
    """K = R^-1 B'X, (m, n)."""
    return gj_solve(R, B.T @ X)


def _dare_iterate(A, B, Q, R, tol, maxiter):
    G = B @ gj_solve(R, B.T)
    X, k, converged = _sda(A, _sym(G), _sym(Q), tol, maxiter)
    for _ in range(NEWTON_STEPS):
        # Newton-Hewer in residual-correction form: with K = K(X), Ac = A - BK,
        # the DARE residual is Ac'XAc + K'RK + Q - X and the update solves
        # dX = Ac' dX Ac + residual.
        K = _dare_gain(A, B, R, X)
        Ac = A - B @ K
        res = _sym(Ac.T @ X @ Ac + K.T @ R @ K + Q - X)
        X = _sym(X + solve_stein(Ac.T, res))
    return X, k, converged


def _care_gamma(A, G, Q):
    n = A.shape[0]
    H = jnp.concatenate([jnp.concatenate([A, -G], axis=1),
                         jnp.concatenate([-Q, -A.T], axis=1)], axis=0)
    g = jnp.linalg.norm(H) / jnp.sqrt(jnp.asarray(2.0 * n, A.dtype))
    return jnp.where(g > 0, g, jnp.ones_like(g))


def _care_iterate(A, B, Q, R, tol, maxiter):
    """SDA-C: Cayley transform of the Hamiltonian, then doubling."""
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    G = _sym(B @ gj_solve(R, B.T))
    Q = _sym(Q)
    g = _care_gamma(A, G, Q)
    Ag_inv = gj_solve(A - g * eye, eye, unroll=False)          # (A - gI)^-1
    W = (A - g * eye).T + Q @ Ag_inv @ G         # W = Ag' + Q Ag^-1 G, and V = Ag + G Ag^-T Q = W'
    W_inv = gj_solve(W, eye, unroll=False)
    A0 = eye + 2.0 * g * W_inv.T                 # I + 2g V^-1
    G0 = 2.0 * g * (Ag_inv @ G @ W_inv)          # 2g Ag^-1 G W^-1
    H0 = 2.0 * g * (W_inv @ Q @ Ag_inv)          # 2g W^-1 Q Ag^-1
    X, k, converged = _sda(A0, _sym(G0), _sym(H0), tol, maxiter)
    for _ in range(NEWTON_STEPS):
        # Newton-Kleinman, residual-correction form: Ac' dX + dX Ac + res = 0.
        K = _care_gain(B, R, X)
        Ac = A - B @ K
        XA = X @ A
        res = _sym(XA.T + XA - X @ B @ K + Q)
        X = _sym(X + solve_lyapunov(Ac.T, res))
    return X, k, converged


# --------------------------------------------------------------------------- implicit VJP


def _dare_bwd_core(A, B, R, X, Xbar):
    K = _dare_gain(A, B, R, X)
    Ac = A - B @ K
    Y = solve_stein(Ac, _sym(Xbar))
    XAcY = X @ Ac @ Y
    cts = (2.0 * XAcY, -2.0 * XAcY @ K.T, Y, K @ Y @ K.T)
    return _gate(cts, X, Y)


def _care_bwd_core(A, B, R, X, Xbar):
    K = _care_gain(B, R, X)
    Ac = A - B @ K
    Y = solve_lyapunov(Ac, _sym(Xbar))
    XY = X @ Y
    cts = (2.0 * XY, -2.0 * XY @ K.T, Y, K @ Y @ K.T)
    return _gate(cts, X, Y)


def _gate(cts, X, Y):
    """Zero the cotangents of a failed solve (NaN/unstable X; its output is masked
    by the caller, so the incoming cotangent is zero and must stay so)."""
    valid = jnp.all(jnp.isfinite(X)) & jnp.all(jnp.isfinite(Y))
    return tuple(jnp.where(valid, c, jnp.zeros_like(c)) for c in cts)


def _make_core(nodiff, bwd_core):
    """custom_vjp wrapper: primal (A, B, Q, R) -> (X, iterations, converged, residual, rho).

    Only X is differentiated (implicit VJP); iterations/converged/residual/rho are
    certificate values whose cotangents are ignored (zero gradient, as documented).
    """

    @jax.custom_vjp
    def core(A, B, Q, R):
        return nodiff(A, B, Q, R)

    def fwd(A, B, Q, R):
        out = nodiff(A, B, Q, R)
        return out, (A, B, R, out[0])

    def bwd(res, cts):
        A, B, R, X = res
        return bwd_core(A, B, R, X, cts[0])

    core.defvjp(fwd, bwd)
    return core


# --------------------------------------------------------------------------- certified solves


def _dare_residual(A, B, Q, R, X):
    XA = X @ A
    K = _dare_gain(A, B, R, X)
    T1 = A.T @ XA
    T2 = XA.T @ B @ K                      # A'XB S^-1 B'XA
    res = T1 - X - T2 + Q
    scale = jnp.linalg.norm(T1) + jnp.linalg.norm(X) + jnp.linalg.norm(T2) + jnp.linalg.norm(Q)
    return jnp.linalg.norm(res) / jnp.maximum(scale, jnp.finfo(X.dtype).tiny), K


def _care_residual(A, B, Q, R, X):
    K = _care_gain(B, R, X)
    XA = X @ A
    T2 = X @ B @ K                         # X B R^-1 B' X
    res = XA.T + XA - T2 + Q
    scale = 2.0 * jnp.linalg.norm(XA) + jnp.linalg.norm(T2) + jnp.linalg.norm(Q)
    return jnp.linalg.norm(res) / jnp.maximum(scale, jnp.finfo(X.dtype).tiny), K


def _certify(X, iters, converged, residual, rho, gain_fn):
    dtype = X.dtype
    ok = (converged & (residual < _residual_tol(dtype))
          & (rho < 1.0 - np.sqrt(_eps(dtype))) & jnp.all(jnp.isfinite(X)))
    # Double-where: downstream arithmetic sees a finite X (zero) where not ok,
    # so masked outputs carry clean (zero) gradients.
    X_safe = jnp.where(ok, X, jnp.zeros_like(X))
    K_safe = gain_fn(X_safe)
    P = jnp.where(ok, _sym(X_safe), jnp.nan)
    K = jnp.where(ok, K_safe, jnp.nan)
    return RiccatiSolution(P, K, residual, rho, iters, ok)


@cpu_chunked
def _dare_nodiff(A, B, Q, R):
    """Doubling + Newton + certificate values (never differentiated; chunked under vmap)."""
    X, iters, converged = _dare_iterate(A, B, Q, R, _default_tol(A.dtype), MAXITER)
    residual, K0 = _dare_residual(A, B, Q, R, X)
    rho = spectral_radius(A - B @ K0)
    return X, iters, converged, residual, rho


@cpu_chunked
def _care_nodiff(A, B, Q, R):
    """SDA-C + Newton + certificate values (never differentiated; chunked under vmap)."""
    X, iters, converged = _care_iterate(A, B, Q, R, _default_tol(A.dtype), MAXITER)
    residual, K0 = _care_residual(A, B, Q, R, X)
    Ac = A - B @ K0
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    g = jnp.linalg.norm(Ac) / jnp.sqrt(jnp.asarray(n, A.dtype))
    g = jnp.where(g > 0, g, jnp.ones_like(g))
    rho = spectral_radius(gj_solve(Ac - g * eye, Ac + g * eye, unroll=False))
    return X, iters, converged, residual, rho


_dare_core = _make_core(_dare_nodiff, _dare_bwd_core)
_care_core = _make_core(_care_nodiff, _care_bwd_core)


@jax.jit
def _dare_impl(A, B, Q, R) -> RiccatiSolution:
    X, iters, converged, residual, rho = _dare_core(A, B, Q, R)
    residual, rho = lax.stop_gradient(residual), lax.stop_gradient(rho)
    return _certify(X, iters, converged, residual, rho, lambda Xf: _dare_gain(A, B, R, Xf))


@jax.jit
def _care_impl(A, B, Q, R) -> RiccatiSolution:
    X, iters, converged, residual, rho = _care_core(A, B, Q, R)
    residual, rho = lax.stop_gradient(residual), lax.stop_gradient(rho)
    return _certify(X, iters, converged, residual, rho, lambda Xf: _care_gain(B, R, Xf))


def solve_dare_certified(A, B, Q, R) -> RiccatiSolution:
    """Certified stabilizing solution of the DARE (see module docstring).

    Args:
      A: (n, n) state matrix of ``x[k+1] = A x[k] + B u[k]``.
      B: (n, m) input matrix.
      Q: (n, n) symmetric state weight (PSD, (A, Q^1/2) detectable).
      R: (m, m) symmetric positive-definite control weight.

    Returns:
      :class:`RiccatiSolution` with ``K = (R + B'PB)^-1 B'PA`` (``u = -K x``) and
      ``spectral_radius = rho(A - BK)``. Differentiable in A, B, Q, R through
      P and K (implicit VJP); vmappable; jittable.
    """
    A, B, Q, R = _prepare("solve_dare", A, B, Q, R)
    return _dare_impl(A, B, Q, R)


def solve_care_certified(A, B, Q, R) -> RiccatiSolution:
    """Certified stabilizing solution of the CARE (see module docstring).

    Args:
      A: (n, n) state matrix of ``x' = A x + B u`` (1/s).
      B: (n, m) input matrix.
      Q: (n, n) symmetric state weight.
      R: (m, m) symmetric positive-definite control weight.

    Returns:
      :class:`RiccatiSolution` with ``K = R^-1 B'P`` (``u = -K x``) and
      ``spectral_radius`` = rho of the Cayley image of ``A - BK`` (< 1 iff
      Hurwitz). Differentiable (implicit VJP); vmappable; jittable.
    """
    A, B, Q, R = _prepare("solve_care", A, B, Q, R)
    return _care_impl(A, B, Q, R)


def solve_dare(A, B, Q, R) -> jax.Array:
    """Stabilizing solution P (n, n) of the DARE; NaN where not certified.

    Same convention as ``scipy.linalg.solve_discrete_are(A, B, Q, R)``. See
    :func:`solve_dare_certified` for the certificate and the gain.
    """
    return solve_dare_certified(A, B, Q, R).P


def solve_care(A, B, Q, R) -> jax.Array:
    """Stabilizing solution P (n, n) of the CARE; NaN where not certified.

    Same convention as ``scipy.linalg.solve_continuous_are(A, B, Q, R)``. See
    :func:`solve_care_certified`.
    """
    return solve_care_certified(A, B, Q, R).P
