"""Speed sweeps: at which target speed does each controller first fail on its task?

Any system whose task has a target speed (``System.speed``): one scenario per
speed, their tasks and initial states stacked, and each controller flies all
speeds as one vmapped batch (one compiled program per controller). Tasks at
different speeds last differently long; every flight runs for the longest, the
shorter ones holding at their end point, so the crash verdict covers each whole
task. Costs are therefore not compared across speeds here, only crash / no
crash, when and why.
"""
from __future__ import annotations

import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax.compile import jit
from mpnc_jax.flight import FlightSpec, crash_reason, fly_scan, metrics
from mpnc_jax.progress import Progress
from mpnc_jax.systems.envelope import CRASH_REASONS

#: Controllers a sweep flies by default (feedback laws: one vmapped program each).
SWEEP_CONTROLLERS = ("lq", "lq-heading", "sdre")


def _stack(trees):
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


def batched_flights(scenarios, controller) -> tuple:
    """Fly ``controller`` on every scenario of ``scenarios`` (same plant and task type;
    targets differ) as one vmapped program. Returns ``(records, final)`` with a leading
    batch axis, all flights ``max(n_steps)`` long."""
    sc0 = scenarios[0]
    n_steps = max(sc.n_steps for sc in scenarios)
    tasks = _stack([sc.task for sc in scenarios])
    s0s = _stack([sc.s0 for sc in scenarios])

    def one(task, s0):
        spec = FlightSpec(truth=sc0.truth, model=sc0.model, controller=controller, task=task,
                          weights=sc0.weights, monitor=sc0.monitor, n_steps=n_steps)
        recs, _, final = fly_scan(spec, s0, jax.random.PRNGKey(0))
        return recs, final

    return jit(jax.vmap(one))(tasks, s0s)


def speed_sweep(system, names, speeds, *, out=None, progress=True, status=None, cache_dir=None):
    """Sweep controllers ``names`` of ``system`` (a :class:`mpnc_jax.registry.System`) over
    ``speeds``. Returns (markdown table, first failure per name).

    With ``out``, ``sweep.json`` is rewritten after every controller, so a later
    failure keeps the finished rows. ``status``: optional callable told one line per phase;
    ``cache_dir``: the systems' set-up cache (:meth:`mpnc_jax.registry.System.build`).
    """
    from mpnc_jax.scenario import make_controller

    if system.speed is None:
        raise ValueError(f"system {system.name!r} has no target-speed parameter to sweep")
    if not names or any(n not in system.controllers or n == "mpnc" for n in names):
        raise ValueError(f"speed_sweep: controllers must be a non-empty list of feedback laws of {system.name} "
                         f"({', '.join(c for c in system.controllers if c != 'mpnc')}), got {list(names)}")
    say = status or (lambda _msg: None)
    scenarios = [system.build(float(speeds[0]), status=status, cache_dir=cache_dir)]
    scenarios += [system.build(float(v), cache_dir=cache_dir) for v in speeds[1:]]
    sc0 = scenarios[0]
    reasons = getattr(sc0.monitor, "reasons", CRASH_REASONS)
    units = system.speed.units
    rows, first_fail = [], {}
    bar = Progress(len(names), desc="sweep", enabled=progress)
    for name in names:
        say(f"{name}: compiling and flying {len(speeds)} speeds as one batch")
        ctrl = make_controller(name, sc0)
        t0 = time.perf_counter()
        recs, final = jax.block_until_ready(batched_flights(scenarios, ctrl))
        wall = time.perf_counter() - t0
        m = jax.device_get(jax.vmap(lambda r, f: metrics(r, f, sc0.model.dt, sc0.model, sc0.task))(recs, final))
        codes = np.asarray(final.code)
        steps = np.asarray(final.crash_step)
        first_fail[name] = None
        for i, v in enumerate(speeds):
            code = int(codes[i])
            row = {"controller": name, "speed": float(v), "speed_units": units, "crashed": bool(code),
                   "crash_reason": crash_reason(code, reasons),
                   "crash_time_s": float(steps[i] * sc0.model.dt) if code else None,
                   "batch_wall_seconds": wall}
            if "max_position_error" in m:
                row["max_position_error"] = float(m["max_position_error"][i])
            rows.append(row)
            if code and first_fail[name] is None:
                first_fail[name] = {"speed": float(v), "reason": row["crash_reason"], "time_s": row["crash_time_s"]}
        if out:
            _write_sweep(out, rows, first_fail)
        bar.update(1)
    bar.close()
    lines = [f"| speed [{units}] | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for v in speeds:
        cells = []
        for name in names:
            r = next(r for r in rows if r["controller"] == name and r["speed"] == float(v))
            ok = f"ok (max err {r['max_position_error']:.3g})" if "max_position_error" in r else "ok"
            cells.append(f"crash @ {r['crash_time_s']:.1f}s ({r['crash_reason']})" if r["crashed"] else ok)
        lines.append(f"| {v:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines), first_fail


def _write_sweep(out: str, rows: list, first_fail: dict) -> None:
    os.makedirs(out, exist_ok=True)
    tmp = os.path.join(out, "sweep.json.tmp")
    with open(tmp, "w") as fh:
        json.dump({"rows": rows, "first_failure": first_fail}, fh, indent=2)
    os.replace(tmp, os.path.join(out, "sweep.json"))
