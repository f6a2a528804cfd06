"""Where a batched SDRE solve spends its time: ``python -m benchmarks.profile_dare``.

The DAREs of the 20 ft/s SDRE test flight (450 samples), each sample's controller
state copied into a batch of 64 (relative perturbation 1e-3), solved as one
``lax.scan`` over the samples with a ``vmap`` over the batch inside (the layout of a
vmapped flight). Public API only: the certified solve with the default
:class:`~mpnc_jax.linalg.RiccatiOptions`, then with settings switched off (no
Newton step; no stability certificate either), a Stein solve, one unrolled
Gauss-Jordan solve, and the design-model evaluation ``plant.sdc``. Printed:
microseconds per system. Medians of 3 runs after a compiling one. Used for the issue-3 batch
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
    from mpnc_jax.linalg import RiccatiOptions, gj_solve, solve_dare_certified, solve_stein
    from mpnc_jax.systems.helicopter.scenario import flight_spec, helicopter_scenario, make_controller

    sc = helicopter_scenario()
    p = sc.plant
    X = fly(flight_spec(sc, make_controller("sdre", sc)), sc.s0).records.x          # (T, 12)
    T = X.shape[0]
    rng = np.random.default_rng(0)
    XB = jnp.asarray(np.asarray(X)[:, None] * (1 + 1e-3 * rng.standard_normal((1, batch, X.shape[1]))))
    Phi, Gam = jax.jit(jax.vmap(jax.vmap(p.sdc)))(XB)                                # (T, B, ...)
    Q, R = sc.weights.Q, sc.weights.R
    n = Gam.shape[-2]
    no_newton = RiccatiOptions(newton_steps=0)
    uncertified = RiccatiOptions(newton_steps=0, check_stability=False)

    def over_samples(fn):
        return lambda *xs: lax.scan(lambda c, a: (c, jax.vmap(fn)(*a)), 0, xs)[1]

    parts = [
        ("certified DARE (default options)", lambda A, B: solve_dare_certified(A, B, Q, R).P, (Phi, Gam)),
        ("without the Newton step", lambda A, B: solve_dare_certified(A, B, Q, R, options=no_newton).P, (Phi, Gam)),
        ("uncertified (no Newton, no rho)", lambda A, B: solve_dare_certified(A, B, Q, R, options=uncertified).P,
         (Phi, Gam)),
        ("Stein solve (rho ~ 0.99 A)", lambda A, B: solve_stein(0.99 * A, Q), (Phi, Gam)),
        ("one Gauss-Jordan solve (n, 2n)", lambda A, B: gj_solve(jnp.eye(n) + A @ A.T, jnp.concatenate([A, A], 1),
                                                                unroll=True), (Phi, Gam)),
        ("plant.sdc (design model)", p.sdc, (XB,)),
    ]
    its = jax.jit(jax.vmap(jax.vmap(lambda A, B: solve_dare_certified(A, B, Q, R).iterations)))(Phi, Gam)
    out = {"batch": batch, "samples": T, "doubling_iterations_median": float(jnp.median(its))}
    print(f"batch {batch} x {T} samples; doubling iterations median {out['doubling_iterations_median']:.0f}")
    for name, fn, args in parts:
        t = time_fn(jit(over_samples(fn)), *args, repeats=3)["median_s"]
        out[name] = t / T / batch * 1e6
        print(f"  {name:34s} {out[name]:7.2f} us per system", flush=True)
    return out


if __name__ == "__main__":
    main()
