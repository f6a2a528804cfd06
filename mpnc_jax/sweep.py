"""Speed sweeps: at which target speed does each controller first fail on the test path?

All speeds fly as one vmapped batch (one compiled program per controller). Paths
at different speeds last differently long; every flight runs for the longest
duration, the shorter ones hovering at the end point (the target holds there),
so the crash verdict covers each whole path. Costs are therefore not compared
across speeds here, only crash / no crash, when and why.
"""
from __future__ import annotations

import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax.compile import jit
from mpnc_jax.flight import FlightSpec, fly_scan
from mpnc_jax.progress import Progress
from mpnc_jax.reference import PathTask, n_samples, paper_path
from mpnc_jax.scenarios import helicopter_scenario, make_controller
from mpnc_jax.systems.envelope import CRASH_REASONS


def batched_flights(sc, controller, speeds) -> tuple:
    """Fly ``controller`` on the paper path at each speed in ``speeds (B,)`` (vmapped).

    Returns ``(records, final)`` with a leading batch axis, all flights
    ``max(n_samples)`` long.
    """
    speeds = jnp.asarray(speeds, dtype=jnp.result_type(float))
    n_steps = max(n_samples(paper_path(float(v)), sc.plant.dt) for v in np.asarray(speeds))

    def one(v):
        task = PathTask(path=paper_path(v), trim_attitude=sc.plant.trim_attitude, dt=sc.plant.dt)
        spec = FlightSpec(truth=sc.plant, model=sc.plant, controller=controller, task=task,
                          weights=sc.weights, monitor=sc.monitor, n_steps=n_steps)
        recs, _, final = fly_scan(spec, sc.s0, jax.random.PRNGKey(0))
        return recs, final

    return jit(jax.vmap(one))(speeds)


#: Controllers a sweep can fly (feedback laws: one vmapped program per controller).
SWEEP_CONTROLLERS = ("lq", "lq-heading", "sdre")


def speed_sweep(names, speeds, *, out=None, progress=True, status=None):
    """Sweep controllers ``names`` over ``speeds`` (ft/s). Returns (markdown table, first failure per name).

    With ``out``, ``sweep.json`` is rewritten after every controller, so a later
    failure keeps the finished rows. ``status``: optional callable told one line per phase.
    """
    bad = [n for n in names if n not in SWEEP_CONTROLLERS]
    if bad or not names:
        raise ValueError(f"speed_sweep: controllers must be a non-empty list from {', '.join(SWEEP_CONTROLLERS)}, "
                         f"got {list(names)}")
    say = status or (lambda _msg: None)
    sc = helicopter_scenario(float(speeds[0]), status=status)
    rows, first_fail = [], {}
    bar = Progress(len(names), desc="sweep", enabled=progress)
    for name in names:
        say(f"{name}: compiling and flying {len(speeds)} speeds as one batch")
        ctrl = make_controller(name, sc)
        t0 = time.perf_counter()
        recs, final = jax.block_until_ready(batched_flights(sc, ctrl, speeds))
        wall = time.perf_counter() - t0
        codes = np.asarray(final.code)
        steps = np.asarray(final.crash_step)
        pe = np.linalg.norm(np.asarray(recs.e)[..., 9:12], axis=-1)
        scored = np.asarray(recs.scored)
        first_fail[name] = None
        for i, v in enumerate(np.asarray(speeds)):
            row = {"controller": name, "speed_ftps": float(v), "crashed": bool(codes[i]),
                   "crash_reason": CRASH_REASONS[codes[i]] if codes[i] else None,
                   "crash_time_s": float(steps[i] * sc.plant.dt) if codes[i] else None,
                   "max_position_error_ft": float(pe[i][scored[i]].max()) if scored[i].any() else float("nan"),
                   "batch_wall_seconds": wall}
            rows.append(row)
            if codes[i] and first_fail[name] is None:
                first_fail[name] = {"speed_ftps": float(v), "reason": row["crash_reason"], "time_s": row["crash_time_s"]}
        if out:
            _write_sweep(out, rows, first_fail)
        bar.update(1)
    bar.close()
    lines = ["| speed [ft/s] | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for v in speeds:
        cells = []
        for name in names:
            r = next(r for r in rows if r["controller"] == name and r["speed_ftps"] == float(v))
            cells.append(f"crash @ {r['crash_time_s']:.1f}s ({r['crash_reason']})" if r["crashed"]
                         else f"ok (max err {r['max_position_error_ft']:.1f} ft)")
        lines.append(f"| {v:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines), first_fail


def _write_sweep(out: str, rows: list, first_fail: dict) -> None:
    os.makedirs(out, exist_ok=True)
    tmp = os.path.join(out, "sweep.json.tmp")
    with open(tmp, "w") as fh:
        json.dump({"rows": rows, "first_failure": first_fail}, fh, indent=2)
    os.replace(tmp, os.path.join(out, "sweep.json"))
