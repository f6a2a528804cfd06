"""Cost against compute (issue 13, item 3): which controller settings are on the front.

``python -m benchmarks pareto [--system NAME] [--quick] [--out DIR] [--seeds N] [--steps S]``

One row per controller setting on the system's test flight (default the helicopter's):

* ``sdre``, ``lq-heading`` (where the task has a heading): one compiled flight;
* ``mpnc``: level x epochs x update interval x horizon (the grid :data:`MPNC_GRID`, or
  :data:`QUICK_GRID` with ``--quick``); each setting flies ``--seeds`` network seeds
  (default 8, quick 2) as one vmapped program for its cost statistics (``cost_mean``,
  ``cost_sd``, ``cost_min``, ``cost_max``, ``n_crashed``: :mod:`benchmarks.seeds`) and
  seed 0 once more with the chunked driver for its compute (wall seconds of the flight,
  compile excluded) and its per-update latency (median, p95);
* peers, where their packages are installed and the system is theirs: the iLQR MPC
  (``diffilqrax``, :mod:`benchmarks.ilqr`) and the CasADi NMPC variants
  (:mod:`benchmarks.peers`), horizon x re-solve interval as those modules offer.

``compute_s`` is the wall time of one flight (compile excluded) on this machine, one
process; ``latency_p95_ms`` the 95th percentile of one controller update (MPNC: one
``plan`` = training over the horizon; feedback laws flown as one program report the
mean per sample instead, ``latency_kind`` says which). A row is on the front
(``front: true``) when no other row has both lower-or-equal compute and lower-or-equal
mean cost with one of them strictly lower; crashed rows (any seed crashed) are never
on it. Output: JSON/CSV rows (resumable with ``--out``: finished rows are not flown
again) and ``pareto.png`` (log compute against cost, front joined).
"""
from __future__ import annotations

import argparse
import os

import numpy as np

from benchmarks._common import RowStore, add_system_options, describe_system, load_scenario

#: (level, epochs, update, horizon) of the full run: epochs at the paper's 25/5, the
#: update interval and the horizon at 10 epochs, level accurate for reference.
MPNC_GRID = (("3", 5, 5, 25), ("3", 10, 5, 25), ("3", 20, 5, 25), ("3", 30, 5, 25),
             ("3", 10, 1, 25), ("3", 10, 2, 25), ("3", 10, 10, 25),
             ("3", 10, 5, 10), ("3", 10, 5, 15), ("accurate", 10, 5, 25), ("1", 10, 5, 25))
QUICK_GRID = (("3", 2, 4, 8),)
QUICK_STEPS = 60


def options(quick: bool = False) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks pareto", add_help=False)
    add_system_options(p)
    p.add_argument("--seeds", type=int, default=2 if quick else 8, help="network seeds per MPNC row "
                   "(default 8; quick 2)")
    p.add_argument("--steps", type=int, default=QUICK_STEPS if quick else None,
                   help=f"fly only the first S samples (default: the whole flight; quick {QUICK_STEPS})")
    p.add_argument("--hidden", type=int, default=None, help="MPNC hidden neurons (default: the system's)")
    p.add_argument("--no-peers", action="store_true", help="leave out the iLQR and NMPC peers")
    p.add_argument("--mpnc", default=None, metavar="L:E:U:N,...",
                   help="MPNC settings as level:epochs:update:horizon, comma separated (default: MPNC_GRID; "
                        "quick: QUICK_GRID)")
    return p


def parse_grid(text: str) -> tuple:
    """``"3:10:5:25,accurate:10:5:25"`` -> ``(("3", 10, 5, 25), ("accurate", 10, 5, 25))``; ValueError if malformed."""
    from mpnc_jax.mpnc.jacobians import LEVELS

    out = []
    for part in text.split(","):
        f = part.strip().split(":")
        if len(f) != 4 or f[0] not in LEVELS:
            raise ValueError(f"--mpnc: {part!r} is not level:epochs:update:horizon with a level of {', '.join(LEVELS)}")
        e, u, n = (int(v) for v in f[1:])
        if min(e, u, n) < 1 or u > n:
            raise ValueError(f"--mpnc: {part!r} needs epochs, update >= 1 and update <= horizon")
        out.append((f[0], e, u, n))
    return tuple(out)


def front(points) -> list[bool]:
    """Non-dominated mask of ``points``: a sequence of ``(compute, cost)`` or None (never on the front).

    Point ``i`` is dominated when some ``j`` has ``compute_j <= compute_i`` and
    ``cost_j <= cost_i`` with at least one strict.
    """
    pts = [None if p is None or not all(np.isfinite(p)) else (float(p[0]), float(p[1])) for p in points]
    out = []
    for i, p in enumerate(pts):
        if p is None:
            out.append(False)
            continue
        dominated = any(q is not None and j != i and q[0] <= p[0] and q[1] <= p[1] and (q[0] < p[0] or q[1] < p[1])
                        for j, q in enumerate(pts))
        out.append(not dominated)
    return out


def sees(sc, kind: str) -> str:
    """What a controller of ``kind`` (``"feedback"``: an SDC/LQ law; ``"trains"``: MPNC) is given."""
    m, t = sc.model, sc.truth
    plant = f"{type(m).__name__} ({m.n_state} states{', = the truth plant' if m is t else ''})"
    if kind == "trains":
        return f"trains through {plant} from its full state"
    return f"SDC design model of {plant}, {m.n_x}-state controller state"


def _feedback_row(sc, name: str, steps) -> dict:
    from benchmarks.grid import sdre_row

    r = sdre_row(sc, steps, name)
    return {"cost_mean": r["cost"], "n_seeds": 1, "n_crashed": int(r["crashed"]), "crash_reason": r["crash_reason"],
            "compute_s": float(r["seconds"]), "compile_s": float(r["compile_s"]),
            "latency_p95_ms": 1e3 * float(r["seconds"]) / r["n_steps"], "latency_kind": "mean per sample",
            "sees": sees(sc, "feedback"), "n_steps": r["n_steps"]}


def _mpnc_row(sc, level, epochs, update, horizon, hidden, n_seeds, steps) -> dict:
    from benchmarks.mpnc import mpnc_flight
    from benchmarks.seeds import mpnc_seeds

    stats = mpnc_seeds(sc, level=level, hidden=hidden, horizon=horizon, update=update, epochs=epochs, n_seeds=n_seeds,
                       steps=steps)
    one = mpnc_flight(sc, level=level, hidden=hidden, horizon=horizon, update=update, epochs=epochs, steps=steps,
                      seed=0, progress=False)
    return {**stats, "compute_s": one["seconds"], "compile_s": one["compile_s"],
            "latency_median_ms": 1e3 * one["update_median_s"], "latency_p95_ms": 1e3 * one["update_p95_s"],
            "latency_kind": "per update (plan)", "seed0_cost_chunked": one["cost"],
            "sees": sees(sc, "trains"), "n_steps": one["n_steps"]}


def _peer_items(sc, quick: bool, sys_key: str, steps) -> list:
    """``(key, settings, fn)`` of the peers this system and machine offer (each module says which)."""
    items = []
    for modname in ("benchmarks.ilqr", "benchmarks.peers"):
        try:
            mod = __import__(modname, fromlist=["pareto_items"])
        except ImportError:
            continue
        fn = getattr(mod, "pareto_items", None)
        if fn is not None:
            items += fn(sc, steps=steps, quick=quick, sys_key=sys_key)
    return items


def plot(rows, path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 5.5))
    ax = fig.add_subplot(1, 1, 1)
    ok = [r for r in rows if r.get("status") == "ok" and r.get("compute_s") and r.get("cost_mean") is not None]
    for r in ok:
        style = "o" if r["controller"] == "mpnc" else ("s" if r["controller"] in ("sdre", "lq-heading") else "^")
        color = "tab:red" if r.get("front") else ("0.6" if r.get("n_crashed") else "tab:blue")
        ax.plot(r["compute_s"], r["cost_mean"], style, color=color)
        if r.get("cost_sd"):
            ax.errorbar(r["compute_s"], r["cost_mean"], yerr=r["cost_sd"], color=color, lw=0.8)
        ax.annotate(r["label"], (r["compute_s"], r["cost_mean"]), fontsize=6, xytext=(3, 3),
                    textcoords="offset points")
    fr = sorted((r for r in ok if r.get("front")), key=lambda r: r["compute_s"])
    if fr:
        ax.plot([r["compute_s"] for r in fr], [r["cost_mean"] for r in fr], "-", color="tab:red", lw=1,
                label="front")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("compute per flight [s] (wall, compile excluded)")
    ax.set_ylabel("cost (mean over seeds; bars: sd)")
    ax.set_title("Cost against compute (red: on the front; grey: a seed crashed)")
    ax.grid(True, which="both", lw=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def run(quick: bool = False, out=None, argv=()) -> dict:
    from benchmarks.seeds import check_seeds

    a = options(quick).parse_args(list(argv or []))
    check_seeds(a.seeds, "python -m benchmarks pareto")
    if a.steps is not None and a.steps < 1:
        raise SystemExit(f"python -m benchmarks pareto: error: --steps must be >= 1, got {a.steps}")
    try:
        grid = parse_grid(a.mpnc) if a.mpnc else (QUICK_GRID if quick else MPNC_GRID)
    except ValueError as err:
        raise SystemExit(f"python -m benchmarks pareto: error: {err}") from None
    system, sc, sys_settings = load_scenario(a.system, a.speed)
    sys_key = "|".join(f"{k}={v}" for k, v in sys_settings.items())
    steps_s = a.steps if a.steps is not None else "all"
    items = []
    feedback = ["sdre"] + (["lq-heading"] if "lq-heading" in system.controllers
                           and sc.task.heading_index is not None and sc.task.position_index is not None else [])
    for name in feedback:
        items.append((f"{name}|steps={steps_s}|{sys_key}", {"controller": name, "label": name, "steps": steps_s,
                                                          **sys_settings},
                      lambda name=name: _feedback_row(sc, name, a.steps)))
    for (level, epochs, update, horizon) in grid:
        settings = {"controller": "mpnc", "level": level, "epochs": epochs, "update": update, "horizon": horizon,
                    "hidden": a.hidden, "seeds": a.seeds, "steps": steps_s, **sys_settings,
                    "label": f"L{level} {horizon}/{update} e{epochs}"}
        key = "|".join(f"{k}={v}" for k, v in settings.items() if k != "label")
        items.append((key, settings, lambda level=level, epochs=epochs, update=update, horizon=horizon: _mpnc_row(
            sc, level, epochs, update, horizon, a.hidden, a.seeds, a.steps)))
    if not a.no_peers:
        items += _peer_items(sc, quick, sys_key, a.steps)
    store = RowStore(out, "pareto", progress_desc="pareto", total=len(items))
    rows = [store.run(key, settings, fn) for key, settings, fn in items]
    store.close()
    mask = front([(r["compute_s"], r["cost_mean"]) if r.get("status") == "ok" and not r.get("n_crashed")
                  and r.get("compute_s") is not None and r.get("cost_mean") is not None else None for r in rows])
    for r, f in zip(rows, mask):
        r["front"] = bool(f)
    notes = [f"{describe_system(sys_settings)}, {steps_s} samples; MPNC rows: {a.seeds} seeds each (cost "
             "statistics), compute and latency from seed 0's chunked flight",
             "front: " + ", ".join(r["label"] for r in sorted((r for r in rows if r["front"]),
                                                               key=lambda r: r["compute_s"]))]
    if out:
        path = os.path.join(out, "pareto.png")
        try:
            plot(rows, path)
            notes.append(f"wrote {path}")
        except Exception as err:  # noqa: BLE001 - a plot never costs the rows
            notes.append(f"pareto.png not written: {type(err).__name__}: {err}")
    return {"rows": rows, "columns": ["label", "controller", "cost_mean", "cost_sd", "cost_min", "cost_max",
                                      "n_seeds", "n_crashed", "compute_s", "latency_p95_ms", "latency_kind",
                                      "front", "sees", "status"],
            "notes": notes}
