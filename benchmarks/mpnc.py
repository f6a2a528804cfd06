"""MPNC performance at the paper's settings, per simplification level (issue 4, item 7).

For each level (accurate, 1, 2, 3, 4) one MPNC flight of a registered system's scenario
(``--system NAME``, default the helicopter on the paper's test path at 20 ft/s; 200
neurons, horizon 25, update 5, 10 epochs, alpha 0.7, cost-to-go on)
with :func:`mpnc_jax.flight.fly` (chunked driver: one compiled ``plan`` = the
training update, one compiled ``advance`` = act + truth step over the update
interval). Measured per level:

* update latency (``FlightResult.update_seconds``: wall time of each ``plan`` call,
  blocked): median, p95, max;
* flight wall time (run, compile excluded) and real-time factor = flight seconds /
  wall seconds;
* compile time (``FlightResult.compile_seconds``: the init, update and advance
  programs compiled ahead of the run, as ``fly`` measures it; nothing is run twice);
* memory: XLA's memory analysis of the compiled update program (arguments +
  outputs + temporaries) and the process's peak RSS so far;
* flight cost (eq. 3 accumulated), crash verdict.

Goals (issue 4): every update < 0.485 s at p95; level 3 flight <= 15 s; accurate
<= 45 s; compile < 15 s; memory < 2 GiB.

Options (after the name): ``--system NAME`` ``--speed V`` ``--levels accurate,1,2,3,4``
``--steps N`` (fly only the first N samples) ``--hidden --horizon --update --epochs``
(override the settings). A configuration flown twice in one process compiles once
(the controller is a value; ``compile_s`` is then 0 for the second flight).
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import (RowStore, add_system_options, describe_system, jaxpr_flops, load_scenario,
                                peak_rss_mb, tolerated_errors, xla_cost, xla_memory_mb)

PAPER = dict(hidden=200, horizon=25, update=5, epochs=10)
QUICK = dict(hidden=16, horizon=4, update=2, epochs=2)
QUICK_STEPS = 12
LEVEL_NAMES = ("accurate", "1", "2", "3", "4")
UPDATE_BUDGET_S = 0.485  # the paper's update interval: 5 samples of 0.097 s (the helicopter's)
GIB_MB = 1024.0


def update_budget_s(sc, update: int) -> float:
    """Real-time budget of one update: the update interval, ``update`` samples of ``dt``
    (:data:`UPDATE_BUDGET_S` for the helicopter at the paper's update 5)."""
    return int(update) * float(sc.model.dt)


def scenario(system: str = "helicopter", speed: float | None = None):
    """The scenario of a registered system at ``speed`` (default: the system's own)."""
    return load_scenario(system, speed)[1]


def sda_trips(sc, n: int = 16, seed: int = 0) -> float:
    """Median SDA iteration count of the DARE on ``sdc(x)`` at ``n`` states near the start.

    Used as the trip count of the Riccati ``while_loop`` in :func:`jaxpr_flops`
    (the only data-dependent loop in the programs). States: the initial controller
    state and ``n - 1`` random perturbations of half the tolerated error per component
    (``1 / sqrt(Q_ii)``, Bryson's rule read back), none in the task's inertial position
    (the design model does not depend on it).
    """
    from mpnc_jax.linalg import solve_dare_certified

    x0 = np.asarray(sc.x0)
    rng = np.random.default_rng(seed)
    scale = 0.5 * tolerated_errors(sc.weights)
    if sc.task.position_index is not None:
        scale[np.asarray(sc.task.position_index)] = 0.0
    xs = x0 + rng.normal(size=(n, x0.size)) * scale
    xs[0] = x0

    def it(x):
        Phi, Gamma = sc.model.sdc(x)
        return solve_dare_certified(Phi, Gamma, sc.weights.Q, sc.weights.R).iterations

    its = np.asarray(jax.jit(jax.vmap(it))(jnp.asarray(xs)))
    return float(np.median(its))


def mpnc_flight(sc, *, level, hidden, horizon, update, epochs, cost_to_go: bool = True, alpha: float = 0.7,
                steps: int | None = None, seed: int = 0, progress: bool | str = True,
                flops: bool = False, while_trips: float = 1.0, optimizer=None) -> dict:
    """Fly one MPNC configuration and return its measurements (a flat JSON-able dict).

    ``steps``: fly only the first ``steps`` samples (None: the whole path). ``optimizer``: an
    :class:`~mpnc_jax.mpnc.optim.Optimizer` (None: the scenario's).
    ``flops``: also count the loop-aware flops of the update (``plan``) and ``advance``
    programs (:func:`benchmarks._common.jaxpr_flops`, Riccati while loops at
    ``while_trips`` iterations) and XLA's own (loops counted once) analysis.
    """
    from mpnc_jax.compile import aot
    from mpnc_jax.flight import advance_jit, flight_metrics, fly, init_jit, plan_jit
    from mpnc_jax.scenario import flight_spec, make_controller

    ctrl = make_controller("mpnc", sc, level=level, hidden=hidden, horizon=horizon, update=update, epochs=epochs,
                           alpha=alpha, cost_to_go=cost_to_go, optimizer=optimizer)
    spec = flight_spec(sc, ctrl, None if steps is None else min(int(steps), sc.n_steps))
    dt = float(sc.model.dt)
    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    res = fly(spec, sc.s0, key, progress=progress, jit_whole=False)  # chunked: latencies measured
    total = time.perf_counter() - t0
    m = flight_metrics(res.records, res.final, spec)
    lat = np.asarray(res.update_seconds)
    train_ok = np.asarray(res.plan_info["train_ok"]) if isinstance(res.plan_info, dict) else None
    out = {
        "cost": m["cost"], "crashed": m["crashed"], "crash_reason": m["crash_reason"],
        "crash_time_s": m["crash_time_s"], "rms_position_error": m.get("rms_position_error"),
        "position_units": m.get("position_units"),
        "control_effort": m["control_effort"], "n_steps": spec.n_steps, "n_updates": int(lat.size),
        "flight_s": spec.n_steps * dt,
        "update_median_s": float(np.median(lat)), "update_p95_s": float(np.percentile(lat, 95)),
        "update_max_s": float(lat.max()),
        "seconds": float(res.wall_seconds), "compile_s": float(res.compile_seconds), "total_s": total,
        "real_time_factor": float(spec.n_steps * dt / res.wall_seconds),
        "epochs_skipped": int((~train_ok).sum()) if train_ok is not None else None,
    }
    # The compiled programs fly ran (mpnc_jax.compile.aot returns its executables: nothing recompiles).
    init_c, _ = aot(init_jit, spec, sc.s0, key)
    fs = init_c(spec, sc.s0, key)
    j0 = jnp.int32(0)
    plan_c, _ = aot(plan_jit, spec, fs, j0)
    adv_c, _ = aot(advance_jit, spec, fs, j0)   # a plan keeps the state's shapes: no run needed
    mem = xla_memory_mb(plan_c)
    out["xla_update_mem_mb"] = mem.get("total_mb", float("nan"))
    out["xla_advance_mem_mb"] = xla_memory_mb(adv_c).get("total_mb", float("nan"))
    out["peak_rss_mb"] = peak_rss_mb()
    if flops:
        try:
            out.update(_flop_counts(spec, fs, j0, plan_c, adv_c, while_trips, float(res.wall_seconds)))
        except Exception as exc:   # noqa: BLE001 - keep the timing row if the analysis fails
            out["flops_error"] = f"{type(exc).__name__}: {exc}"
    return out


def _flop_counts(spec, fs, j0, plan_c, adv_c, while_trips, wall):
    from mpnc_jax.flight import advance_chunk, plan_chunk

    n_chunks = spec.n_chunks
    xp, xa = xla_cost(plan_c), xla_cost(adv_c)
    jp = jaxpr_flops(jax.make_jaxpr(plan_chunk)(spec, fs, j0), while_trips=while_trips)
    ja = jaxpr_flops(jax.make_jaxpr(advance_chunk)(spec, fs, j0), while_trips=while_trips)
    return {
        "gflops": n_chunks * (jp["flops"] + ja["flops"]) / 1e9,
        "gtranscendentals": n_chunks * (jp["transcendentals"] + ja["transcendentals"]) / 1e9,
        "update_mflops": jp["flops"] / 1e6, "advance_mflops": ja["flops"] / 1e6,
        "update_riccati_whiles": jp["while_executions"],
        "xla_gflops_loops_once": n_chunks * (xp["flops"] + xa["flops"]) / 1e9,
        "xla_update_mflops_loops_once": xp["flops"] / 1e6,
        "gflops_per_s": n_chunks * (jp["flops"] + ja["flops"]) / 1e9 / wall,
    }


def options(quick: bool = False, *, levels_default=LEVEL_NAMES, prog="mpnc") -> argparse.ArgumentParser:
    """The options of ``mpnc`` and ``levels`` (the dispatcher adds --quick, --out, --cpu-devices)."""
    p = argparse.ArgumentParser(prog=f"python -m benchmarks {prog}", add_help=False)
    add_system_options(p)
    p.add_argument("--levels", default=",".join(levels_default),
                   help=f"comma list of levels (default {','.join(levels_default)})")
    p.add_argument("--steps", type=int, default=QUICK_STEPS if quick else None,
                   help=f"samples per flight (default: the whole path; quick {QUICK_STEPS})")
    for k in ("hidden", "horizon", "update", "epochs"):
        p.add_argument(f"--{k}", type=int, default=(QUICK if quick else PAPER)[k],
                       help=f"MPNC {k} (default {PAPER[k]}; quick {QUICK[k]})")
    return p


def parse_options(argv, quick: bool, *, levels_default=LEVEL_NAMES) -> argparse.Namespace:
    a = options(quick, levels_default=levels_default).parse_args(list(argv or []))
    a.levels = [s.strip() for s in a.levels.split(",") if s.strip()]
    return a


def settings_of(a, system_settings: dict) -> dict:
    """Row settings (also the resume key): the MPNC sizes, the samples flown and the system."""
    return {"hidden": a.hidden, "horizon": a.horizon, "update": a.update, "epochs": a.epochs,
            "steps": a.steps if a.steps is not None else "all", **system_settings, "alpha": 0.7}


def _met(v) -> str:
    return "-" if v is None else ("met" if v else "NOT met")


def run(quick: bool = False, out=None, argv=()) -> dict:
    a = parse_options(argv, quick)
    _, sc, sys_settings = load_scenario(a.system, a.speed)
    settings = settings_of(a, sys_settings)
    store = RowStore(out, "mpnc", progress_desc="mpnc levels", total=len(a.levels), reuse=("levels",))
    rows = []
    for lv in a.levels:
        key = f"level={lv}|" + "|".join(f"{k}={v}" for k, v in settings.items())
        row = store.run(key, {"level": lv, **settings},
                        lambda lv=lv: mpnc_flight(sc, level=lv, hidden=a.hidden, horizon=a.horizon, update=a.update,
                                                  epochs=a.epochs, steps=a.steps, progress=f"mpnc level {lv}"))
        if row["status"] == "ok":
            row["update_budget_s"] = update_budget_s(sc, a.update)
            row["p95_under_interval"] = row["update_p95_s"] < row["update_budget_s"]
            row["compile_under_15s"] = row["compile_s"] < 15.0
            row["memory_under_2GiB"] = max(row["peak_rss_mb"], row["xla_update_mem_mb"]) < 2 * GIB_MB
            limit = {"3": 15.0, "accurate": 45.0}.get(lv)
            row["flight_goal_s"] = limit
            row["flight_goal_met"] = (row["seconds"] <= limit) if limit is not None else None
        rows.append(row)
    store.close()
    notes = [
        f"{describe_system(sys_settings)}; settings: {settings}; "
        f"{'QUICK (tiny sizes, not the paper settings)' if quick else 'paper settings'}",
        "update_*: wall time per training update (plan call, blocked); seconds: flight wall time without "
        "compile; real_time_factor = flight seconds / wall seconds; compile_s as fly() measures it (the init, "
        "update and advance programs compiled ahead of the run; 0 when the same configuration was compiled "
        "earlier in this process).",
        "memory: xla_update_mem_mb = XLA memory analysis of the compiled update (args + outputs + temps); "
        "peak_rss_mb = process ru_maxrss so far (includes all earlier rows).",
        f"goals: p95 < the update interval ({update_budget_s(sc, a.update):.3g} s; the paper's 0.485 s for the "
        "helicopter at update 5) at every level, level 3 flight <= 15 s, accurate <= 45 s, compile < 15 s, "
        "memory < 2 GiB.",
        "CPU shared with other sessions: timings are noisy; load average is recorded in each row's machine.",
    ]
    for r in rows:
        if r["status"] == "ok":
            notes.append(f"level {r['level']}: p95 {_met(r['p95_under_interval'])}, flight "
                         f"{_met(r['flight_goal_met'])}, compile {_met(r['compile_under_15s'])}, memory "
                         f"{_met(r['memory_under_2GiB'])}")
        else:
            notes.append(f"level {r['level']}: {r['status']} {r.get('error', '')}")
    columns = ["level", "status", "cost", "crashed", "update_median_s", "update_p95_s", "update_max_s", "seconds",
               "real_time_factor", "compile_s", "xla_update_mem_mb", "peak_rss_mb", "n_updates"]
    return {"rows": rows, "columns": columns, "notes": notes, "settings": settings}
