"""Where a batched SDRE solve spends its time: ``python -m benchmarks.profile_dare``.

The DAREs of the 20 ft/s SDRE test flight (450 samples), each sample's controller
state copied into a batch of 64 (relative perturbation 1e-3), solved as one
``lax.scan`` over the samples with a ``vmap`` over the batch inside (the layout of a
vmapped flight), on the CPU chunk path (unrolled Gauss-Jordan, as
:func:`mpnc_jax.linalg.batching.cpu_chunked` traces it). Printed: microseconds per
system for the whole certified core (``_dare_nodiff``: doubling + Newton step +
residual + spectral radius), then its parts, and the design-model evaluation
``plant.sdc``. Medians of 3 runs after a compiling one. Used for the issue-3 batch
analysis in ``benchmarks/RESULTS.md`` (session 3).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from benchmarks._common import time_fn


def main(batch: int = 64) -> dict:
    jax.config.update("jax_enable_x64", True)
    from mpnc_jax.compile import jit
    from mpnc_jax.flight import fly
    from mpnc_jax.linalg import riccati as ric
    from mpnc_jax.linalg.lyapunov import _smith
    from mpnc_jax.linalg.solve import gj_solve, unrolled
    from mpnc_jax.systems.helicopter.scenario import flight_spec, helicopter_scenario, make_controller

    sc = helicopter_scenario()
    p = sc.plant
    X = fly(flight_spec(sc, make_controller("sdre", sc)), sc.s0).records.x          # (T, 12)
    T = X.shape[0]
    rng = np.random.default_rng(0)
    XB = jnp.asarray(np.asarray(X)[:, None] * (1 + 1e-3 * rng.standard_normal((1, batch, X.shape[1]))))
    Phi, Gam = jax.jit(jax.vmap(jax.vmap(p.sdc)))(XB)                                # (T, B, ...)
    Q, R = sc.weights.Q, sc.weights.R
    tol = ric._default_tol(Phi.dtype)
    n, m = Gam.shape[-2:]

    def over_samples(fn):
        return lambda *xs: lax.scan(lambda c, a: (c, jax.vmap(fn)(*a)), 0, xs)[1]

    def sda(A, B):
        G = B @ gj_solve(R, B.T)
        return ric._sda(A, ric._sym(G), ric._sym(Q), tol, ric.MAXITER)

    parts = [
        ("certified core (_dare_nodiff)", lambda A, B: ric._dare_nodiff(A, B, Q, R), (Phi, Gam)),
        ("doubling + Newton step", lambda A, B: ric._dare_iterate(A, B, Q, R, tol, ric.MAXITER), (Phi, Gam)),
        ("doubling only", sda, (Phi, Gam)),
        ("spectral radius (40 squarings)", lambda A, B: ric.spectral_radius(A - B @ jnp.full((m, n), 1e-3)),
         (Phi, Gam)),
        ("Smith/Stein solve (rho ~ 0.99 A)", lambda A, B: _smith(0.99 * A, Q, 50), (Phi, Gam)),
        ("one Gauss-Jordan solve (n, 2n)", lambda A, B: gj_solve(jnp.eye(n) + A @ A.T, jnp.concatenate([A, A], 1)),
         (Phi, Gam)),
        ("plant.sdc (design model)", p.sdc, (XB,)),
    ]
    its = jax.jit(jax.vmap(jax.vmap(lambda A, B: ric._dare_nodiff(A, B, Q, R)[1])))(Phi, Gam)
    out = {"batch": batch, "samples": T, "doubling_iterations_median": float(jnp.median(its))}
    print(f"batch {batch} x {T} samples; doubling iterations median {out['doubling_iterations_median']:.0f}")
    for name, fn, args in parts:
        with unrolled():
            t = time_fn(jit(over_samples(fn)), *args, repeats=3)["median_s"]
        out[name] = t / T / batch * 1e6
        print(f"  {name:34s} {out[name]:7.2f} us per system", flush=True)
    return out


if __name__ == "__main__":
    main()
