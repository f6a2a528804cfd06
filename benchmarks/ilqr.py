"""iLQR peer (issue 13): receding-horizon iLQR (diffilqrax) on the truth plant, against SDRE.

Rows on a registered system's scenario (``--system NAME``; default the helicopter on
its default path; ``--quick``: the first ``QUICK_STEPS`` samples):

* ``sdre``: :class:`mpnc_jax.control.feedback.SDREController` (one compiled ``lax.scan``),
  the reference every controller here is compared with;
* ``ilqr it=I``: :class:`mpnc_jax.baselines.ilqr.ILQRController`, one row per iteration
  budget ``I`` of ``--iters`` (default 10; quick 3): at every ``--update`` samples (default
  1, i.e. every sample) diffilqrax's iLQR solves the eq. 3 tracking problem over the
  scenario's MPNC horizon (25 unless the system says otherwise) with the target preview
  of samples ``k .. k+N``, terminal weight the SDRE ``P`` at the warm start's end state,
  warm-started from the previous plan shifted by one update, first update from the SDRE
  controls. Flown with :func:`mpnc_jax.flight.fly`'s chunked driver (one ``plan`` program
  per update, timed alone).

Columns: ``cost`` (eq. 3 summed over the scored samples), ``crashed``, ``solve_median_ms``
/ ``solve_p95_ms`` (wall time of one update = one iLQR solve incl. the terminal Riccati
solve), ``flight_compute_s`` (flight wall time, every plan and step, compile excluded),
``compile_s``, ``iters_median`` / ``iters_mean`` (iLQR iterations per solve),
``converged_frac`` (solves passing diffilqrax's KKT test; the plan riding the control
box puts the optimum at the kink of eq. 3's saturation penalty, where the test cannot
pass, so budgets are mostly used up), the settings, and ``sees``: the model the
controller simulates and the state it starts from.
"""
from __future__ import annotations

import argparse
import importlib.metadata

import jax
import numpy as np

from benchmarks._common import RowStore, add_system_options, describe_system, load_scenario

QUICK_STEPS = 30
QUICK_ITERS = "3"

COLUMNS = ["row", "system", "samples", "horizon", "update", "max_iter", "hessian", "terminal", "clip", "cost",
           "crashed", "solve_median_ms", "solve_p95_ms", "flight_compute_s", "compile_s", "iters_median",
           "iters_mean", "converged_frac", "sees", "status"]


def options(quick: bool = False) -> argparse.ArgumentParser:
    """This benchmark's own options (the dispatcher adds --quick, --out, --cpu-devices)."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks ilqr", add_help=False)
    add_system_options(ap)
    ap.add_argument("--steps", type=int, default=None,
                    help=f"samples to fly (default: the whole task; quick {QUICK_STEPS})")
    ap.add_argument("--iters", default=None,
                    help=f"comma list of iLQR iteration budgets per solve, one row each (default 10; quick "
                         f"{QUICK_ITERS})")
    ap.add_argument("--update", type=int, default=1, help="re-solve every U samples (default 1)")
    ap.add_argument("--horizon", type=int, default=None, help="horizon N (default: the scenario's MPNC horizon)")
    ap.add_argument("--hessian", default="gauss-newton", choices=["gauss-newton", "exact"],
                    help="stage-cost Hessian (default gauss-newton)")
    ap.add_argument("--terminal", default="sdre", choices=["sdre", "none"], help="terminal weight (default sdre)")
    ap.add_argument("--clip", action="store_true", help="clip the applied control to the box")
    ap.add_argument("--no-sdre", action="store_true", help="skip the SDRE reference row")
    return ap


def _sees(sc) -> str:
    if sc.truth is sc.model:
        return f"truth plant, full truth state ({sc.model.n_state} states)"
    return (f"model plant {type(sc.model).__name__} ({sc.model.n_state} states) measured from the truth plant "
            f"{type(sc.truth).__name__}")


def _flight(sc, controller, n, chunked):
    from mpnc_jax.flight import flight_metrics, fly
    from mpnc_jax.scenario import flight_spec

    spec = flight_spec(sc, controller, int(n))
    res = fly(spec, sc.s0, jax.random.PRNGKey(0), jit_whole=not chunked)
    m = flight_metrics(res.records, res.final, spec)
    row = {k: m.get(k) for k in ("cost", "crashed", "crash_reason", "crash_time_s", "scored_steps",
                                 "rms_position_error", "position_units")}
    row["flight_compute_s"] = res.wall_seconds
    row["compile_s"] = res.compile_seconds
    row["compute_per_sample_ms"] = 1e3 * res.wall_seconds / n
    return row, res


def ilqr_row(sc, ctrl, n: int) -> dict:
    """Fly ``ctrl`` (an ILQRController) for ``n`` samples with the chunked driver; the row's measurements."""
    r, res = _flight(sc, ctrl, n, chunked=True)
    lat = np.asarray(res.update_seconds)
    alive = int(r["scored_steps"]) if r["scored_steps"] is not None else n
    n_up = max(1, min(lat.size, -(-alive // ctrl.update_every)))   # updates while alive
    its = np.asarray(res.plan_info["iters"])[:n_up]
    conv = np.asarray(res.plan_info["converged"])[:n_up]
    r.update({"solve_median_ms": 1e3 * float(np.median(lat)),
              "solve_p95_ms": 1e3 * float(np.percentile(lat, 95)), "updates": int(lat.size),
              "iters_median": float(np.median(its)), "iters_mean": float(np.mean(its)),
              "converged_frac": float(np.mean(conv)),
              "solves_not_finite": int(np.sum(~np.asarray(res.plan_info["ok"])[:n_up]))})
    return r


#: (iterations per solve, re-solve interval) of the iLQR rows of ``python -m benchmarks pareto``.
PARETO_SETTINGS = ((1, 5), (3, 5), (3, 1))


def pareto_items(sc, *, steps, quick: bool, sys_key: str) -> list:
    """``(key, settings, fn)`` rows for :mod:`benchmarks.pareto` (none without diffilqrax)."""
    try:
        import diffilqrax  # noqa: F401
    except ImportError:
        return []
    from mpnc_jax.baselines.ilqr import ILQRController

    n = sc.n_steps if steps is None else min(int(steps), sc.n_steps)
    items = []
    for it, upd in (PARETO_SETTINGS[:1] if quick else PARETO_SETTINGS):
        settings = {"controller": "ilqr", "label": f"iLQR it{it} /{upd}", "max_iter": it, "update": upd,
                    "steps": n, "sees": _sees(sc)}

        def fn(it=it, upd=upd):
            ctrl = ILQRController.for_scenario(sc, update=upd, max_iter=it)
            r = ilqr_row(sc, ctrl, n)
            return {"cost_mean": r["cost"], "n_seeds": 1, "n_crashed": int(bool(r["crashed"])),
                    "compute_s": r["flight_compute_s"], "compile_s": r["compile_s"],
                    "latency_median_ms": r["solve_median_ms"], "latency_p95_ms": r["solve_p95_ms"],
                    "latency_kind": "per update (one iLQR solve)", "iters_median": r["iters_median"],
                    "horizon": ctrl.horizon}

        items.append((f"ilqr|it={it}|update={upd}|steps={n}|{sys_key}", settings, fn))
    return items


def run(quick: bool = False, out: str | None = None, argv=()) -> dict:
    """Run the iLQR peer rows; ``out`` makes rows resumable (``ilqr.jsonl``). Options: :func:`options`."""
    from mpnc_jax.baselines.ilqr import ILQRController
    from mpnc_jax.scenario import make_controller

    opts = options(quick).parse_args(list(argv or []))
    try:
        import diffilqrax
        dq_version = importlib.metadata.version("diffilqrax")
    except ImportError as exc:
        return {"rows": [{"row": "ilqr", "cost": "skipped", "status": f"skipped: diffilqrax not installed ({exc}); "
                          "pip install diffilqrax"}], "columns": ["row", "cost", "status"], "notes": []}
    del diffilqrax
    _, sc, sys_settings = load_scenario(opts.system, opts.speed)
    n = opts.steps or (min(QUICK_STEPS, sc.n_steps) if quick else sc.n_steps)
    try:
        iters = [int(v) for v in (opts.iters or (QUICK_ITERS if quick else "10")).split(",")]
        ctrls = [ILQRController.for_scenario(sc, horizon=opts.horizon, update=opts.update, max_iter=it,
                                             hessian=opts.hessian, terminal=opts.terminal, clip=opts.clip)
                 for it in iters]
    except ValueError as err:   # bad --iters / --update / --horizon: one line, no traceback
        raise SystemExit(f"python -m benchmarks ilqr: error: {err}") from None
    store = RowStore(out, "ilqr")
    sys_key = "|".join(f"{k}={v}" for k, v in sys_settings.items())
    sees = _sees(sc)
    rows = []

    if not opts.no_sdre:
        def sdre():
            r, _ = _flight(sc, make_controller("sdre", sc), n, chunked=False)
            return r

        rows.append(store.run(f"sdre:n{n}:{sys_key}", {"row": "sdre", **sys_settings, "samples": n, "update": 1,
                                                       "sees": f"design model SDC at the observed state; {sees}"},
                              sdre))

    for it, ctrl in zip(iters, ctrls):
        settings = {"row": f"ilqr it={it}", **sys_settings, "samples": n, "horizon": ctrl.horizon,
                    "update": ctrl.update_every, "max_iter": it, "kkt_tol": ctrl.kkt_tol, "hessian": ctrl.hessian,
                    "terminal": ctrl.terminal, "clip": ctrl.clip, "init_guess": ctrl.init_guess,
                    "linesearch": ctrl.linesearch, "diffilqrax": dq_version, "sees": sees}

        def fn(ctrl=ctrl):
            return ilqr_row(sc, ctrl, n)

        key = f"ilqr:n{n}:N{ctrl.horizon}:U{ctrl.update_every}:it{it}:{ctrl.hessian}:{ctrl.terminal}:c{int(ctrl.clip)}"
        rows.append(store.run(f"{key}:{sys_key}", settings, fn))

    notes = [f"{describe_system(sys_settings)}, {n} of {sc.n_steps} samples (dt {float(sc.model.dt):g} s); "
             f"diffilqrax {dq_version}",
             "iLQR: diffilqrax.ilqr.ilqr_solver (LM-regularized backward pass, Armijo line search from alpha = 1, "
             "KKT stop), dynamics = model.step on the full model state (= truth plant here), stage cost eq. 3, "
             "terminal e'P e with P the SDRE Riccati solution at the warm start's end state (held fixed per solve)",
             "control bounds: no box constraints in diffilqrax; eq. 3's saturation penalty (R_sat) and the plant's "
             "own saturation" + ("; applied control clipped to the box" if opts.clip else " (applied control not "
                                                                                      "clipped)"),
             "solve_*_ms: wall time of one update (plan program: one iLQR solve + terminal Riccati); "
             "flight_compute_s: the whole flight's wall time (compile excluded)"]
    return {"rows": rows, "columns": COLUMNS, "notes": notes}
