"""Riccati benchmark: pure-JAX SDA DARE / SDA-C CARE against scipy, same process.

Systems: the "c2d" class of ``shared/reference/riccati.md`` (random continuous
plant, zero-order hold at dt = 0.01, closed-loop spectral radius ~0.99, the
realistic SDRE case), n = 12, m = 4, random SPD Q and R. Measured:

* scipy ``solve_discrete_are`` / ``solve_continuous_are`` per call (a Python loop);
* ``jax.jit(solve_dare)`` single solve;
* ``jax.jit(jax.vmap(solve_dare))`` over a batch (per-solve time = batch time / N);
* ``jax.jit(jax.value_and_grad(loss))`` with ``loss = <W, P>``, gradients w.r.t.
  A, B, Q, R, single and batched.

Goals (issue 2): single jitted solve no slower than scipy's; vmapped batch >= 10x
scipy's per-solve throughput; value-and-grad <= 3x the solve alone. Issue 14 (item 5),
on the 2-core CPU: single DARE <= 0.15 ms and >= 8x scipy; batched <= 25 us per solve
and >= 48x scipy (the ``goal14``/``met14`` columns). A certified DARE of this size is
about 0.5 MFLOP, ~10 us at one AVX2 core's peak (``vs_arith``: per-solve time / 10 us).

Context rows: the single solve with ``RiccatiOptions(unbatched="looped")`` (the looped
pure-jnp elimination instead of LAPACK LU in the unbatched program), with
``unbatched="lu"`` (LU and library products: the default before session 16's fused
products) and with ``unbatched="unrolled"`` (the last two not in quick mode), timed
interleaved in the same process, so that each lever's before/after needs no second run.

Dispatch row: the same single solve in a child process started with
``jax_cpu_enable_async_dispatch=False`` (JAX reads it when the CPU client starts, so it
cannot be switched in this process): each call then runs on the calling thread instead
of being handed to a worker thread and waited for. For a ~0.2 ms program that hand-off is
a large share of the call (``benchmarks/RESULTS.md``, session 11). Not in quick mode.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sl

from benchmarks._common import time_fn
from mpnc_jax import solve_care, solve_dare, solve_dare_certified
from mpnc_jax.linalg import RiccatiOptions

#: The experiment of session 3 (formerly benchmarks/experiment_uncertified.py), as a value:
#: doubling only, no Newton step, no stability certificate. Not a shipped configuration.
UNCERTIFIED = RiccatiOptions(newton_steps=0, check_stability=False)
#: The unbatched solve as it was before issue 14's item 5: looped Gauss-Jordan, no LAPACK LU.
GJ_SINGLE = RiccatiOptions(unbatched="looped")
#: The unbatched solve of sessions 9-15: LAPACK LU and library products (before the fused products).
LU_SINGLE = RiccatiOptions(unbatched="lu")
#: Fused products and the doubling's elimination unrolled (the faster single solve on jax 0.12).
UNROLLED_SINGLE = RiccatiOptions(unbatched="unrolled")
#: Issue 14's arithmetic estimate of one certified DARE, n = 12, m = 4 (0.5 MFLOP at AVX2 peak).
ARITH_S = 10e-6


def _spd(rng, k):
    U, _ = np.linalg.qr(rng.normal(size=(k, k)))
    return (U * np.exp(rng.uniform(0.0, np.log(10.0), size=k))) @ U.T


def c2d_systems(count: int, n: int, m: int, seed: int = 0, dt: float = 0.01):
    """``count`` c2d-class (A, B, Q, R) stacked as numpy arrays; also the continuous (Ac, Bc)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        Ac = rng.normal(size=(n, n))
        Bc = rng.normal(size=(n, m))
        M = np.zeros((n + m, n + m))
        M[:n, :n], M[:n, n:] = Ac, Bc
        E = sl.expm(dt * M)
        out.append((E[:n, :n], E[:n, n:], _spd(rng, n), _spd(rng, m), Ac - 2.0 * np.eye(n), Bc))
    return tuple(np.stack(x) for x in zip(*out))


def _loadavg() -> str:
    try:
        import os

        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def _interleaved(fns, args, repeats: int, number: int) -> list[dict]:
    """``time_fn`` statistics for several functions of the same arguments, their samples
    taken in turn (first, compiling calls timed apart)."""
    firsts, samples = [], [[] for _ in fns]
    for fn in fns:
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        firsts.append(time.perf_counter() - t0)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            for _ in range(number):
                out = fn(*args)
            jax.block_until_ready(out)
            samples[i].append((time.perf_counter() - t0) / number)
    return [{"first_s": f, "median_s": float(np.median(v)), "p95_s": float(np.percentile(v, 95)),
             "min_s": min(v), "repeats": repeats} for f, v in zip(firsts, samples)]


def _scipy_loop(fn, systems, k):
    times = []
    for i in range(k):
        t0 = time.perf_counter()
        fn(*(s[i] for s in systems))
        times.append(time.perf_counter() - t0)
    return times


def single_stats(n: int, m: int, repeats: int, number: int, dtype: str = "float64") -> dict:
    """``_interleaved`` statistics of ``jit(solve_dare)`` on the benchmark's first system
    (:func:`c2d_systems` draws its systems in order: the first does not depend on the count)."""
    A, B, Q, R, _, _ = c2d_systems(1, n, m)
    args1 = tuple(jnp.asarray(x[0], dtype) for x in (A, B, Q, R))
    return _interleaved([jax.jit(solve_dare)], args1, repeats=repeats, number=number)[0]


def _single_sync_dispatch(n: int, m: int, repeats: int, number: int, dtype: str) -> dict | None:
    """:func:`single_stats` in a child process with synchronous CPU dispatch (None if it failed)."""
    code = ("import json, jax; jax.config.update('jax_cpu_enable_async_dispatch', False); "
            "jax.config.update('jax_enable_x64', True); from benchmarks.riccati import single_stats; "
            f"print(json.dumps(single_stats({n}, {m}, {repeats}, {number}, {dtype!r})))")
    root = str(Path(__file__).resolve().parent.parent)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=env)
        return json.loads(r.stdout.strip().splitlines()[-1]) if r.returncode == 0 else None
    except (OSError, subprocess.TimeoutExpired, ValueError, IndexError):
        return None


def run(quick: bool = False, dtype: str = "float64") -> dict:
    """``dtype``: of the JAX solves (the systems are drawn in float64 and cast); scipy's
    reference solves run in float64 whatever it is."""
    # quick: tiny n keeps the unrolled Gauss-Jordan (and so the compiles) small.
    n, m = (2, 1) if quick else (12, 4)
    batch = 8 if quick else 1000
    n_scipy = 5 if quick else 200
    repeats = 2 if quick else 7
    number = 1 if quick else 20

    A, B, Q, R, Ac, Bc = c2d_systems(batch, n, m)
    W = np.random.default_rng(1).normal(size=(batch, n, n))
    jA, jB, jQ, jR, jAc, jBc, jW = (jnp.asarray(x, dtype) for x in (A, B, Q, R, Ac, Bc, W))

    # ---- scipy, per call, same process
    sd = np.median(_scipy_loop(sl.solve_discrete_are, (A, B, Q, R), n_scipy))
    sc = np.median(_scipy_loop(sl.solve_continuous_are, (Ac, Bc, Q, R), n_scipy))

    # ---- JAX
    def loss_d(A, B, Q, R, W):
        return jnp.sum(W * solve_dare(A, B, Q, R))

    vg = jax.value_and_grad(loss_d, argnums=(0, 1, 2, 3))
    single = jax.jit(solve_dare)
    single_gj = jax.jit(lambda A, B, Q, R: solve_dare(A, B, Q, R, options=GJ_SINGLE))
    single_lu = jax.jit(lambda A, B, Q, R: solve_dare(A, B, Q, R, options=LU_SINGLE))
    single_un = jax.jit(lambda A, B, Q, R: solve_dare(A, B, Q, R, options=UNROLLED_SINGLE))
    single_c = jax.jit(solve_care)
    batched = jax.jit(jax.vmap(solve_dare))
    batched_c = jax.jit(jax.vmap(solve_care))
    batched_unc = jax.jit(jax.vmap(lambda A, B, Q, R: solve_dare(A, B, Q, R, options=UNCERTIFIED)))
    vg_single = jax.jit(vg)
    vg_batched = jax.jit(jax.vmap(vg))

    args1 = (jA[0], jB[0], jQ[0], jR[0])
    # the single-solve variants are timed interleaved (sample by sample), so that the
    # load of a shared machine drifting during the run hits all alike
    # (quick mode, CI's smoke test: the first two only; each variant is a compile)
    variants = [single, single_gj] if quick else [single, single_gj, single_lu, single_un]
    t_single, t_single_gj, *t_more = _interleaved(variants, args1, repeats=repeats, number=number)
    t_single_c = time_fn(single_c, jAc[0], jBc[0], jQ[0], jR[0], repeats=repeats, number=number)
    t_batch = time_fn(batched, jA, jB, jQ, jR, repeats=repeats)
    t_batch_c = time_fn(batched_c, jAc, jBc, jQ, jR, repeats=repeats)
    t_batch_unc = time_fn(batched_unc, jA, jB, jQ, jR, repeats=repeats)
    t_vg1 = time_fn(vg_single, *args1, jW[0], repeats=repeats, number=number)
    t_vgb = time_fn(vg_batched, jA, jB, jQ, jR, jW, repeats=repeats)
    t_sync = None if quick else _single_sync_dispatch(n, m, repeats, number, dtype)

    # ---- accuracy / certificate on the batch
    sol = jax.jit(jax.vmap(solve_dare_certified))(jA, jB, jQ, jR)
    k_ref = min(batch, 50)
    Pref = np.stack([sl.solve_discrete_are(A[i], B[i], Q[i], R[i]) for i in range(k_ref)])
    err = np.linalg.norm(np.asarray(sol.P[:k_ref]) - Pref, axis=(1, 2)) / np.linalg.norm(Pref, axis=(1, 2))

    ms = 1e3
    # the arithmetic estimate is for n = 12, m = 4 only (quick mode: none)
    va = (lambda t: t / ARITH_S) if (n, m) == (12, 4) else (lambda t: "")
    per_b = t_batch["median_s"] / batch
    per_bc = t_batch_c["median_s"] / batch
    per_vgb = t_vgb["median_s"] / batch
    rows = [
        {"task": "DARE single: scipy per call", "n": n, "m": m, "batch": 1,
         "per_solve_ms": sd * ms, "compile_s": 0.0, "ratio": 1.0, "goal": "reference", "met": ""},
        {"task": "DARE single: jax.jit(solve_dare)", "n": n, "m": m, "batch": 1,
         "per_solve_ms": t_single["median_s"] * ms, "p95_ms": t_single["p95_s"] * ms,
         "compile_s": t_single["first_s"], "ratio": t_single["median_s"] / sd,
         "goal": "jax/scipy <= 1", "met": t_single["median_s"] <= sd,
         "goal14": "<= 0.15 ms and scipy/jax >= 8",
         "met14": t_single["median_s"] <= 0.15e-3 and sd / t_single["median_s"] >= 8,
         "vs_arith": va(t_single["median_s"])},
        *([] if t_sync is None else [
            {"task": "DARE single, synchronous dispatch (child process, jax_cpu_enable_async_dispatch=False)",
             "n": n, "m": m, "batch": 1, "per_solve_ms": t_sync["median_s"] * ms, "p95_ms": t_sync["p95_s"] * ms,
             "compile_s": t_sync["first_s"], "ratio": t_sync["median_s"] / sd,
             "goal": "jax/scipy <= 1", "met": t_sync["median_s"] <= sd,
             "goal14": "<= 0.15 ms and scipy/jax >= 8",
             "met14": t_sync["median_s"] <= 0.15e-3 and sd / t_sync["median_s"] >= 8,
             "vs_arith": va(t_sync["median_s"])}]),
        {"task": "context: DARE single, looped Gauss-Jordan (unbatched='looped')", "n": n, "m": m, "batch": 1,
         "per_solve_ms": t_single_gj["median_s"] * ms, "p95_ms": t_single_gj["p95_s"] * ms,
         "compile_s": t_single_gj["first_s"], "ratio": t_single_gj["median_s"] / sd,
         "goal": "before (issue 14)", "met": ""},
        *[{"task": f"context: DARE single, {label} (unbatched={name!r})", "n": n, "m": m, "batch": 1,
           "per_solve_ms": t["median_s"] * ms, "p95_ms": t["p95_s"] * ms, "compile_s": t["first_s"],
           "ratio": t["median_s"] / sd, "goal": goal, "met": "", "vs_arith": va(t["median_s"])}
          for t, (label, name, goal) in zip(t_more, (("LU and library products", "lu", "before (session 16)"),
                                                     ("fused, elimination unrolled", "unrolled", "option")))],
        {"task": "DARE batch: jit(vmap(solve_dare))", "n": n, "m": m, "batch": batch,
         "per_solve_ms": per_b * ms, "p95_ms": t_batch["p95_s"] / batch * ms,
         "compile_s": t_batch["first_s"], "ratio": sd / per_b,
         "goal": "scipy/jax >= 10", "met": sd / per_b >= 10,
         "goal14": "<= 0.025 ms and scipy/jax >= 48", "met14": per_b <= 25e-6 and sd / per_b >= 48,
         "vs_arith": va(per_b), "batch_to_single": t_single["median_s"] / per_b},
        {"task": "DARE batch, uncertified (RiccatiOptions)", "n": n, "m": m, "batch": batch,
         "per_solve_ms": t_batch_unc["median_s"] / batch * ms, "p95_ms": t_batch_unc["p95_s"] / batch * ms,
         "compile_s": t_batch_unc["first_s"], "ratio": sd / (t_batch_unc["median_s"] / batch),
         "goal": "experiment (bound)", "met": "", "vs_arith": va(t_batch_unc["median_s"] / batch)},
        {"task": "DARE value_and_grad single", "n": n, "m": m, "batch": 1,
         "per_solve_ms": t_vg1["median_s"] * ms, "p95_ms": t_vg1["p95_s"] * ms,
         "compile_s": t_vg1["first_s"], "ratio": t_vg1["median_s"] / t_single["median_s"],
         "goal": "vg/solve <= 3", "met": t_vg1["median_s"] <= 3 * t_single["median_s"]},
        {"task": "DARE value_and_grad batch", "n": n, "m": m, "batch": batch,
         "per_solve_ms": per_vgb * ms, "p95_ms": t_vgb["p95_s"] / batch * ms,
         "compile_s": t_vgb["first_s"], "ratio": per_vgb / per_b,
         "goal": "vg/solve <= 3", "met": per_vgb <= 3 * per_b},
        {"task": "CARE single: scipy per call", "n": n, "m": m, "batch": 1,
         "per_solve_ms": sc * ms, "compile_s": 0.0, "ratio": 1.0, "goal": "reference", "met": ""},
        {"task": "CARE single: jax.jit(solve_care)", "n": n, "m": m, "batch": 1,
         "per_solve_ms": t_single_c["median_s"] * ms, "p95_ms": t_single_c["p95_s"] * ms,
         "compile_s": t_single_c["first_s"], "ratio": t_single_c["median_s"] / sc,
         "goal": "jax/scipy <= 1", "met": t_single_c["median_s"] <= sc},
        {"task": "CARE batch: jit(vmap(solve_care))", "n": n, "m": m, "batch": batch,
         "per_solve_ms": per_bc * ms, "p95_ms": t_batch_c["p95_s"] / batch * ms,
         "compile_s": t_batch_c["first_s"], "ratio": sc / per_bc,
         "goal": "scipy/jax >= 10", "met": sc / per_bc >= 10},
    ]
    notes = [
        f"DARE batch certified: {int(np.sum(np.asarray(sol.ok)))}/{batch}; SDA iterations "
        f"median {int(np.median(np.asarray(sol.iterations)))}, max {int(np.max(np.asarray(sol.iterations)))}; "
        f"max ||P - P_scipy||/||P_scipy|| over {k_ref}: {err.max():.2e}",
        "ratio column: single rows jax/scipy time; batch rows scipy per-call / jax per-solve "
        "(throughput gain); value_and_grad rows vg time / solve time. vs_arith: per-solve time / "
        "10 us (issue 14's estimate: 0.5 MFLOP at one AVX2 core's peak); batch_to_single: single "
        "solve time / batched per-solve time.",
        f"single solve: LAPACK LU {t_single['median_s'] * ms:.3f} ms vs looped Gauss-Jordan "
        f"{t_single_gj['median_s'] * ms:.3f} ms ({t_single_gj['median_s'] / t_single['median_s']:.2f}x); "
        f"load average {_loadavg()}.",
        ("single solve with synchronous dispatch: not run (quick mode)" if quick else
         "single solve with synchronous dispatch: the child process failed" if t_sync is None else
         f"single solve with synchronous dispatch (child process): {t_sync['median_s'] * ms:.3f} ms against "
         f"{t_single['median_s'] * ms:.3f} ms here ({t_single['median_s'] / t_sync['median_s']:.2f}x)"),
        f"dtype of the JAX solves: {sol.P.dtype} (scipy: float64).",
        f"scipy: median of {n_scipy} calls; jax: median of {repeats} samples "
        f"({number} calls each for single rows); first (compiling) call excluded.",
    ]
    columns = ["task", "n", "m", "batch", "per_solve_ms", "p95_ms", "compile_s", "ratio", "goal", "met",
               "goal14", "met14", "vs_arith", "batch_to_single"]
    return {"rows": rows, "columns": columns, "notes": notes}
