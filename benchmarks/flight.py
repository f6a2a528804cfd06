"""Flight benchmark (issue 3, item 9): truth-model step, one SDRE flight, a vmapped batch, the peer.

Measured in one process, on the paper's test path at 20 ft/s (450 samples of 0.097 s):

* truth step: ``jax.jit(plant.step)`` (26 states, 2 RK4 substeps), median per call
  over many calls (dispatch overhead included; it is what a Python loop pays);
* one SDRE flight: :func:`mpnc_jax.flight.fly` with the whole flight as one compiled
  ``lax.scan`` (``jit_whole``); compile time from the first call, run time the
  median of later calls (compiled program reused);
* a vmapped batch of ``B`` flights (64; 8 in quick mode): the same SDRE controller
  (designed on the nominal plant) flying truth plants whose mass is perturbed
  uniformly in +-10% (nominal inertia), one vmapped program sharded over all devices
  (:func:`mpnc_jax.sharding.batch_map`; on one CPU device a plain ``jit(vmap)``;
  ``python -m benchmarks flight --cpu-devices 2`` splits it over two CPU devices, one
  per core); per-flight cost = batch time / B, against the single flight;
* the python-control peer: ``benchmarks.peers.python_control_sdre_flight(sc)`` if
  that module provides it (written by the peers benchmark), the same SDRE flight
  as a Python loop calling ``control.dlqr`` each step around our jitted step;
  skipped with a note otherwise;
* context rows: the same single flight and batch with the constant-gain LQ
  controller (no SDC evaluation, no Riccati solve), and a note with what the SDRE
  adds per sample, single and batched, and the batch ratio the SDRE flight could
  reach at most if its Riccati solves were free;
* memory: XLA memory analysis of the compiled single and batch programs, and the
  process peak RSS.

Goals (issue 3): one SDRE flight < 0.25 s; >= 5x faster than the python-control
loop; vmapped batch >= 10x cheaper per flight than a single flight.

Options: ``--steps N`` (fly the first N samples), ``--batch B``, ``--repeats R``.
"""
from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import RowStore, peak_rss_mb, time_fn, xla_cost, xla_memory_mb


def _spec(sc, steps, controller="sdre"):
    from mpnc_jax.systems.helicopter.scenario import flight_spec, make_controller

    spec = flight_spec(sc, make_controller(controller, sc))
    if steps is not None:
        spec = spec.replace(n_steps=int(min(steps, spec.n_steps)))
    return spec


def step_row(sc, number: int, repeats: int) -> dict:
    p = sc.plant
    u0 = jnp.zeros(p.n_u, sc.s0.dtype)
    step = jax.jit(p.step)
    t = time_fn(step, sc.s0, u0, repeats=repeats, number=number)
    c = step.lower(sc.s0, u0).compile()
    fl = xla_cost(c)
    return {"median_s": t["median_s"], "p95_s": t["p95_s"], "compile_s": t["first_s"],
            "per_flight_s": t["median_s"], "xla_flops": fl["flops"], "xla_transcendentals": fl["transcendentals"],
            "calls": number * repeats}


def single_row(sc, steps, repeats: int, controller="sdre") -> dict:
    from mpnc_jax.flight import flight_metrics, fly, fly_scan_jit

    spec = _spec(sc, steps, controller)
    first = fly(spec, sc.s0)
    runs = [fly(spec, sc.s0).wall_seconds for _ in range(repeats)]
    m = flight_metrics(first.records, first.final, sc.plant.dt, sc.plant.u_limits)
    compiled = fly_scan_jit.lower(spec, sc.s0, jax.random.PRNGKey(0)).compile()   # fly's cached program
    med = statistics.median(runs)
    return {"median_s": med, "p95_s": float(np.percentile(runs, 95)), "compile_s": first.compile_seconds,
            "per_flight_s": med, "n_steps": spec.n_steps, "cost": m["cost"], "crashed": m["crashed"],
            "xla_mem_mb": xla_memory_mb(compiled).get("total_mb", float("nan")),
            "real_time_factor": spec.n_steps * sc.plant.dt / med}


def _mass_flight(shared, mass):
    """One flight of ``shared = (spec, s0, key)`` on a truth plant of mass ``mass`` (slug)."""
    from mpnc_jax.flight import fly_scan

    spec, s0, key = shared
    truth = spec.truth.replace(params=spec.truth.params.replace(mass=mass))
    recs, _, final = fly_scan(spec.replace(truth=truth), s0, key)
    return jnp.sum(recs.cost), final.code


def batch_row(sc, steps, batch: int, repeats: int, seed: int = 0, controller="sdre") -> dict:
    """``batch`` flights as one program, vmapped and sharded over all devices
    (:func:`mpnc_jax.sharding.batch_map`; one device: a plain ``jit(vmap)``)."""
    from mpnc_jax.sharding import batch_map, batch_mesh, compiled_memory

    spec = _spec(sc, steps, controller)
    rng = np.random.default_rng(seed)
    m0 = float(sc.plant.params.mass)
    masses = m0 * (1.0 + rng.uniform(-0.1, 0.1, size=batch))
    shared = (spec, sc.s0, jax.random.PRNGKey(0))

    t0 = time.perf_counter()
    jax.block_until_ready(batch_map(_mass_flight, shared, masses))   # compile + first run
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        costs, codes = jax.block_until_ready(batch_map(_mass_flight, shared, masses))
        runs.append(time.perf_counter() - t0)
    med = statistics.median(runs)
    codes = np.asarray(codes)
    mem = compiled_memory(_mass_flight, shared, masses) or {}
    return {"median_s": med, "p95_s": float(np.percentile(runs, 95)), "compile_s": max(first - med, 0.0),
            "per_flight_s": med / batch, "batch": batch, "n_steps": spec.n_steps, "devices": batch_mesh().devices.size,
            "cost": float(np.median(np.asarray(costs))), "crashed_count": int((codes != 0).sum()),
            "xla_mem_mb": sum(mem.values()) / 2 ** 20 if mem else float("nan")}


def peer_row(sc, steps) -> dict:
    """The python-control loop from ``benchmarks.peers`` (ImportError if absent)."""
    import inspect

    from benchmarks.peers import python_control_sdre_flight  # noqa: PLC0415 - optional peer

    kw = {}
    params = inspect.signature(python_control_sdre_flight).parameters
    if "steps" in params:
        kw["steps"] = steps
    elif "n_steps" in params:
        kw["n_steps"] = steps
    res = python_control_sdre_flight(sc, **kw)
    if isinstance(res, dict):
        wall = next((float(res[k]) for k in ("run_seconds", "wall_seconds", "seconds", "median_s") if k in res), None)
        if wall is None:
            raise ValueError(f"python_control_sdre_flight returned no wall time: keys {sorted(res)}")
        row = {"median_s": wall, "per_flight_s": wall}
        for k in ("cost", "crashed", "n_steps"):
            if k in res:
                row[k] = res[k]
        return row
    wall = float(res)
    return {"median_s": wall, "per_flight_s": wall}


def options(quick: bool = False) -> argparse.ArgumentParser:
    """This benchmark's own options (the dispatcher adds --quick, --out, --cpu-devices)."""
    p = argparse.ArgumentParser(prog="python -m benchmarks flight", add_help=False)
    p.add_argument("--steps", type=int, default=20 if quick else None,
                   help="samples per flight (default: the whole path; quick 20)")
    p.add_argument("--batch", type=int, default=8 if quick else 64,
                   help="flights in the vmapped batch row (default 64; quick 8)")
    p.add_argument("--repeats", type=int, default=2 if quick else 5,
                   help="timed repeats after the compiling call (default 5; quick 2)")
    return p


def run(quick: bool = False, out=None, argv=()) -> dict:
    a = options(quick).parse_args(list(argv or []))
    from mpnc_jax.systems.helicopter.scenario import helicopter_scenario

    sc = helicopter_scenario(20.0)
    steps_s = a.steps if a.steps is not None else "all"
    base = {"speed_ftps": 20.0, "steps": steps_s}
    store = RowStore(out, "flight", progress_desc="flight", total=6)
    number = 20 if quick else 500
    r_step = store.run(f"truth step|{steps_s}", {"task": "truth step jit(plant.step)", **base},
                       lambda: step_row(sc, number, a.repeats if quick else 7))
    r_one = store.run(f"sdre single|{steps_s}", {"task": "SDRE flight jit(fly_scan)", **base},
                      lambda: single_row(sc, a.steps, a.repeats))
    n_dev = len(jax.devices())
    r_batch = store.run(f"sdre batch|{steps_s}|{a.batch}|devices={n_dev}",
                        {"task": f"SDRE batch vmap(fly_scan) B={a.batch} on {n_dev} device(s)", **base},
                        lambda: batch_row(sc, a.steps, a.batch, a.repeats))
    # context: the same single flight and batch with the constant-gain LQ controller
    # (no SDC evaluation, no Riccati solve): how far batching goes without the DARE
    r_lq1 = store.run(f"lq single|{steps_s}", {"task": "context: LQ flight jit(fly_scan) (no Riccati)", **base},
                      lambda: single_row(sc, a.steps, a.repeats, controller="lq"))
    r_lqb = store.run(f"lq batch|{steps_s}|{a.batch}|devices={n_dev}",
                      {"task": f"context: LQ batch B={a.batch} on {n_dev} device(s)", **base},
                      lambda: batch_row(sc, a.steps, a.batch, a.repeats, controller="lq"))
    notes = []
    try:
        import benchmarks.peers as _peers

        has_peer = hasattr(_peers, "python_control_sdre_flight")
        why = "benchmarks.peers has no python_control_sdre_flight"
    except ImportError as exc:
        has_peer, why = False, f"benchmarks.peers not importable ({exc})"
    if has_peer:
        r_peer = store.run(f"peer python-control|{steps_s}",
                           {"task": "python-control loop (control.dlqr per step)", **base},
                           lambda: peer_row(sc, a.steps))
    else:
        r_peer = {"task": "python-control loop (control.dlqr per step)", "status": "skipped", "error": why, **base}
        notes.append(f"python-control peer skipped: {why}")
    store.close()
    rows = [r_step, r_one, r_batch, r_peer, r_lq1, r_lqb]
    one = r_one.get("median_s") if r_one.get("status") == "ok" else None
    if one:
        r_one["goal"], r_one["met"] = "single flight < 0.25 s", one < 0.25
        r_one["ratio"] = 1.0
        if r_batch.get("status") == "ok":
            ratio = one / r_batch["per_flight_s"]
            r_batch["ratio"], r_batch["goal"], r_batch["met"] = ratio, "single / per-flight >= 10", ratio >= 10
        if r_lq1.get("status") == "ok" and r_lqb.get("status") == "ok":
            r_lqb["ratio"] = r_lq1["median_s"] / r_lqb["per_flight_s"]
            if r_batch.get("status") == "ok":
                # per flight-sample, what the SDRE adds over LQ (SDC + certified DARE), single and batched
                n = r_one.get("n_steps") or 450
                d1 = (one - r_lq1["median_s"]) / n
                db = (r_batch["per_flight_s"] - r_lqb["per_flight_s"]) / n
                notes.append(f"SDRE minus LQ per sample: single {d1 * 1e6:.0f} us, batched {db * 1e6:.0f} us per "
                             f"flight (ratio {d1 / db:.2f}); LQ per sample: single "
                             f"{r_lq1['median_s'] / n * 1e6:.0f} us, batched {r_lqb['per_flight_s'] / n * 1e6:.0f} us. "
                             f"With a free Riccati solve the SDRE batch ratio could reach at most "
                             f"{one / r_lqb['per_flight_s']:.1f}x on {n_dev} device(s).")
        if r_peer.get("status") == "ok":
            ratio = r_peer["median_s"] / one
            r_peer["ratio"], r_peer["goal"], r_peer["met"] = ratio, "peer / ours >= 5", ratio >= 5
    if r_step.get("status") == "ok":
        r_step["median_us"] = r_step["median_s"] * 1e6
        n = r_one.get("n_steps") or 450
        notes.append(f"truth step {r_step['median_s'] * 1e6:.1f} us per jitted call (dispatch included); "
                     f"x {n} steps = {r_step['median_s'] * n:.3f} s of pure stepping from Python; XLA flops per "
                     f"step {r_step['xla_flops']:.0f} (+{r_step['xla_transcendentals']:.0f} transcendentals).")
    notes += [
        f"{'QUICK: first ' + str(a.steps) + ' samples only' if quick else 'full test path'}; timings median of "
        f"{a.repeats} runs after a compiling one; ratio column: single / per-flight for the batch, peer / ours "
        "for the peer.",
        f"batch: B={a.batch} truth plants with mass perturbed in +-10% (SDRE designed on the nominal plant).",
        f"peak RSS {peak_rss_mb():.0f} MiB; CPU shared with other sessions (load average in each row).",
    ]
    columns = ["task", "status", "median_s", "p95_s", "per_flight_s", "compile_s", "ratio", "goal", "met",
               "cost", "xla_mem_mb"]
    return {"rows": rows, "columns": columns, "notes": notes}
