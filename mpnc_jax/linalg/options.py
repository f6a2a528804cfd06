"""Solver settings as a value: :class:`RiccatiOptions` and its default instance.

Every setting of the Riccati, Stein/Lyapunov and chunked-batching code lives in
one frozen, hashable pytree with static fields only. It is passed explicitly
(``options=``) to :func:`~mpnc_jax.linalg.solve_dare`,
:func:`~mpnc_jax.linalg.solve_care` and their certified variants,
:func:`~mpnc_jax.linalg.solve_stein`, :func:`~mpnc_jax.linalg.solve_lyapunov`,
:func:`~mpnc_jax.control.dlqr`, :func:`~mpnc_jax.control.lqr` and the
:class:`~mpnc_jax.control.SDRE` design. Being static, a different options value
is a different compiled program (never a stale one); nothing is read from
module globals at trace time.

    from mpnc_jax.linalg import RiccatiOptions, solve_dare
    fast = RiccatiOptions(newton_steps=0, check_stability=False)   # uncertified
    P = solve_dare(A, B, Q, R, options=fast)
"""
from __future__ import annotations

from mpnc_jax import pytree

__all__ = ["RiccatiOptions", "DEFAULT_OPTIONS", "UNROLL_MAX", "FUSED_MAX"]

#: Largest dimension for which a Gauss-Jordan elimination is unrolled in Python
#: when ``RiccatiOptions.unroll`` is None (inside chunked vmapped batches).
UNROLL_MAX = 32

#: Largest dimension for which ``RiccatiOptions.unbatched = "fused"`` or ``"unrolled"``
#: applies (larger: LAPACK LU and library products). Single DAREs in a scan (c2d class,
#: ``m = n // 3``, session 16): fused 1.2-2.3x faster than LU for n = 4..15 on both jax
#: versions, but 1.5-5x slower for n = 16, 24 and 32 (and a fused 16 x 16 ``expm`` 2x slower):
#: the cap keeps to the sizes measured to gain, with a margin.
FUSED_MAX = 12

#: Values of :attr:`RiccatiOptions.unbatched`.
UNBATCHED_METHODS = ("fused", "unrolled", "lu", "looped")


def _static(default):
    return pytree.field(pytree_node=False, default=default)


class RiccatiOptions(pytree.PyTreeNode):
    """Settings of the Riccati / Stein / Lyapunov solvers (all static, hashable).

    Attributes:
      maxiter: cap on doubling (SDA / SDA-C) iterations.
      tol: relative increment at which the doubling stops, or one iteration earlier where
        its quadratic convergence predicts the next increment below ``tol``
        (``convergence.doubling_converged``); None: ``max(1e-14, 50 eps)``.
      newton_steps: Newton refinement steps after the doubling (residual-correction
        form; one takes ill-conditioned residuals from ~1e-10 to round-off).
      refine_tol: the refinement runs only where the doubling's normwise relative residual
        exceeds this (a residual at round-off is a backward-stable X already, which a
        correction computed at the same precision cannot improve); None: ``100 eps``.
        0 refines every solve. Batched solves skip it when no item of the batch needs it.
      fallback_newton: cap on Newton iterations of the fallback path, taken where the
        doubling breaks down (indefinite ``Q - S R^-1 S'``, singular ``R`` in the
        DARE): Newton from the gain of a regularized problem. 0 disables it.
      residual_tol: certificate bound on the normwise relative residual; None: sqrt(eps).
      check_stability: certificate includes the closed-loop stability test. False
        skips it (the DARE's Lyapunov proof and the spectral-radius estimate;
        ``spectral_radius`` is then 0): an *uncertified* solve, for experiments only.
      stability_margin: the closed loop must satisfy ``rho < 1 - margin`` (DARE:
        ``rho(A - BK)``; CARE: rho of a balanced Cayley image); None: sqrt(eps).
      rho_squarings: normalized squarings of the eig-free spectral-radius estimate (the
        reported ``spectral_radius``), and the most the certificate's Gelfand bound takes where
        its Lyapunov proof fails (it stops at the first power that proves the margin).
      smith_maxiter: cap on squared-Smith steps of Stein/Lyapunov solves (2^50 terms).
      cpu_chunk: vmapped batches larger than this run as ``lax.map`` over vmapped
        chunks on the CPU backend (``batching.py``); None: never chunk.
      unroll: Gauss-Jordan eliminations unrolled in Python (True), looped (False), or
        None: unrolled inside chunked vmapped batches for n <= UNROLL_MAX, looped otherwise.
      unbatched: with ``unroll=None``, how an *unbatched* (single) solve runs its
        eliminations and small products. ``"fused"`` (default): for ``n <= FUSED_MAX``
        (12), products written as broadcast multiply-reduce (``solve.small_matmul``),
        which XLA fuses into a few loop kernels instead of one library call (~0.7 us) per
        12 x 12 product, and solves by LAPACK LU; about as much to compile as ``"lu"``.
        ``"unrolled"``: the same, and the doubling's per-iteration solve an unrolled
        elimination, which XLA fuses too, so that the doubling loop holds no library call
        and XLA:CPU compiles it into one function (jaxlib 0.12 by default; jaxlib 0.10 with
        the 256 KiB threshold of :func:`mpnc_jax.xla_cpu.hoist_small_loops`). In a program
        of many solves it is faster (the helicopter flight's 450 DAREs in a scan, us per
        solve: 35.7 against 67.9 on jaxlib 0.10.2 at 256 KiB, 48.5 against 79.4 on jaxlib
        0.12.1; session 21), as a single call it is not (0.29 against 0.26 ms), and it costs ~0.2-1 s more compile time per program: a
        choice for controllers flown many times (the SDRE controller flown on its own,
        :data:`mpnc_jax.scenario.SDRE_FLIGHT_OPTIONS`). Larger ``n``: both as ``"lu"``.
        ``"lu"``: LAPACK LU (``jnp.linalg.solve``, 3 calls per solve) and library
        products. ``"looped"``: the looped elimination (``lax.fori_loop``), the smallest
        program. Batched (vmapped) solves never use LU or the fused products: the chunked
        vmap rule swaps in the Gauss-Jordan per-item function, so no vmapped program holds
        a batched ``getrf`` (the 2-thread CPU deadlock, ``solve.py``). The four agree to
        round-off (not bit-identical); speeds in ``benchmarks/RESULTS.md``, session 16.
    """

    maxiter: int = _static(60)
    tol: float | None = _static(None)
    newton_steps: int = _static(1)
    refine_tol: float | None = _static(None)
    fallback_newton: int = _static(40)
    residual_tol: float | None = _static(None)
    check_stability: bool = _static(True)
    stability_margin: float | None = _static(None)
    rho_squarings: int = _static(40)
    smith_maxiter: int = _static(50)
    cpu_chunk: int | None = _static(64)
    unroll: bool | None = _static(None)
    unbatched: str = _static("fused")

    def __post_init__(self):
        for name in ("maxiter", "newton_steps", "fallback_newton", "rho_squarings", "smith_maxiter"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"RiccatiOptions.{name} must be a non-negative int, got {v!r}")
        if self.cpu_chunk is not None and (not isinstance(self.cpu_chunk, int) or self.cpu_chunk < 1):
            raise ValueError(f"RiccatiOptions.cpu_chunk must be a positive int or None, got {self.cpu_chunk!r}")
        if self.unbatched not in UNBATCHED_METHODS:
            raise ValueError(f"RiccatiOptions.unbatched must be one of {UNBATCHED_METHODS}, got {self.unbatched!r}")
        for name in ("tol", "residual_tol", "stability_margin", "refine_tol"):
            v = getattr(self, name)
            if v is not None and not (float(v) >= 0.0):
                raise ValueError(f"RiccatiOptions.{name} must be >= 0 or None, got {v!r}")

    def unroll_for(self, n: int, batched: bool) -> bool:
        """Whether an (n, n) elimination is unrolled (``batched``: inside a chunked vmap rule)."""
        if self.unroll is not None:
            return bool(self.unroll)
        return bool(batched and n <= UNROLL_MAX)

    def solver_for(self, n: int, batched: bool):
        """Solve and product method (``solve.small_solve``, ``solve.small_matmul``) of an
        (n, n) system: ``"fused"`` or ``"lu"`` (unbatched only, see ``unbatched``) or the
        ``unroll`` bool of :meth:`unroll_for`."""
        if not batched and self.unroll is None:
            if self.unbatched in ("fused", "unrolled"):
                return self.unbatched if n <= FUSED_MAX else "lu"
            if self.unbatched == "lu":
                return "lu"
        return self.unroll_for(n, batched)


#: The default settings (the values the solvers had as module globals before).
DEFAULT_OPTIONS = RiccatiOptions()
