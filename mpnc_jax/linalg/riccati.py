"""Algebraic Riccati equations in pure JAX: SDA (DARE), SDA-C (CARE), certificates.

Equations (``'`` is transpose; all matrices real), exactly as scipy's
``solve_discrete_are(a, b, q, r, e, s)`` / ``solve_continuous_are(a, b, q, r, e, s)``:

* DARE: ``A'XA - E'XE - (A'XB + S)(R + B'XB)^-1 (B'XA + S') + Q = 0``,
  gain ``K = (R + B'XB)^-1 (B'XA + S')``, closed-loop pencil ``(A - BK, E)``
  Schur stable (all generalized eigenvalues inside the unit circle).
* CARE: ``A'XE + E'XA - (E'XB + S) R^-1 (B'XE + S') + Q = 0``,
  gain ``K = R^-1 (B'XE + S')``, closed-loop pencil ``(A - BK, E)`` Hurwitz.

``E`` (n, n, nonsingular; default identity) is the descriptor matrix of
``E x[k+1] = A x[k] + B u[k]`` (``E x' = A x + B u``); ``S`` (n, m; default 0)
is the cross weight of the stage cost ``x'Qx + 2 x'S u + u'Ru`` (python-control
calls it ``N``). Gains follow python-control's convention ``u = -K x``
(ARCHITECTURE.md).

Algorithms (numerics in ``shared/reference/riccati.md``):

* A nonsingular ``E`` is reduced away (``A <- E^-1 A``, ``B <- E^-1 B``; the
  reduced solution is ``Y = E'XE``), the cross term too (``A <- A - B R^-1 S'``,
  ``Q <- Q - S R^-1 S'``), in differentiable ``gj_solve`` steps.
* DARE by the structure-preserving doubling algorithm (SDA; Chu, Fan, Lin,
  Wang 2004) in a ``lax.while_loop``: quadratic convergence, 7-20 iterations on
  realistic systems. CARE by SDA-C (Chu, Fan, Lin 2005): a Cayley transform with
  shift ``gamma = ||H||_F / sqrt(2n)`` maps the CARE to a DARE-form doubling.
  Then ``options.newton_steps`` Newton refinement steps, where the doubling's normwise
  relative residual is above ``options.refine_tol`` (default 100 eps; a residual at
  round-off is a backward-stable answer that a same-precision correction cannot improve).
  A batch refines only the items that need it, and only if some item does.
* Fallback where the doubling breaks down (does not converge or is not finite:
  an indefinite ``Q - S R^-1 S'``, as in python-control's ``test_dare_g2`` or
  CAREX #11; a singular ``R`` in the DARE, DAREX #3 and #4): Newton-Hewer /
  Newton-Kleinman iterations on the original equation, started from the gain of
  a regularized problem (``R + cI``, ``Q + cI``, solved by doubling), which
  stabilizes the pair whenever it is stabilizable. Under ``vmap`` the fallback
  runs only for chunks that contain such an item (``lax.cond`` on the chunk).
  The CARE needs a nonsingular (positive definite) ``R`` (as scipy's CARE).
* Linear solves inside vmapped (batched) programs are ``gj_solve`` (pure ``jnp``),
  never LAPACK LU: vmapped programs with two batched ``getrf`` calls deadlock on a
  2-thread CPU. An unbatched solve uses LAPACK LU (``jnp.linalg.solve``) instead, and
  for ``n <= 12`` writes its small products as fused multiply-reduce rather than one
  library call each (``RiccatiOptions.unbatched``, default ``"fused"``; ``"unrolled"``
  also unrolls the doubling's elimination; ``"lu"``, ``"looped"``): its per-item
  function is the unbatched side of a ``custom_vmap`` (``batching.cpu_chunked``) whose
  batching rule runs the Gauss-Jordan variant with library products, so neither LU nor
  the fused products ever get batched. Derivative rules (tangent solves, final gain)
  keep ``gj_solve`` and library products in every case.
* Derivatives by implicit differentiation as a ``jax.custom_jvp``: the tangent
  ``dX`` of the reduced equation solves one Stein (DARE) or Lyapunov (CARE)
  equation in the closed loop ``Ac = A - BK``,
  DARE: ``dX = Ac' dX Ac + C``; CARE: ``Ac' dX + dX Ac + C = 0``, with
  ``C = F + F' + dQ + K' dR K - dS K - K' dS'`` and ``F = Ac' X (dA - dB K)``
  (DARE) or ``F = X (dA - dB K)`` (CARE). The linear solve is a
  ``lax.custom_linear_solve`` whose transpose solve is the adjoint equation in
  ``Ac``, so ``jvp``, ``jacfwd``, ``grad``, ``jacrev``, ``hessian`` and ``vmap``
  of each work; the loops themselves are never differentiated. Derivatives in
  ``E`` come from autodiff of the reduction. ``Q``, ``R`` enter through their
  symmetric parts (a non-symmetric tangent is symmetrized).

Certificate (every solve carries one; ``ok`` is a boolean array):

    ok = converged (increment < tol within maxiter, or the fallback Newton converged)
         & residual < residual_tol        (normwise relative, default sqrt(eps))
         & stable: rho < 1 - margin       (default margin sqrt(eps))

DARE stability is first *proven* with the solution itself as Lyapunov function:
``X > 0`` and ``X - Ac' X Ac - delta X > 0`` (``delta = 1 - (1 - margin)^2``,
``Ac = A - BK`` reduced, each with room for its round-off) imply
``rho(Ac) < 1 - margin``. Since ``X - Ac'XAc = Q + K'RK`` for the DARE solution,
this passes wherever that weight is definite enough against X (the SDRE designs
and flights in this package: every sample). It costs two products and one
Cholesky factorization (unbatched: LAPACK ``potrf``; batched: an unrolled
elimination, no LAPACK call). Where it proves nothing (a semidefinite
``Q + K'RK``, e.g. ``Q = 0``; in float32, where the margin sqrt(eps) = 3.5e-4 asks
more than ``Q + K'RK`` gives against X: the helicopter's flights, every sample), Gelfand's
bound ``rho(M) <= ||M^p||_F^(1/p)`` on the normalized squarings of the spectral-radius
estimate decides, stopping at the first power that proves the margin (at most
``options.rho_squarings``), in a ``lax.cond`` (a batch runs it for its items only if some
item needs it).
The CARE is judged the same way on the balanced Cayley image ``C`` of its closed loop
(below): ``Ac'X + XAc = -(Q + K'RK)`` makes the solution a Lyapunov function of ``C``
too, ``X - C'XC = 2g (Ac - gI)^-T (Q + K'RK) (Ac - gI)^-1``, so the same proof bounds
``rho(C) < 1 - margin``, with the estimate where it proves nothing.

``spectral_radius`` (reported) is ``rho(E^-1 (A - BK))`` for the DARE (scale-free:
the unit circle), estimated eig-free by ``options.rho_squarings`` normalized
repeated squarings; a program that does not read it leaves its squarings out
(XLA's dead-code pass: the SDRE and the flights, which read ``P``, ``K`` and ``ok``).
The certificate's estimate and the reported one are the same computation (a loop and
its unrolled copy; equal to round-off). For the CARE it is rho of the Cayley image ``(Ac - gI)^-1 (Ac + gI)``
(``< 1`` iff ``Re eig(Ac) < 0``) with the *balanced* shift
``g = sqrt(||Ac||_F / ||Ac^-1||_F)``, the geometric mean of the largest and
smallest eigenvalue magnitudes: the image does not change when the problem is
rescaled (``Ac -> c Ac``), and an eigenvalue ``lambda`` with relative margin
``|Re lambda| / |lambda|`` keeps an image margin of about that relative margin
times ``sqrt(1 / cond(Ac))`` at worst (e.g. CAREX #20, n = 421, eigenvalues from
0.016 to ~1e12 in magnitude: certified, where the RMS shift of earlier versions
squeezed the margin to 1e-12). The margin flags numerically marginal closed
loops (an uncontrollable mode on the unit circle / the imaginary axis) that would
otherwise pass on round-off. ``residual`` is the Frobenius norm of the (reduced)
Riccati residual divided by the sum of the norms of its terms (a backward-error
measure, independent of the scaling of X). Where ``ok`` is False, ``P`` and
``K`` are NaN: SDA (and scipy) can return a plausible non-stabilizing "solution"
in degenerate cases, and these functions never do; gradients there are zero
where the NaN output is selected away (double-``where``), never NaN.

Settings are a value, :class:`~mpnc_jax.linalg.RiccatiOptions` (``options=``).

Called eagerly with concrete arrays, malformed input raises ``ValueError``
(shapes, square, symmetric Q and R, R positive definite for the CARE and
positive semidefinite for the DARE, E nonsingular, finite entries); scalar and
single-entry Q/R are promoted to (1, 1) as scipy does. Under ``jit``/``vmap``
the checks are skipped (values are not known).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mpnc_jax.linalg.batching import cpu_chunked
from mpnc_jax.linalg.convergence import doubling_converged, previous_increment
from mpnc_jax.linalg.lyapunov import (
    _lyap_item,
    _smith_nan,
    balanced_gamma,
    lyapunov_linear,
    stein_linear,
)
from mpnc_jax.linalg.options import DEFAULT_OPTIONS, RiccatiOptions
from mpnc_jax.linalg.solve import LU, UNBATCHED, gj_solve, lu_if_unbatched, small_matmul, small_solve
from mpnc_jax.pytree import is_concrete

__all__ = [
    "RiccatiError",
    "RiccatiOptions",
    "RiccatiSolution",
    "solve_dare",
    "solve_care",
    "solve_dare_certified",
    "solve_care_certified",
    "spectral_radius",
]


class RiccatiError(np.linalg.LinAlgError):
    """No certified stabilizing solution (raised by eager ``dlqr``/``lqr``; a ``ValueError``)."""


class RiccatiSolution(NamedTuple):
    """Result of a certified Riccati solve (all fields are arrays; vmap adds a batch axis).

    Attributes:
      P: (n, n) stabilizing solution X; NaN where ``ok`` is False.
      K: (m, n) optimal gain, ``u = -K x``; NaN where ``ok`` is False.
      residual: () normwise relative residual of the returned (unmasked) iterate.
      spectral_radius: () ``rho(E^-1(A - BK))`` (DARE) or ``rho`` of its balanced
        Cayley image (CARE), the eig-free estimate; 0 where ``options.check_stability``
        is False. Reported only: the certificate proves stability by the Lyapunov
        test first (module docstring).
      iterations: () int, doubling iterations taken (plus fallback Newton iterations).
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


def _tol(opts: RiccatiOptions, dtype) -> float:
    return float(opts.tol) if opts.tol is not None else max(1e-14, 50.0 * _eps(dtype))


def _residual_tol(opts: RiccatiOptions, dtype) -> float:
    return float(opts.residual_tol) if opts.residual_tol is not None else float(np.sqrt(_eps(dtype)))


def _refine_tol(opts: RiccatiOptions, dtype) -> float:
    return float(opts.refine_tol) if opts.refine_tol is not None else 100.0 * _eps(dtype)


def _margin(opts: RiccatiOptions, dtype) -> float:
    return float(opts.stability_margin) if opts.stability_margin is not None else float(np.sqrt(_eps(dtype)))


def spectral_radius(M: jax.Array, *, squarings: int = DEFAULT_OPTIONS.rho_squarings) -> jax.Array:
    """Eig-free estimate of the spectral radius ``rho(M)`` of an (n, n) matrix.

    Repeated normalized squaring, ``rho ~ ||M^(2^k)||^(1/2^k)`` with ``k = squarings``;
    error ~1e-12 for n = 12 in float64 (riccati.md 3.4). The matrix is normalized to
    ``||.||_F = 1`` before every *second* squaring (``M <- (M / ||M||)^4``, accumulating
    ``log ||M|| / 4^j``): a matrix of norm 1 has powers of norm <= 1, so nothing
    overflows, and half the normalizations (a reduction and a scaling each) are saved;
    the loop is unrolled (straight-line code: no per-iteration loop overhead). An odd
    ``squarings`` ends with one normalized squaring. Not differentiated (stop_gradient).
    """
    M = lax.stop_gradient(jnp.asarray(M))
    tiny = jnp.finfo(M.dtype).tiny
    logr = jnp.zeros((), M.dtype)
    w = 1.0                                  # 1 / 2^(squarings done so far)

    def normalized(M):
        safe = jnp.maximum(jnp.linalg.norm(M), tiny)
        return M / safe, jnp.log(safe)

    for _ in range(squarings // 2):
        Mn, lg = normalized(M)
        logr = logr + lg * w
        M2 = Mn @ Mn
        M = M2 @ M2
        w = w / 4.0
    if squarings % 2:
        Mn, lg = normalized(M)
        logr = logr + lg * w
        M = Mn @ Mn
        w = w / 2.0
    logr = logr + jnp.log(jnp.maximum(jnp.linalg.norm(M), tiny)) * w
    return jnp.where(jnp.all(jnp.isfinite(M)), jnp.exp(logr), jnp.inf)


def _radius_below(M: jax.Array, threshold: float, squarings: int) -> tuple[jax.Array, jax.Array]:
    """Whether ``rho(M) < threshold`` is proven by Gelfand's bound, and the squarings taken.

    ``rho(M) <= ||M^p||_F^(1/p)`` for every power ``p``, and the bound does not increase from
    ``p`` to ``2p`` (``||M^2p|| <= ||M^p||^2``). So the normalized squarings of
    :func:`spectral_radius` (one per step here, normalized before each) may stop at the first
    power whose bound is below ``threshold``: that is a proof; after ``squarings`` of them
    without one, the answer is False (not proven). In exact arithmetic this decides as
    ``spectral_radius(M, squarings=squarings) < threshold`` does, with fewer squarings the
    farther ``rho`` lies below the threshold (a ``lax.while_loop``; vmapped, until the
    slowest item of the batch is done). Returns ``(below, squarings done)``; not
    differentiated (stop_gradient).
    """
    M = lax.stop_gradient(jnp.asarray(M))
    tiny = jnp.finfo(M.dtype).tiny
    log_thr = jnp.log(jnp.asarray(threshold, M.dtype))

    def log_norm(M):
        return jnp.log(jnp.maximum(jnp.linalg.norm(M), tiny))

    def cond(c):
        k, M, logr, w, ln = c
        return (k < squarings) & ~(logr + w * ln < log_thr) & jnp.isfinite(ln)

    def body(c):
        k, M, logr, w, ln = c
        Mn = M / jnp.exp(ln)
        M2 = Mn @ Mn
        return k + 1, M2, logr + ln * w, w / 2.0, log_norm(M2)

    zero, one = jnp.zeros((), M.dtype), jnp.ones((), M.dtype)
    k, M, logr, w, ln = lax.while_loop(cond, body, (jnp.asarray(0, jnp.int32), M, zero, one, log_norm(M)))
    return (logr + w * ln < log_thr) & jnp.isfinite(ln), k      # a NaN or inf entry makes ln so


def _exceeds(M: jax.Array, tau, method) -> jax.Array:
    """Whether the symmetric (n, n) ``M - tau I`` is positive definite: its Cholesky
    factorization does not break down. ``method``: ``LU`` (unbatched programs) LAPACK
    ``potrf``; else an unpivoted symmetric elimination (every pivot positive, Sylvester),
    unrolled (True) or looped (False); no LAPACK call in batched programs."""
    n = M.shape[-1]
    M = M - tau * jnp.eye(n, dtype=M.dtype)
    if method in UNBATCHED:
        return jnp.all(jnp.isfinite(jnp.linalg.cholesky(M)))

    def step(k, c):
        M, ok = c
        piv = M[k, k]
        good = piv > 0
        col = M[:, k] / jnp.where(good, piv, 1.0)
        return M - jnp.outer(col, M[k, :]), ok & good

    c = (M, jnp.ones((), bool))
    if method:
        for k in range(n):
            c = step(k, c)
        return c[1]
    return lax.fori_loop(0, n, step, c)[1]


def _lyapunov_proves(Ac: jax.Array, X: jax.Array, margin: float, method) -> jax.Array:
    """True where ``X > 0`` and ``X - Ac' X Ac - delta X > 0`` hold with room for their
    round-off, ``delta = 1 - (1 - margin)^2``: then every eigenvalue of ``Ac`` has
    ``|lambda|^2 < 1 - delta``, i.e. ``rho(Ac) < 1 - margin`` (a proof, not an estimate;
    scale-free: both sides scale with X). For the DARE solution,
    ``X - Ac'XAc = Q + K'RK``, so the test passes when the stage weight of the gain is
    definite enough against X; False means "not proven" (a semidefinite ``Q + K'RK``, an
    ill-conditioned X), not "unstable". Two products and one Cholesky factorization of
    the block diagonal (LAPACK) or two eliminations, against the estimate's 40 squarings."""
    n = X.shape[0]
    eps = _eps(X.dtype)
    delta = 1.0 - (1.0 - margin) ** 2
    Xs = _sym(X)
    nx, na = jnp.linalg.norm(Xs), jnp.linalg.norm(Ac)
    M = _sym(Xs - small_matmul(Ac.T, small_matmul(Xs, Ac, method), method)) - delta * Xs
    # round-off of the computed matrices and of the factorization (Frobenius bounds)
    tau_x = 4.0 * n * eps * nx
    tau_m = 4.0 * n * eps * (1.0 + na * na) * nx
    if method in UNBATCHED:   # one LAPACK call: the block diagonal of both
        Z = jnp.zeros_like(Xs)
        D = jnp.block([[Xs - tau_x * jnp.eye(n, dtype=X.dtype), Z], [Z, M - tau_m * jnp.eye(n, dtype=X.dtype)]])
        return _exceeds(D, 0.0, LU) & jnp.isfinite(nx) & jnp.isfinite(na)
    return _exceeds(Xs, tau_x, method) & _exceeds(M, tau_m, method) & jnp.isfinite(nx) & jnp.isfinite(na)


def _prepare(name: str, A, B, Q, R, E, S, discrete: bool):
    """Convert to one float dtype; eager validation with clear ValueErrors."""
    A_, B_ = jnp.asarray(A), jnp.asarray(B)
    # scipy promotes q and r with atleast_2d: a scalar weight is a (1, 1) matrix.
    Q_, R_ = jnp.atleast_2d(jnp.asarray(Q)), jnp.atleast_2d(jnp.asarray(R))
    E_ = None if E is None else jnp.asarray(E)
    S_ = None if S is None else jnp.asarray(S)
    named = [("A", A_), ("B", B_), ("Q", Q_), ("R", R_), ("E", E_), ("S", S_)]
    for label, x in named:
        if x is not None and x.ndim != 2:
            raise ValueError(
                f"{name}: {label} must be a 2-D matrix, got shape {x.shape} "
                "(use jax.vmap for batches)")
    n, m = B_.shape
    if A_.shape != (n, n):
        raise ValueError(f"{name}: A must be square ({n}, {n}) to match B {B_.shape}, got {A_.shape}")
    if Q_.shape != (n, n):
        raise ValueError(f"{name}: Q must be ({n}, {n}), got {Q_.shape}")
    if R_.shape != (m, m):
        raise ValueError(f"{name}: R must be ({m}, {m}), got {R_.shape}")
    if E_ is not None and E_.shape != (n, n):
        raise ValueError(f"{name}: E must be ({n}, {n}), got {E_.shape}")
    if S_ is not None and S_.shape != (n, m):
        raise ValueError(f"{name}: S must be ({n}, {m}) like B, got {S_.shape}")
    present = [x for _, x in named if x is not None]
    dtype = jnp.result_type(*present)
    if jnp.issubdtype(dtype, jnp.complexfloating):
        raise ValueError(f"{name}: complex matrices are not supported")
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    cast = [None if x is None else x.astype(dtype) for _, x in named]
    if is_concrete(*cast):
        npa = {label: np.asarray(x, dtype=np.float64) for (label, _), x in zip(named, cast) if x is not None}
        for label, x in npa.items():
            if not np.all(np.isfinite(x)):
                raise ValueError(f"{name}: {label} has non-finite entries")
        for label in ("Q", "R"):
            x = npa[label]
            scale = max(np.max(np.abs(x)), np.finfo(np.float64).tiny)
            asym = np.max(np.abs(x - x.T))
            if asym > 100 * _eps(dtype) * scale:
                raise ValueError(f"{name}: {label} must be symmetric (max |{label} - {label}'| = {asym:.3g})")
        Rs = 0.5 * (npa["R"] + npa["R"].T)
        if discrete:
            lmin = np.min(np.linalg.eigvalsh(Rs)) if m else 0.0
            if lmin < -100 * _eps(dtype) * max(np.max(np.abs(Rs)), np.finfo(np.float64).tiny):
                raise ValueError(
                    f"{name}: R must be positive semidefinite (indefinite R is not supported; "
                    f"min eigenvalue {lmin:.3g})")
        else:
            try:
                np.linalg.cholesky(Rs)
            except np.linalg.LinAlgError:
                raise ValueError(
                    f"{name}: R must be positive definite (the CARE needs R^-1; singular or "
                    "indefinite R is not supported)") from None
        if "E" in npa and np.linalg.cond(npa["E"]) * _eps(dtype) > 1e-2:
            raise ValueError(f"{name}: E must be nonsingular (cond(E) = {np.linalg.cond(npa['E']):.3g}); "
                             "singular descriptor systems are not supported")
    return tuple(cast)


# --------------------------------------------------------------------------- doubling


def _sda(A0, G0, H0, tol, maxiter, unroll):
    """Structure-preserving doubling: returns (H_inf, iterations, converged).

    ``A <- A W^-1 A``, ``G <- G + A W^-1 G A'``, ``H <- H + A' H W^-1 A`` with
    ``W = I + G H``; ``H -> X``. One (n, 2n) Gauss-Jordan solve per iteration.

    Stops where :func:`~mpnc_jax.linalg.convergence.doubling_converged` says so: the
    relative increment is at most ``tol``, or quadratic convergence predicts the next one
    (about the error left) to be; the second saves the last iteration, which otherwise only
    confirms convergence.
    """
    n = A0.shape[0]
    eye = jnp.eye(n, dtype=A0.dtype)

    def cond(c):
        k, _, _, _, inc, nrm, prev = c
        return (k < maxiter) & ~doubling_converged(inc, nrm, prev, tol) & jnp.isfinite(inc)

    def mm(X, Y):
        return small_matmul(X, Y, unroll)

    def body(c):
        k, Ak, Gk, Hk, inc, nrm, _ = c
        W = eye + mm(Gk, Hk)
        Sol = small_solve(W, jnp.concatenate([Ak, Gk], axis=1), unroll)
        WA, WG = Sol[:, :n], Sol[:, n:]
        D = _sym(mm(Ak.T, mm(Hk, WA)))
        Hn = Hk + D
        Gn = _sym(Gk + mm(mm(Ak, WG), Ak.T))
        An = mm(Ak, WA)
        prev = previous_increment(k, inc, nrm)
        return k + 1, An, Gn, Hn, jnp.linalg.norm(D), jnp.linalg.norm(Hn), prev

    big = jnp.asarray(jnp.finfo(A0.dtype).max, A0.dtype)
    zero = jnp.zeros((), A0.dtype)
    init = (jnp.asarray(0, jnp.int32), A0, G0, H0, big, jnp.linalg.norm(H0), zero)
    k, _, _, H, inc, nrm, prev = lax.while_loop(cond, body, init)
    converged = doubling_converged(inc, nrm, prev, tol) & jnp.all(jnp.isfinite(H))
    return H, k, converged


def _once(unroll):
    """Solve method of a one-off (not per-iteration) solve: LU where the caller's is an
    unbatched method (one library call, little to compile), else the compact looped
    elimination (in batches too: small program)."""
    return LU if unroll in UNBATCHED else False


def _gain(A, B, R, S, X, discrete, unroll=False):
    """DARE ``K = (R + B'XB)^-1 (B'XA + S')``; CARE ``K = R^-1 (B'X + S')``; (m, n)."""
    if discrete:
        XB = small_matmul(X, B, unroll)
        rhs = small_matmul(XB.T, A, unroll)
        M = _sym(R + small_matmul(B.T, XB, unroll))
    else:
        rhs = small_matmul(B.T, X, unroll)
        M = R
    if S is not None:
        rhs = rhs + S.T
    return small_solve(M, rhs, lu_if_unbatched(unroll))


def _weight(Q, R, S, K, method=False):
    """Stage weight of the gain K: ``Q + K'RK - SK - K'S'`` (``method``: of ``small_matmul``)."""
    W = Q + small_matmul(K.T, small_matmul(R, K, method), method)
    if S is not None:
        SK = small_matmul(S, K, method)
        W = W - SK - SK.T
    return _sym(W)


def _reduce_cross(A, B, Q, R, S, unroll):
    """``(A - B R^-1 S', B R^-1 B', Q - S R^-1 S')``."""
    n = A.shape[0]
    if S is None:
        return A, _sym(small_matmul(B, small_solve(R, B.T, lu_if_unbatched(unroll)), unroll)), _sym(Q)
    Z = small_solve(R, jnp.concatenate([B.T, S.T], axis=1), lu_if_unbatched(unroll))
    RiB, RiS = Z[:, :n], Z[:, n:]
    return (A - small_matmul(B, RiS, unroll), _sym(small_matmul(B, RiB, unroll)),
            _sym(Q - small_matmul(S, RiS, unroll)))


def _care_gamma(A, G, Q):
    n = A.shape[0]
    H = jnp.concatenate([jnp.concatenate([A, -G], axis=1),
                         jnp.concatenate([-Q, -A.T], axis=1)], axis=0)
    g = jnp.linalg.norm(H) / jnp.sqrt(jnp.asarray(2.0 * n, A.dtype))
    return jnp.where(g > 0, g, jnp.ones_like(g))


def _sdac(A, G, Q, tol, maxiter, unroll):
    """SDA-C: Cayley transform of the Hamiltonian, then doubling."""
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    g = _care_gamma(A, G, Q)
    Ag_inv = small_solve(A - g * eye, eye, _once(unroll))          # (A - gI)^-1
    W = (A - g * eye).T + Q @ Ag_inv @ G         # W = Ag' + Q Ag^-1 G, and V = Ag + G Ag^-T Q = W'
    W_inv = small_solve(W, eye, _once(unroll))
    A0 = eye + 2.0 * g * W_inv.T                 # I + 2g V^-1
    G0 = 2.0 * g * (Ag_inv @ G @ W_inv)          # 2g Ag^-1 G W^-1
    H0 = 2.0 * g * (W_inv @ Q @ Ag_inv)          # 2g W^-1 Q Ag^-1
    return _sda(A0, _sym(G0), _sym(H0), tol, maxiter, unroll)


def _primary(args, opts, discrete, unroll):
    A, B, Q, R = args[:4]
    S = args[4] if len(args) > 4 else None
    Ah, G, Qh = _reduce_cross(A, B, Q, R, S, unroll)
    tol = _tol(opts, A.dtype)
    if discrete:
        return _sda(Ah, G, Qh, tol, opts.maxiter, unroll)
    return _sdac(Ah, G, Qh, tol, opts.maxiter, unroll)


def _policy_value(A, B, Q, R, S, K, opts, discrete, unroll):
    """Cost matrix X of the gain K: ``X = Ac'XAc + W`` or ``Ac'X + XAc + W = 0``."""
    Ac = A - B @ K
    W = _weight(Q, R, S, K)
    if discrete:
        return _sym(_smith_nan(Ac.T, W, opts.smith_maxiter))
    return _sym(_lyap_item(Ac.T, W, balanced_gamma(Ac.T, unroll), opts.smith_maxiter, unroll))


def _fallback(args, opts, discrete, unroll):
    """Newton on the original equation from the gain of a regularized problem.

    ``R + cR I`` and ``Q + cQ I`` are positive definite, so their doubling converges and
    its gain stabilizes (A, B) whenever the pair is stabilizable; Newton-Hewer
    (Newton-Kleinman) iterates from any stabilizing gain to the stabilizing solution
    when one exists, also for indefinite Q and (DARE) singular R.
    """
    A, B, Q, R = args[:4]
    S = args[4] if len(args) > 4 else None
    n, m = B.shape
    dtype = A.dtype
    tiny = jnp.finfo(dtype).tiny
    nq, nr, nb = jnp.linalg.norm(Q), jnp.linalg.norm(R), jnp.linalg.norm(B)
    cR = nr + (nq + nr + 1.0) / jnp.maximum(nb * nb, tiny) * 1e-3 + tiny
    cQ = 1.01 * nq + 1e-3 * cR * nb * nb + tiny
    Rp = R + cR * jnp.eye(m, dtype=dtype)
    Qp = Q + cQ * jnp.eye(n, dtype=dtype)
    X0, k0, _ = _primary((A, B, Qp, Rp), opts, discrete, unroll)
    K0 = _gain(A, B, Rp, None, X0, discrete, unroll)
    tol = _tol(opts, dtype)

    def cond(c):
        j, _, _, inc, nrm = c
        return (j < opts.fallback_newton) & (inc > tol * nrm) & jnp.isfinite(inc)

    def body(c):
        j, K, Xp, _, _ = c
        X = _policy_value(A, B, Q, R, S, K, opts, discrete, unroll)
        Kn = _gain(A, B, R, S, X, discrete, unroll)
        return j + 1, Kn, X, jnp.linalg.norm(X - Xp), jnp.linalg.norm(X)

    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    init = (jnp.asarray(0, jnp.int32), K0, X0, big, jnp.linalg.norm(X0))
    j, _, X, inc, nrm = lax.while_loop(cond, body, init)
    converged = (inc <= tol * nrm) & jnp.all(jnp.isfinite(X))
    return X, k0 + j, converged


def _residual(args, X, discrete, unroll):
    A, B, Q, R = args[:4]
    S = args[4] if len(args) > 4 else None
    K = _gain(A, B, R, S, X, discrete, unroll)

    def mm(X, Y):
        return small_matmul(X, Y, unroll)

    XA = mm(X, A)
    if discrete:
        T1 = mm(A.T, XA)
        L = mm(XA.T, B)                    # A'XB (+ S)
        if S is not None:
            L = L + S
        T2 = mm(L, K)                      # (A'XB + S)(R + B'XB)^-1 (B'XA + S')
        res = T1 - X - T2 + Q
        scale = jnp.linalg.norm(T1) + jnp.linalg.norm(X) + jnp.linalg.norm(T2) + jnp.linalg.norm(Q)
    else:
        L = mm(X, B)
        if S is not None:
            L = L + S
        T2 = mm(L, K)                      # (XB + S) R^-1 (B'X + S')
        res = XA.T + XA - T2 + Q
        scale = 2.0 * jnp.linalg.norm(XA) + jnp.linalg.norm(T2) + jnp.linalg.norm(Q)
    return jnp.linalg.norm(res) / jnp.maximum(scale, jnp.finfo(X.dtype).tiny), K


def _refined(args, X, opts, discrete, unroll):
    """``opts.newton_steps`` Newton refinement steps from ``X``, then ``(X, residual, K(X))``."""
    A, B, Q, R = args[:4]
    S = args[4] if len(args) > 4 else None
    for _ in range(opts.newton_steps):
        # Residual-correction form: with K = K(X), Ac = A - BK, the residual is
        # Ac'XAc + W(K) - X (DARE) / Ac'X + XAc + W(K) (CARE); the update solves
        # dX = Ac' dX Ac + res / Ac' dX + dX Ac + res = 0.
        K = _gain(A, B, R, S, X, discrete, unroll)
        Ac = A - small_matmul(B, K, unroll)
        if discrete:
            res = _sym(small_matmul(Ac.T, small_matmul(X, Ac, unroll), unroll) + _weight(Q, R, S, K, unroll) - X)
            dX = _smith_nan(Ac.T, res, opts.smith_maxiter)
        else:
            XAc = X @ Ac
            res = _sym(XAc.T + XAc + _weight(Q, R, S, K))
            dX = _lyap_item(Ac.T, res, balanced_gamma(Ac.T, _once(unroll)), opts.smith_maxiter, _once(unroll))
        # A correction that did not converge (closed loop of X not stable enough for the
        # Smith cap) is skipped: the certificate then judges the doubling's X as it is.
        X = jnp.where(jnp.all(jnp.isfinite(dX)), _sym(X + dX), X)
    residual, K = _residual(args, X, discrete, unroll)
    return X, residual, K


def _certified_matrix(args, K, discrete, unroll):
    """The matrix whose spectral radius the certificate bounds: DARE ``Ac = A - BK``; CARE
    the balanced Cayley image ``(Ac - gI)^-1 (Ac + gI)`` (``rho < 1`` iff ``Re eig(Ac) < 0``)."""
    A, B = args[:2]
    Ac = A - small_matmul(B, K, unroll)
    return Ac if discrete else _cayley(Ac, unroll)


def _cayley(Ac, unroll):
    eye = jnp.eye(Ac.shape[0], dtype=Ac.dtype)
    g = balanced_gamma(Ac, _once(unroll))
    return small_solve(Ac - g * eye, Ac + g * eye, _once(unroll))


def _proven(M, X, opts, unroll):
    """The Lyapunov proof of ``rho(M) < 1 - margin`` with ``X`` (:func:`_lyapunov_proves`)."""
    return _lyapunov_proves(M, X, _margin(opts, X.dtype), unroll)


def _estimate_stable(M, opts):
    """``rho(M) < 1 - margin`` by Gelfand's bound on normalized squarings, stopping at the first
    power that proves it (:func:`_radius_below`; where the Lyapunov proof fails)."""
    return _radius_below(M, 1.0 - _margin(opts, M.dtype), opts.rho_squarings)[0]


def _stability(args, K, X, opts, discrete, unroll):
    """``(rho, stable)``: the certified matrix ``M`` of the gain ``K``
    (:func:`_certified_matrix`) judged with the solution ``X`` as Lyapunov function.

    ``rho`` is the reported estimate (unrolled squarings; a program that does not read it
    drops them, XLA's dead-code pass); 0 where ``opts.check_stability`` is False.
    ``stable`` is the Lyapunov proof (:func:`_lyapunov_proves`), and Gelfand's bound
    (:func:`_estimate_stable`) only where the proof fails (a ``lax.cond``). The proof holds for both equations:
    DARE ``X - Ac'XAc = W``; CARE ``Ac'X + XAc = -W`` gives, for the Cayley image ``C``,
    ``X - C'XC = 2g (Ac - gI)^-T W (Ac - gI)^-1``, with ``W = Q + K'RK`` (``- SK - K'S'``).
    """
    if not opts.check_stability:
        return jnp.zeros((), X.dtype), jnp.ones((), bool)
    M = _certified_matrix(args, K, discrete, unroll)
    rho = spectral_radius(M, squarings=opts.rho_squarings)
    stable = lax.cond(_proven(M, X, opts, unroll), lambda: jnp.ones((), bool), lambda: _estimate_stable(M, opts))
    return rho, stable


def _finish(args, X, iters, converged, opts, discrete, unroll):
    """Newton refinement where the doubling's residual is above ``refine_tol`` (a
    ``lax.cond``: skipped work is not done), then the certificate values (residual, rho,
    stable): ``stable`` is the Lyapunov proof, and Gelfand's bound only where the
    proof fails (:func:`_stability`)."""
    residual, K = _residual(args, X, discrete, unroll)
    if opts.newton_steps > 0:
        X, residual, K = lax.cond(residual > _refine_tol(opts, X.dtype),
                                  lambda: _refined(args, X, opts, discrete, unroll),
                                  lambda: (X, residual, K))
    rho, stable = _stability(args, K, X, opts, discrete, unroll)
    return X, iters, converged, residual, rho, stable


def _select(need, new, old):
    """Per item of a batch (leading axis): the leaves of ``new`` where ``need``, else ``old``."""
    return jax.tree.map(lambda a, b: jnp.where(need.reshape(need.shape + (1,) * (a.ndim - 1)), a, b), new, old)


def _finish_batched(args, X, iters, converged, opts, discrete, unroll):
    """:func:`_finish` for a batch (leading axis): the refinement runs, for the items whose
    residual needs it, only if some item does (a vmapped cond would run it for all); the
    same for the estimate where the Lyapunov proof fails."""
    residual, K = jax.vmap(lambda a, X: _residual(a, X, discrete, unroll))(args, X)
    if opts.newton_steps > 0:
        need = residual > _refine_tol(opts, X.dtype)

        def run():
            Xr, rr, Kr = jax.vmap(lambda a, X: _refined(a, X, opts, discrete, unroll))(args, X)
            return _select(need, (Xr, rr, Kr), (X, residual, K))

        X, residual, K = lax.cond(jnp.any(need), run, lambda: (X, residual, K))
    if not opts.check_stability:
        rho, stable = jnp.zeros(residual.shape, X.dtype), jnp.ones(residual.shape, bool)
    else:
        M = jax.vmap(lambda a, K: _certified_matrix(a, K, discrete, unroll))(args, K)
        rho = jax.vmap(lambda M: spectral_radius(M, squarings=opts.rho_squarings))(M)
        proven = jax.vmap(lambda M, X: _proven(M, X, opts, unroll))(M, X)

        def estimate():
            return proven | jax.vmap(lambda M: _estimate_stable(M, opts))(M)

        stable = lax.cond(jnp.any(~proven), estimate, lambda: proven)
    return X, iters, converged, residual, rho, stable


def _need_fallback(X, converged):
    return ~(converged & jnp.all(jnp.isfinite(X)))


def _nodiff_single(*args, opts, discrete):
    unroll = opts.solver_for(args[0].shape[0], batched=False)     # LU: never under vmap
    X, k, c = _primary(args, opts, discrete, unroll)
    if opts.fallback_newton > 0:
        X, k, c = lax.cond(_need_fallback(X, c),
                           lambda: _fallback(args, opts, discrete, unroll),
                           lambda: (X, k, c))
    return _finish(args, X, k, c, opts, discrete, unroll)


def _nodiff_batched(*args, opts, discrete):
    """The same per item, for a batch (leading axis): the fallback runs only if some item needs it."""
    unroll = opts.unroll_for(args[0].shape[-1], batched=True)
    X, k, c = jax.vmap(lambda *a: _primary(a, opts, discrete, unroll))(*args)
    if opts.fallback_newton > 0:
        need = jax.vmap(_need_fallback)(X, c)

        def run():
            Xf, kf, cf = jax.vmap(lambda *a: _fallback(a, opts, discrete, unroll))(*args)
            return _select(need, (Xf, kf, cf), (X, k, c))

        X, k, c = lax.cond(jnp.any(need), run, lambda: (X, k, c))
    return _finish_batched(args, X, k, c, opts, discrete, unroll)


@functools.lru_cache(maxsize=None)
def _make_core(opts: RiccatiOptions, discrete: bool):
    """custom_jvp core: (A, B, Q, R[, S]) -> (X, iterations, converged, residual, rho, stable).

    Only X has a tangent (implicit differentiation); iterations/converged/stable have
    float0 tangents, residual/rho zero tangents (certificate values, not
    differentiated, as documented).
    """
    nodiff = cpu_chunked(functools.partial(_nodiff_single, opts=opts, discrete=discrete),
                         chunk=opts.cpu_chunk,
                         batched_fun=functools.partial(_nodiff_batched, opts=opts, discrete=discrete))

    @jax.custom_jvp
    def core(*args):
        return nodiff(*args)

    @core.defjvp
    def core_jvp(primals, tangents):
        out = core(*primals)       # calling core itself: higher-order derivatives use this rule again
        X, iters, converged, residual, rho, stable = out
        A, B, Q, R = primals[:4]
        dA, dB, dQ, dR = tangents[:4]
        S = primals[4] if len(primals) > 4 else None
        dS = tangents[4] if len(tangents) > 4 else None
        valid = jnp.all(jnp.isfinite(X))
        Xs = jnp.where(valid, X, jnp.zeros_like(X))     # finite coefficients where the solve failed
        K = _gain(A, B, R, S, Xs, discrete)
        K = jnp.where(jnp.all(jnp.isfinite(K)), K, jnp.zeros_like(K))
        Ac = A - B @ K
        # Where the closed loop is not stable (a failed certificate) the tangent solve would
        # diverge: solve with a stable stand-in (0 / -I) so that every derivative order stays
        # finite; those tangents are zeroed below (and the outputs are masked by the caller).
        good = valid & stable
        Ac = jnp.where(good, Ac, jnp.zeros_like(Ac) if discrete else -jnp.eye(A.shape[0], dtype=A.dtype))
        dAc = dA - dB @ K
        F = (Ac.T @ Xs @ dAc) if discrete else (Xs @ dAc)
        C = F + F.T + _sym(dQ) + K.T @ _sym(dR) @ K
        if dS is not None:
            dSK = dS @ K
            C = C - dSK - dSK.T
        C = _sym(C)
        dX = stein_linear(Ac.T, C, opts) if discrete else lyapunov_linear(Ac.T, C, opts)
        dX = jnp.where(good, dX, jnp.zeros_like(dX))
        f0 = lambda x: np.zeros(np.shape(x), dtype=jax.dtypes.float0)  # noqa: E731
        return out, (dX, f0(iters), f0(converged), jnp.zeros_like(residual), jnp.zeros_like(rho), f0(stable))

    return core


# --------------------------------------------------------------------------- certified solves


@functools.partial(jax.jit, static_argnames=("options", "discrete"))
def _solve(A, B, Q, R, E, S, options: RiccatiOptions, discrete: bool) -> RiccatiSolution:
    n = A.shape[0]
    if E is not None:
        Z = gj_solve(E, jnp.concatenate([A, B], axis=1))
        A, B = Z[:, :n], Z[:, n:]
    args = (A, B, Q, R) if S is None else (A, B, Q, R, S)
    Y, iters, converged, residual, rho, stable = _make_core(options, discrete)(*args)
    residual, rho = lax.stop_gradient(residual), lax.stop_gradient(rho)
    dtype = Y.dtype
    ok = converged & (residual < _residual_tol(options, dtype)) & jnp.all(jnp.isfinite(Y))
    if options.check_stability:
        ok = ok & stable
    # Double-where: downstream arithmetic sees a finite Y (zero) where not ok,
    # so masked outputs carry clean (zero) gradients.
    Ys = jnp.where(ok, Y, jnp.zeros_like(Y))
    Ks = _gain(A, B, R, S, Ys, discrete)
    X = Ys
    if E is not None:                      # X = E^-T Y E^-1
        W = gj_solve(E.T, Ys)
        X = gj_solve(E.T, W.T)
    P = jnp.where(ok, _sym(X), jnp.nan)
    K = jnp.where(ok, Ks, jnp.nan)
    return RiccatiSolution(P, K, residual, rho, iters, ok)


def solve_dare_certified(A, B, Q, R, *, E=None, S=None,
                         options: RiccatiOptions = DEFAULT_OPTIONS) -> RiccatiSolution:
    """Certified stabilizing solution of the DARE (see module docstring).

    Args:
      A: (n, n) state matrix of ``E x[k+1] = A x[k] + B u[k]``.
      B: (n, m) input matrix.
      Q: (n, n) symmetric state weight (scalar accepted for n = 1); may be indefinite.
      R: (m, m) symmetric positive-semidefinite control weight (scalar accepted for
        m = 1); a singular R is solved where ``R + B'XB`` is nonsingular.
      E: optional (n, n) nonsingular descriptor matrix (default identity).
      S: optional (n, m) cross weight of ``x'Qx + 2x'Su + u'Ru`` (default 0).
      options: static :class:`~mpnc_jax.linalg.RiccatiOptions`.

    Returns:
      :class:`RiccatiSolution` with P the X of
      ``A'XA - E'XE - (A'XB + S)(R + B'XB)^-1 (B'XA + S') + Q = 0`` (scipy's
      ``solve_discrete_are(A, B, Q, R, E, S)``), ``K = (R + B'XB)^-1 (B'XA + S')``
      (``u = -K x``) and ``spectral_radius = rho(E^-1(A - BK))``. Differentiable
      in every argument (forward and reverse mode, any order); vmappable; jittable.
    """
    args = _prepare("solve_dare", A, B, Q, R, E, S, discrete=True)
    return _solve(*args, options=options, discrete=True)


def solve_care_certified(A, B, Q, R, *, E=None, S=None,
                         options: RiccatiOptions = DEFAULT_OPTIONS) -> RiccatiSolution:
    """Certified stabilizing solution of the CARE (see module docstring).

    Args:
      A: (n, n) state matrix of ``E x' = A x + B u`` (1/s).
      B: (n, m) input matrix.
      Q: (n, n) symmetric state weight (scalar accepted for n = 1); may be indefinite.
      R: (m, m) symmetric positive-definite control weight (scalar accepted).
      E: optional (n, n) nonsingular descriptor matrix (default identity).
      S: optional (n, m) cross weight (default 0).
      options: static :class:`~mpnc_jax.linalg.RiccatiOptions`.

    Returns:
      :class:`RiccatiSolution` with P the X of
      ``A'XE + E'XA - (E'XB + S) R^-1 (B'XE + S') + Q = 0`` (scipy's
      ``solve_continuous_are(A, B, Q, R, E, S)``), ``K = R^-1 (B'XE + S')``
      (``u = -K x``) and ``spectral_radius`` = rho of the balanced Cayley image of
      ``E^-1(A - BK)`` (< 1 iff Hurwitz). Differentiable in every argument (any
      order); vmappable; jittable.
    """
    args = _prepare("solve_care", A, B, Q, R, E, S, discrete=False)
    return _solve(*args, options=options, discrete=False)


def solve_dare(A, B, Q, R, *, E=None, S=None, options: RiccatiOptions = DEFAULT_OPTIONS) -> jax.Array:
    """Stabilizing solution X (n, n) of the DARE; NaN where not certified.

    Same convention as ``scipy.linalg.solve_discrete_are(A, B, Q, R, E, S)``. See
    :func:`solve_dare_certified` for the arguments, the certificate and the gain.
    """
    return solve_dare_certified(A, B, Q, R, E=E, S=S, options=options).P


def solve_care(A, B, Q, R, *, E=None, S=None, options: RiccatiOptions = DEFAULT_OPTIONS) -> jax.Array:
    """Stabilizing solution X (n, n) of the CARE; NaN where not certified.

    Same convention as ``scipy.linalg.solve_continuous_are(A, B, Q, R, E, S)``. See
    :func:`solve_care_certified`.
    """
    return solve_care_certified(A, B, Q, R, E=E, S=S, options=options).P
