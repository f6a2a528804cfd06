"""Where an SDRE Riccati solve spends its time: ``python -m benchmarks.profile_dare [--single]``.

The DAREs of the 20 ft/s SDRE test flight (450 samples). Batched (default): each
sample's controller state copied into a batch of 64 (relative perturbation 1e-3),
solved as one ``lax.scan`` over the samples with a ``vmap`` over the batch inside (the
layout of a vmapped flight). ``--single``: one solve per sample in a ``lax.scan``, no
vmap (the layout of a single flight). Public API, the certificate's Lyapunov proof
(``riccati._lyapunov_proves``) and a local copy of an earlier spectral-radius loop: the
certified solve with the default :class:`~mpnc_jax.linalg.RiccatiOptions`, then with
settings switched off (no Newton step; no stability certificate either), the Lyapunov
proof alone (the certificate's stability test since session 11), the spectral-radius
estimate alone (reported as ``spectral_radius``; the earlier
one-normalization-per-squaring loop too), a Stein solve, one
Gauss-Jordan solve, and the design-model evaluation ``plant.sdc``. With ``--single``
also: the looped Gauss-Jordan solves (``unbatched="looped"``, the unbatched solve
before issue 14's item 5), and warm starts: one and two Newton-Kleinman steps from the
previous sample's P (gain, then a Stein solve), with their error against the certified
solve. Printed: microseconds per system, medians of 3 runs after a compiling one (the
machine is shared: compare rows of one run). Used for ``benchmarks/RESULTS.md``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from benchmarks._common import time_fn


def _spectral_radius_v0(M, squarings=40):
    """The estimate before issue 14's item 5: normalize before every squaring, fori_loop."""
    M = lax.stop_gradient(jnp.asarray(M))
    tiny = jnp.finfo(M.dtype).tiny

    def body(k, c):
        M, logr = c
        safe = jnp.maximum(jnp.linalg.norm(M), tiny)
        Mn = M / safe
        return Mn @ Mn, logr + jnp.log(safe) / (2.0 ** k)

    M, logr = lax.fori_loop(0, squarings, body, (M, jnp.zeros((), M.dtype)))
    logr = logr + jnp.log(jnp.maximum(jnp.linalg.norm(M), tiny)) / (2.0 ** squarings)
    return jnp.where(jnp.all(jnp.isfinite(M)), jnp.exp(logr), jnp.inf)


def main(batch: int = 64, single: bool = False) -> dict:
    jax.config.update("jax_enable_x64", True)
    from mpnc_jax.compile import jit
    from mpnc_jax.flight import fly
    from mpnc_jax.linalg import RiccatiOptions, gj_solve, solve_dare_certified, solve_stein, spectral_radius
    from mpnc_jax.linalg.riccati import _lyapunov_proves
    from mpnc_jax.linalg.solve import LU, small_solve
    from mpnc_jax.systems.helicopter.scenario import flight_spec, helicopter_scenario, make_controller

    sc = helicopter_scenario()
    p = sc.plant
    X = fly(flight_spec(sc, make_controller("sdre", sc)), sc.s0).records.x          # (T, 12)
    T = X.shape[0]
    Q, R = sc.weights.Q, sc.weights.R
    if single:
        XB = jnp.asarray(X)
        Phi, Gam = jax.jit(jax.vmap(p.sdc))(XB)                                     # (T, ...)
        per = 1
    else:
        rng = np.random.default_rng(0)
        XB = jnp.asarray(np.asarray(X)[:, None] * (1 + 1e-3 * rng.standard_normal((1, batch, X.shape[1]))))
        Phi, Gam = jax.jit(jax.vmap(jax.vmap(p.sdc)))(XB)                            # (T, B, ...)
        per = batch
    n = Gam.shape[-2]
    no_newton = RiccatiOptions(newton_steps=0)
    uncertified = RiccatiOptions(newton_steps=0, check_stability=False)
    looped_gj = RiccatiOptions(unbatched="looped")

    def over_samples(fn):
        inner = fn if single else jax.vmap(fn)
        return lambda *xs: lax.scan(lambda c, a: (c, inner(*a)), 0, xs)[1]

    def cert(opts):
        return lambda A, B: solve_dare_certified(A, B, Q, R, options=opts).P

    def closed_loop(A, B):
        K = solve_dare_certified(A, B, Q, R).K
        return A - B @ K

    parts = [
        ("certified DARE (default options)", cert(RiccatiOptions()), (Phi, Gam)),
        ("without the Newton step", cert(no_newton), (Phi, Gam)),
        ("uncertified (no Newton, no rho)", cert(uncertified), (Phi, Gam)),
    ]
    if single:
        parts.append(("certified, looped Gauss-Jordan (unbatched=looped)", cert(looped_gj), (Phi, Gam)))
    Acl = jax.jit(over_samples(closed_loop))(Phi, Gam)
    Pc = jax.jit(over_samples(cert(RiccatiOptions())))(Phi, Gam)
    margin = float(np.sqrt(np.finfo(np.float64).eps))
    lyap_elim = lambda A, X: _lyapunov_proves(A, X, margin, True)   # noqa: E731  (unrolled elimination)
    lyap_chol = lambda A, X: _lyapunov_proves(A, X, margin, LU)     # noqa: E731  (LAPACK Cholesky)
    lyap_ok = {}
    lyap_ok["elimination"] = bool(jnp.all(jax.jit(over_samples(lyap_elim))(Acl, Pc)))
    parts += [
        ("Lyapunov certificate alone (unrolled elimination)", lyap_elim, (Acl, Pc)),
    ]
    if single:   # LAPACK potrf only unbatched (no batched LAPACK factorization in vmapped programs)
        lyap_ok["cholesky"] = bool(jnp.all(jax.jit(over_samples(lyap_chol))(Acl, Pc)))
        parts.append(("Lyapunov certificate alone (LAPACK Cholesky)", lyap_chol, (Acl, Pc)))
    parts += [
        ("rho estimate alone (the reported spectral_radius)", spectral_radius, (Acl,)),
        ("rho certificate alone (earlier loop)", _spectral_radius_v0, (Acl,)),
        ("Stein solve (rho ~ 0.99 A)", lambda A, B: solve_stein(0.99 * A, Q), (Phi, Gam)),
        ("one Gauss-Jordan solve (n, 2n)", lambda A, B: gj_solve(jnp.eye(n) + A @ A.T, jnp.concatenate([A, A], 1),
                                                                unroll=not single), (Phi, Gam)),
        ("plant.sdc (design model)", p.sdc, (XB,)),
    ]
    out = {"batch": per, "samples": T, "single": single,
           **{f"lyapunov certificate passes ({k})": v for k, v in lyap_ok.items()}}
    if single:
        # warm start: Newton-Kleinman (Hewer) steps from the previous sample's certified P
        P = Pc
        P_prev = jnp.concatenate([P[:1], P[:-1]], axis=0)

        # timed unbatched (LU, as the single solve); the error check is vmapped (Gauss-Jordan:
        # no batched LAPACK LU in a vmapped program)
        def nk(A, B, P, method="lu"):
            K = small_solve(R + B.T @ P @ B, B.T @ P @ A, method)
            return solve_stein((A - B @ K).T, Q + K.T @ R @ K)

        def nk2(A, B, P, method="lu"):
            return nk(A, B, nk(A, B, P, method), method)

        for name, fn in (("warm start: 1 Newton-Kleinman step", nk), ("warm start: 2 Newton-Kleinman steps", nk2)):
            Pw = jax.jit(jax.vmap(lambda A, B, P, fn=fn: fn(A, B, P, False)))(Phi, Gam, P_prev)
            err = float(jnp.max(jnp.linalg.norm(Pw - P, axis=(1, 2)) / jnp.linalg.norm(P, axis=(1, 2))))
            out[name + " max rel error"] = err
            parts.append((f"{name} (max rel err {err:.1e})", fn, (Phi, Gam, P_prev)))
    # Q and R are arguments, not constants of the program: with them as constants XLA tried to
    # constant-fold R's elimination broadcast over all (450, 64) items ("Constant folding an
    # instruction is taking > 1s").
    its = jax.jit(lambda Phi, Gam, Q, R: jax.vmap(jax.vmap(lambda A, B: solve_dare_certified(A, B, Q, R).iterations))(
        Phi, Gam))(Phi[:, None] if single else Phi, Gam[:, None] if single else Gam, Q, R)
    out["doubling_iterations_median"] = float(jnp.median(its))
    print(f"{'single' if single else f'batch {batch}'} x {T} samples; doubling iterations median "
          f"{out['doubling_iterations_median']:.0f}; Lyapunov certificate passes on every sample: "
          f"{out['lyapunov certificate passes (elimination)']}")
    for name, fn, args in parts:
        t = time_fn(jit(over_samples(fn)), *args, repeats=3)["median_s"]
        out[name] = t / T / per * 1e6
        print(f"  {name:58s} {out[name]:7.2f} us per system", flush=True)
    return out


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(prog="python -m benchmarks.profile_dare", description=__doc__.strip(),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--single", action="store_true", help="one solve per sample, no vmap (default: batched)")
    ap.add_argument("--batch", type=int, default=64, help="batch size of the batched layout (default 64)")
    a = ap.parse_args()
    if a.batch < 1:
        ap.error(f"--batch must be >= 1, got {a.batch}")
    main(batch=a.batch, single=a.single)
