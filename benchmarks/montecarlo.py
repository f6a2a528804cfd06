"""Monte-Carlo throughput: flights/s of SDRE and frozen-MPNC batches, memory per flight, 1 -> 2 device scaling.

``python -m benchmarks montecarlo [--quick] [--out DIR] [--system NAME]``

* flights/s at batch 1, 16, 64, 256, 1024 (quick: 1, 16) of the full test path
  (quick: 40 samples), moderate wind, uncertainty scale 1 (the system's Monte-Carlo
  perturbation, ``System.perturbation``; a system without one flies nominal
  flights): one compiled call per batch, timed on a second call (the first,
  compiling call is reported apart);
* memory per flight: XLA's compiled memory analysis (arguments + outputs + temps)
  divided by the batch, and the process's peak RSS after the batch;
* scaling 1 -> 2 devices: a subprocess with
  ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` times the same SDRE batch on
  a 1-device and a 2-device mesh; efficiency = (t_1 / t_2) / 2.

Frozen MPNC weights come from one nominal training flight (quick: a small
network, 2 epochs; full: the paper's defaults); the training is not timed here.
Goal (issue 7): 1024 SDRE flights of the full test path in < 60 s on the 2-core CPU.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time

import jax

from benchmarks._common import peak_rss_mb

QUICK_MPNC = dict(hidden=16, horizon=10, update=5, epochs=2)

_SCALING = textwrap.dedent("""
    import json, sys, time
    import jax
    jax.config.update("jax_enable_x64", True)
    from benchmarks.montecarlo import perturbation_of
    from mpnc_jax import registry
    from mpnc_jax.montecarlo import run_montecarlo
    from mpnc_jax.scenario import make_controller
    from mpnc_jax.sharding import batch_mesh
    B, steps, name = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    system = registry.get(name)
    sc = system.build()
    pert = perturbation_of(system, sc)
    ctrl = make_controller("sdre", sc)
    out = {}
    for nd in (1, 2):
        mesh = batch_mesh(jax.devices()[:nd])
        run_montecarlo(sc, ctrl, B, pert, seed=0, mesh=mesh, n_steps=steps)
        t = time.perf_counter()
        run_montecarlo(sc, ctrl, B, pert, seed=1, mesh=mesh, n_steps=steps)
        out[nd] = time.perf_counter() - t
    print("RESULT" + json.dumps(out))
""")

#: The perturbation of the timed batches: wind level and parameter-uncertainty scale.
WIND, UNCERTAINTY = "moderate", 1.0


def perturbation_of(system, sc):
    """The system's Monte-Carlo perturbation at :data:`WIND` (when the system offers that
    level; else its first) and :data:`UNCERTAINTY`; None (nominal flights) without one."""
    if system.perturbation is None:
        return None
    wind = WIND if WIND in system.wind_levels else system.wind_levels[0]
    return system.perturbation(sc, wind, UNCERTAINTY)


def _scaling(B: int, steps: int, system: str) -> dict:
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu",
               PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", _SCALING, str(B), str(steps), system], env=env, capture_output=True,
                       text=True, cwd=root)
    if r.returncode != 0:
        return {"error": r.stderr[-500:]}
    t = json.loads(next(ln for ln in r.stdout.splitlines() if ln.startswith("RESULT"))[6:])
    t1, t2 = t["1"], t["2"]
    return {"t_1dev_s": t1, "t_2dev_s": t2, "speedup": t1 / t2, "efficiency": t1 / t2 / 2.0}


def options(quick: bool = False):
    """This benchmark's own options (the dispatcher adds --quick, --out, --cpu-devices)."""
    import argparse

    from benchmarks._common import add_system_options

    p = argparse.ArgumentParser(prog="python -m benchmarks montecarlo", add_help=False)
    add_system_options(p, speed=False)
    p.add_argument("--batches", default=None, help="comma list of batch sizes (default 1,16,64,256,1024; quick 1,16)")
    p.add_argument("--steps", type=int, default=None, help="samples per flight (default: full path; quick 40)")
    p.add_argument("--controllers", default="sdre,mpnc-frozen", help="comma list (default sdre,mpnc-frozen)")
    p.add_argument("--scaling-batch", type=int, default=None, help="batch of the 1 -> 2 device run (0: skip)")
    return p


def _flown_dtype(sc, ctrl, pert, steps) -> str:
    """The floating-point type(s) a Monte-Carlo flight of these settings runs in, read off its
    traced program (truth state and control records): ``float32``, or ``s float64, u float32``."""
    from mpnc_jax.flight import FlightSpec, fly_scan
    from mpnc_jax.montecarlo import NoPerturbation

    pert = NoPerturbation(truth=sc.truth) if pert is None else pert

    def records(key):
        truth, s0, _ = pert.sample(sc.model, sc.s0, key)
        spec = FlightSpec(truth=truth, model=sc.model, controller=ctrl, task=sc.task, weights=sc.weights,
                          monitor=sc.monitor, n_steps=steps)
        return fly_scan(spec, s0, jax.random.PRNGKey(0))[0]

    r = jax.eval_shape(records, jax.random.PRNGKey(0))
    s, u = str(r.s.dtype), str(r.u.dtype)
    return s if s == u else f"s {s}, u {u}"


def run(quick: bool = False, out=None, argv=(), dtype: str = "float64") -> dict:
    """``dtype``: of the timed flights (the scenario, its perturbation and the frozen network are
    built in float64, then their floating-point leaves cast: :func:`mpnc_jax.pytree.cast_floating`;
    the 1 -> 2 device scaling subprocess flies float64)."""
    from mpnc_jax import registry
    from mpnc_jax.montecarlo import run_montecarlo, train_frozen_mpnc
    from mpnc_jax.pytree import cast_floating
    from mpnc_jax.scenario import make_controller

    o = options(quick).parse_args(list(argv or []))
    system = registry.get(o.system)
    sc64 = system.build()
    pert64 = perturbation_of(system, sc64)
    cast = (lambda t: t) if dtype == "float64" else (lambda t: cast_floating(t, jax.numpy.dtype(dtype)))
    sc, pert = cast(sc64), cast(pert64)
    steps = o.steps or (40 if quick else sc.n_steps)
    batches = tuple(int(b) for b in o.batches.split(",")) if o.batches else ((1, 16) if quick else (1, 16, 64, 256, 1024))
    names = [c.strip() for c in o.controllers.split(",") if c.strip()]
    sb = o.scaling_batch if o.scaling_batch is not None else (16 if quick else 64)
    t0 = time.perf_counter()
    frozen = (cast(train_frozen_mpnc(sc64, steps, 0, **(QUICK_MPNC if quick else {})))
              if "mpnc-frozen" in names else None)
    train_s = time.perf_counter() - t0
    rows = []
    for name in names:
        ctrl = frozen if name == "mpnc-frozen" else make_controller(name, sc)
        flown = _flown_dtype(sc, ctrl, pert, steps)
        for B in batches:
            kw = dict(n_steps=steps)
            t0 = time.perf_counter()
            run_montecarlo(sc, ctrl, B, pert, seed=0, **kw)
            first = time.perf_counter() - t0
            t0 = time.perf_counter()
            res = run_montecarlo(sc, ctrl, B, pert, seed=1, **kw)
            wall = time.perf_counter() - t0
            mem = _memory(sc, ctrl, pert, steps, B)
            rows.append({"controller": name, "batch": B, "n_steps": steps, "first_call_s": first, "wall_s": wall,
                         "flights_per_s": B / wall, "flight_samples_per_s": B * steps / wall,
                         "compiled_bytes_per_flight": mem, "peak_rss_mb": peak_rss_mb(),
                         "crash_rate": res.summary["crash_rate"], "flown_dtype": flown})
    scal = _scaling(sb, steps, system.name) if sb > 0 else None
    sdre_big = [r for r in rows if r["controller"] == "sdre" and r["batch"] == max(batches)]
    est_1024 = 1024 * sc.n_steps / sdre_big[0]["flight_samples_per_s"] if sdre_big else float("nan")
    described = pert.describe() if pert is not None else {"perturbation": "none (nominal flights)"}
    notes = [f"{system.name}: task {sc.n_steps} samples of {sc.model.dt} s; this run: {steps} samples per flight; "
             f"perturbation {described}",
             f"frozen-MPNC nominal training flight: {train_s:.1f} s (not in the timings)",
             f"scaling 1 -> 2 forced host devices (SDRE, batch {sb}, {steps} samples): {scal}",
             f"goal: 1024 SDRE full-path flights < 60 s; at the batch-{max(batches)} rate that takes "
             f"{est_1024:.0f} s",
             f"jax devices here: {len(jax.devices())}"]
    cols = ["controller", "batch", "n_steps", "first_call_s", "wall_s", "flights_per_s", "flight_samples_per_s",
            "compiled_bytes_per_flight", "peak_rss_mb", "crash_rate", "flown_dtype"]
    return {"rows": rows, "columns": cols, "notes": notes, "scaling": scal, "estimate_1024_full_path_s": est_1024}


def _memory(sc, ctrl, pert, steps, B):
    """Compiled (args + outputs + temps) bytes per flight of the batch-``B`` program, or None."""
    from mpnc_jax import sharding
    from mpnc_jax.montecarlo import MCSetup, NoPerturbation, flight_keys, one_flight

    pert = NoPerturbation(truth=sc.truth) if pert is None else pert
    setup = MCSetup(model=sc.model, controller=ctrl, task=sc.task, weights=sc.weights, monitor=sc.monitor,
                    perturbation=pert, s0=sc.s0, ctrl_key=jax.random.PRNGKey(0), n_steps=steps)
    m = sharding.compiled_memory(one_flight, setup, flight_keys(0, 0, B))
    if not m:
        return None
    return float(sum(m.get(k, 0) for k in ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes")) / B)
