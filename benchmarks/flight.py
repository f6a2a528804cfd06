"""Flight benchmark (issue 3, item 9): truth-model step, one SDRE flight, a vmapped batch, the peer.

Measured in one process, on a registered system's scenario (``--system NAME``; default
the helicopter on the paper's test path at 20 ft/s, 450 samples of 0.097 s):

* truth step: ``jax.jit(truth.step)`` (helicopter: 26 states, 2 RK4 substeps), median per call
  over many calls (dispatch overhead included; it is what a Python loop pays);
* one SDRE flight: :func:`mpnc_jax.flight.fly` with the whole flight as one compiled
  ``lax.scan`` (``jit_whole``); compile time from the first call, run time the
  median of later calls (compiled program reused);
* a vmapped batch of ``B`` flights (64; 8 in quick mode): the same SDRE controller
  (designed on the nominal plant) flying truth plants whose mass is perturbed
  uniformly in +-10% (nominal inertia; a plant without a mass: initial states perturbed
  by 1e-3), one vmapped program sharded over all devices
  (:func:`mpnc_jax.sharding.batch_map`; on one CPU device a plain ``jit(vmap)``;
  ``python -m benchmarks flight --cpu-devices 2`` splits it over two CPU devices, one
  per core); per-flight cost = batch time / B, against the single flight;
* the python-control peer: ``benchmarks.peers.python_control_sdre_flight(sc)``, the
  same SDRE flight as a Python loop calling ``control.dlqr`` each step around our
  jitted step; skipped with a note when python-control is not installed;
* context rows: the same single flight and batch with the constant-gain LQ
  controller (no SDC evaluation, no Riccati solve), and a note with what the SDRE
  adds per sample, single and batched, and the batch ratio the SDRE flight could
  reach at most if its Riccati solves were free;
* memory: XLA memory analysis of the compiled single and batch programs, and the
  process peak RSS.

Goals (issue 3): one SDRE flight < 0.25 s; >= 5x faster than the python-control
loop; vmapped batch >= 10x cheaper per flight than a single flight.

Options: ``--system NAME``, ``--speed V``, ``--steps N`` (fly the first N samples),
``--batch B``, ``--repeats R``.
"""
from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import (RowStore, add_system_options, describe_system, load_scenario, peak_rss_mb,
                                time_fn, xla_cost, xla_memory_mb)


def _spec(sc, steps, controller="sdre"):
    from mpnc_jax.scenario import flight_spec, make_controller

    return flight_spec(sc, make_controller(controller, sc), None if steps is None else min(int(steps), sc.n_steps))


def step_row(sc, number: int, repeats: int) -> dict:
    p = sc.truth
    u0 = jnp.zeros(p.n_u, sc.s0.dtype)
    step = jax.jit(p.step)
    t = time_fn(step, sc.s0, u0, repeats=repeats, number=number)
    c = step.lower(sc.s0, u0).compile()
    fl = xla_cost(c)
    return {"median_s": t["median_s"], "p95_s": t["p95_s"], "compile_s": t["first_s"],
            "per_flight_s": t["median_s"], "xla_flops": fl["flops"], "xla_transcendentals": fl["transcendentals"],
            "calls": number * repeats}


def single_row(sc, steps, repeats: int, controller="sdre") -> dict:
    from mpnc_jax.compile import aot
    from mpnc_jax.flight import flight_metrics, fly, fly_scan_jit

    spec = _spec(sc, steps, controller)
    first = fly(spec, sc.s0)
    runs = [fly(spec, sc.s0).wall_seconds for _ in range(repeats)]
    m = flight_metrics(first.records, first.final, spec)
    compiled, _ = aot(fly_scan_jit, spec, sc.s0, jax.random.PRNGKey(0))   # fly's executable (nothing recompiles)
    med = statistics.median(runs)
    return {"median_s": med, "p95_s": float(np.percentile(runs, 95)), "compile_s": first.compile_seconds,
            "per_flight_s": med, "n_steps": spec.n_steps, "cost": m["cost"], "crashed": m["crashed"],
            "flown_dtype": str(first.records.x.dtype),
            "xla_mem_mb": xla_memory_mb(compiled).get("total_mb", float("nan")),
            "real_time_factor": spec.n_steps * float(sc.model.dt) / med}


def nominal_mass(truth):
    """The truth plant's mass (a leaf ``params.mass`` or ``mass``), or None if it has none."""
    params = getattr(truth, "params", None)
    if params is not None and hasattr(params, "mass"):
        return float(params.mass)
    if hasattr(truth, "mass"):
        return float(truth.mass)
    return None


def with_mass(truth, mass):
    """``truth`` with its mass (``params.mass`` or ``mass``, see :func:`nominal_mass`) replaced."""
    params = getattr(truth, "params", None)
    if params is not None and hasattr(params, "mass"):
        return truth.replace(params=params.replace(mass=mass))
    return truth.replace(mass=mass)


def _mass_flight(shared, mass):
    """One flight of ``shared = (spec, s0, key)`` on a truth plant of mass ``mass``."""
    from mpnc_jax.flight import fly_scan

    spec, s0, key = shared
    recs, _, final = fly_scan(spec.replace(truth=with_mass(spec.truth, mass)), s0, key)
    return jnp.sum(recs.cost), final.code


def _offset_flight(shared, ds):
    """One flight of ``shared = (spec, s0, key)`` from the initial truth state ``s0 + ds``."""
    from mpnc_jax.flight import fly_scan

    spec, s0, key = shared
    recs, _, final = fly_scan(spec, s0 + ds, key)
    return jnp.sum(recs.cost), final.code


def batch_row(sc, steps, batch: int, repeats: int, seed: int = 0, controller="sdre") -> dict:
    """``batch`` flights as one program, vmapped and sharded over all devices
    (:func:`mpnc_jax.sharding.batch_map`; one device: a plain ``jit(vmap)``).

    The truth plants' mass is perturbed uniformly in +-10% (controller designed on the
    nominal plant); a truth plant without a mass starts instead from initial truth
    states perturbed by 1e-3 (relative, per component, at least 1e-3 absolute).
    """
    from mpnc_jax.sharding import batch_map, batch_mesh, compiled_memory

    spec = _spec(sc, steps, controller)
    rng = np.random.default_rng(seed)
    m0 = nominal_mass(sc.truth)
    if m0 is not None:
        fn, items, perturbed = _mass_flight, m0 * (1.0 + rng.uniform(-0.1, 0.1, size=batch)), "mass +-10%"
    else:
        s0 = np.asarray(sc.s0)
        items = rng.uniform(-1e-3, 1e-3, size=(batch, s0.size)) * np.maximum(np.abs(s0), 1.0)
        fn, perturbed = _offset_flight, "initial state +-1e-3"
    items = np.asarray(items, dtype=sc.s0.dtype)   # no float64 leaf in a float32 flight
    shared = (spec, sc.s0, jax.random.PRNGKey(0))

    t0 = time.perf_counter()
    jax.block_until_ready(batch_map(fn, shared, items))   # compile + first run
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        costs, codes = jax.block_until_ready(batch_map(fn, shared, items))
        runs.append(time.perf_counter() - t0)
    med = statistics.median(runs)
    codes = np.asarray(codes)
    mem = compiled_memory(fn, shared, items) or {}
    return {"median_s": med, "p95_s": float(np.percentile(runs, 95)), "compile_s": max(first - med, 0.0),
            "per_flight_s": med / batch, "batch": batch, "n_steps": spec.n_steps, "devices": batch_mesh().devices.size,
            "cost": float(np.median(np.asarray(costs))), "crashed_count": int((codes != 0).sum()),
            "flown_dtype": str(costs.dtype),
            "xla_mem_mb": sum(mem.values()) / 2 ** 20 if mem else float("nan"), "perturbed": perturbed}


def peer_row(sc, steps) -> dict:
    """The python-control loop of :func:`benchmarks.peers.python_control_sdre_flight`
    (ImportError when python-control is not installed)."""
    from benchmarks.peers import python_control_sdre_flight

    res = python_control_sdre_flight(sc, None if steps is None else min(int(steps), sc.n_steps))
    wall = float(res["wall_seconds"])
    return {"median_s": wall, "per_flight_s": wall, "cost": res["cost"], "crashed": res["crashed"],
            "n_steps": res["scored_steps"]}


def options(quick: bool = False) -> argparse.ArgumentParser:
    """This benchmark's own options (the dispatcher adds --quick, --out, --cpu-devices)."""
    p = argparse.ArgumentParser(prog="python -m benchmarks flight", add_help=False)
    add_system_options(p)
    p.add_argument("--steps", type=int, default=20 if quick else None,
                   help="samples per flight (default: the whole path; quick 20)")
    p.add_argument("--batch", type=int, default=8 if quick else 64,
                   help="flights in the vmapped batch row (default 64; quick 8)")
    p.add_argument("--repeats", type=int, default=2 if quick else 5,
                   help="timed repeats after the compiling call (default 5; quick 2)")
    return p


def run(quick: bool = False, out=None, argv=(), dtype: str = "float64") -> dict:
    """``dtype``: of the timed flights (the scenario is built in float64, then its floating-point
    leaves cast: :func:`mpnc_jax.pytree.cast_floating`); the python-control peer flies float64."""
    from mpnc_jax.pytree import cast_floating

    a = options(quick).parse_args(list(argv or []))
    _, sc64, sys_settings = load_scenario(a.system, a.speed)
    sc = sc64 if dtype == "float64" else cast_floating(sc64, jnp.dtype(dtype))
    steps_s = a.steps if a.steps is not None else "all"
    sys_settings = {**sys_settings, "dtype": dtype}
    base = {**sys_settings, "steps": steps_s}
    # row keys: the samples and the system, so that runs of two systems never mix on resume
    key_s = f"{steps_s}|" + "|".join(f"{k}={v}" for k, v in sys_settings.items())
    store = RowStore(out, "flight", progress_desc="flight", total=6)
    number = 20 if quick else 500
    r_step = store.run(f"truth step|{key_s}", {"task": "truth step jit(truth.step)", **base},
                       lambda: step_row(sc, number, a.repeats if quick else 7))
    r_one = store.run(f"sdre single|{key_s}", {"task": "SDRE flight jit(fly_scan)", **base},
                      lambda: single_row(sc, a.steps, a.repeats))
    n_dev = len(jax.devices())
    r_batch = store.run(f"sdre batch|{key_s}|{a.batch}|devices={n_dev}",
                        {"task": f"SDRE batch vmap(fly_scan) B={a.batch} on {n_dev} device(s)", **base},
                        lambda: batch_row(sc, a.steps, a.batch, a.repeats))
    # context: the same single flight and batch with the constant-gain LQ controller
    # (no SDC evaluation, no Riccati solve): how far batching goes without the DARE
    r_lq1 = store.run(f"lq single|{key_s}", {"task": "context: LQ flight jit(fly_scan) (no Riccati)", **base},
                      lambda: single_row(sc, a.steps, a.repeats, controller="lq"))
    r_lqb = store.run(f"lq batch|{key_s}|{a.batch}|devices={n_dev}",
                      {"task": f"context: LQ batch B={a.batch} on {n_dev} device(s)", **base},
                      lambda: batch_row(sc, a.steps, a.batch, a.repeats, controller="lq"))
    notes = []
    try:
        import control  # noqa: F401 - the peer's package

        has_peer, why = True, ""
    except ImportError as exc:
        has_peer, why = False, f"python-control not installed ({exc}); pip install -e '.[peers]'"
    if has_peer:
        r_peer = store.run(f"peer python-control|{key_s}",
                           {"task": "python-control loop (control.dlqr per step)", **base},
                           lambda: peer_row(sc64, a.steps))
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
                n = r_one.get("n_steps") or sc.n_steps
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
        n = r_one.get("n_steps") or sc.n_steps
        notes.append(f"truth step {r_step['median_s'] * 1e6:.1f} us per jitted call (dispatch included); "
                     f"x {n} steps = {r_step['median_s'] * n:.3f} s of pure stepping from Python; XLA flops per "
                     f"step {r_step['xla_flops']:.0f} (+{r_step['xla_transcendentals']:.0f} transcendentals).")
    notes += [
        f"{describe_system(sys_settings)}: "
        f"{'QUICK: first ' + str(a.steps) + ' samples only' if quick else 'the whole task'}; timings median of "
        f"{a.repeats} runs after a compiling one; ratio column: single / per-flight for the batch, peer / ours "
        "for the peer.",
        f"batch: B={a.batch} truth plants, {r_batch.get('perturbed', 'mass +-10%')} (controller designed on the "
        "nominal plant).",
        f"peak RSS {peak_rss_mb():.0f} MiB; CPU shared with other sessions (load average in each row).",
    ]
    columns = ["task", "status", "median_s", "p95_s", "per_flight_s", "compile_s", "ratio", "goal", "met",
               "cost", "xla_mem_mb", "flown_dtype"]
    return {"rows": rows, "columns": columns, "notes": notes}
