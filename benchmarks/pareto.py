"""Cost against compute (issue 13, item 3): which controller settings are on the front.

``python -m benchmarks pareto [--system NAME] [--quick] [--out DIR] [--seeds N] [--steps S]``

One row per controller setting on the system's test flight (default the helicopter's):

* ``sdre``, ``lq-heading`` (where the task has a heading): one compiled flight;
* ``mpnc``: level x epochs x update interval x horizon (the grid :data:`MPNC_GRID`, or
  :data:`QUICK_GRID` with ``--quick``, or ``--mpnc L:E:U:N[:key=value...],...`` with the
  optional fields ``hidden``, ``opt`` (dbd or an optax optimizer), ``lr``, ``alpha``, ``ctg``:
  :func:`parse_grid`); each setting flies ``--seeds`` network seeds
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
from typing import NamedTuple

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
    p.add_argument("--mpnc", default=None, metavar="L:E:U:N[:key=value...],...",
                   help="MPNC settings as level:epochs:update:horizon, comma separated, each optionally followed "
                        "by :key=value fields hidden, opt (dbd or an optax name), lr, alpha, ctg (0/1), e.g. "
                        "3:10:5:50:hidden=100:opt=adam:lr=3e-4 (default: MPNC_GRID; quick: QUICK_GRID)")
    p.add_argument("--time-once", action="store_true",
                   help="fly seed 0's timed chunked flight once per MPNC program structure: settings that "
                        "differ only in lr or alpha reuse its compute and latency (rows say compute_from)")
    return p


class MPNCSetting(NamedTuple):
    """One MPNC row of the grid: the four positional fields and the optional ``key=value`` ones
    (None: the scenario's default; ``hidden`` None: ``--hidden``, else the scenario's)."""

    level: str
    epochs: int
    update: int
    horizon: int
    hidden: int | None = None
    opt: str | None = None
    lr: float | None = None
    alpha: float | None = None
    ctg: bool | None = None

    def extras(self) -> dict:
        """The optional fields that were given, in :data:`SPEC_KEYS` order."""
        return {k: getattr(self, k) for k in SPEC_KEYS if getattr(self, k) is not None}

    def label(self) -> str:
        """``L3 25/5 e10`` plus the given optional fields (``h100 adam lr0.0003 a0.5 ctg0``)."""
        txt = f"L{self.level} {self.horizon}/{self.update} e{self.epochs}"
        x = self.extras()
        if "hidden" in x:
            txt += f" h{x['hidden']}"
        if "opt" in x:
            txt += f" {_OPT_SHORT.get(x['opt'], x['opt'])}"
        if "lr" in x:
            txt += f" lr{x['lr']:g}"
        if "alpha" in x:
            txt += f" a{x['alpha']:g}"
        if "ctg" in x:
            txt += f" ctg{int(x['ctg'])}"
        return txt


#: Optional ``key=value`` fields of an MPNC spec (after level:epochs:update:horizon).
SPEC_KEYS = ("hidden", "opt", "lr", "alpha", "ctg")
_OPT_SHORT = {"delta_bar_delta": "dbd"}
_OPT_ALIASES = {"dbd": "delta_bar_delta", "delta-bar-delta": "delta_bar_delta"}
_SPEC_HELP = ("level:epochs:update:horizon[:key=value...] with keys hidden (int >= 1), opt (dbd or an optax "
              "optimizer), lr (> 0), alpha (in [0, 1]), ctg (0 or 1)")


def _spec_value(part: str, key: str, text: str):
    """The value of optional field ``key=text`` of spec ``part`` (ValueError, one line, if bad)."""
    def bad(why):
        return ValueError(f"--mpnc: {part!r}: {key}={text!r} {why}")

    if key == "hidden":
        try:
            v = int(text)
        except ValueError:
            raise bad("is not an integer") from None
        if v < 1:
            raise bad("must be >= 1")
        return v
    if key == "opt":
        import optax

        from mpnc_jax.mpnc.optim import FACTORIES

        name = _OPT_ALIASES.get(text, text)
        if name not in FACTORIES:
            fn = None if name.startswith("_") else getattr(optax, name, None)
            try:
                ok = callable(fn) and isinstance(fn(learning_rate=1e-3), optax.GradientTransformation)
            except Exception:   # noqa: BLE001 - an optax function that is not an optimizer factory
                ok = False
            if not ok:
                raise bad("is neither dbd (delta_bar_delta) nor an optax optimizer taking learning_rate")
        return name
    if key in ("lr", "alpha"):
        try:
            v = float(text)
        except ValueError:
            raise bad("is not a number") from None
        if not np.isfinite(v) or (key == "lr" and v <= 0) or (key == "alpha" and not 0.0 <= v <= 1.0):
            raise bad("must be > 0" if key == "lr" else "must lie in [0, 1]")
        return v
    if key == "ctg":
        if text.lower() not in ("0", "1", "on", "off", "true", "false"):
            raise bad("must be 0 or 1")
        return text.lower() in ("1", "on", "true")
    raise ValueError(f"--mpnc: {part!r}: unknown field {key!r}; the keys are {', '.join(SPEC_KEYS)}")


def parse_grid(text: str) -> tuple:
    """``"3:10:5:25,accurate:10:5:25:hidden=100:opt=adam:lr=3e-4"`` -> tuple of :class:`MPNCSetting`.

    Each comma-separated spec is ``level:epochs:update:horizon`` followed by optional
    ``key=value`` fields (:data:`SPEC_KEYS`): ``hidden`` (neurons), ``opt`` (``dbd`` =
    delta-bar-delta, or the name of an optax optimizer), ``lr`` (the learning rate; for
    delta-bar-delta the scenario's rates scaled so that the initial rate is ``lr``),
    ``alpha`` (eq. 5 blend), ``ctg`` (cost-to-go 0/1). A setting's first four fields
    compare and unpack as the old 4-tuple (``s[:4] == ("3", 10, 5, 25)``).
    ValueError (one line naming the spec) if malformed.
    """
    from mpnc_jax.mpnc.jacobians import LEVELS

    out = []
    for part in text.split(","):
        part = part.strip()
        f = part.split(":")
        if len(f) < 4 or f[0] not in LEVELS:
            raise ValueError(f"--mpnc: {part!r} is not {_SPEC_HELP}; levels: {', '.join(LEVELS)}")
        try:
            e, u, n = (int(v) for v in f[1:4])
        except ValueError:
            raise ValueError(f"--mpnc: {part!r}: epochs, update and horizon must be integers "
                             f"(level:epochs:update:horizon)") from None
        if min(e, u, n) < 1 or u > n:
            raise ValueError(f"--mpnc: {part!r} needs epochs, update >= 1 and update <= horizon")
        extra = {}
        for field in f[4:]:
            key, eq, val = field.partition("=")
            key = key.strip()
            if not eq or not key or not val.strip():
                raise ValueError(f"--mpnc: {part!r}: field {field!r} is not key=value; the keys are "
                                 f"{', '.join(SPEC_KEYS)}")
            if key in extra:
                raise ValueError(f"--mpnc: {part!r}: {key} given twice")
            extra[key] = _spec_value(part, key, val.strip())
        out.append(MPNCSetting(f[0], e, u, n, **extra))
    return tuple(out)


def setting_optimizer(sc, s: MPNCSetting, horizon: int | None = None):
    """The :class:`~mpnc_jax.mpnc.optim.Optimizer` of setting ``s`` on scenario ``sc``; None for the
    scenario's default (neither ``opt`` nor ``lr`` given).

    ``opt`` dbd (or not given) with ``lr``: the scenario's delta-bar-delta rates (its ``optimizer``,
    else :func:`mpnc_jax.scenario.default_optimizer` at the setting's horizon) scaled so that the
    initial rate is ``lr`` (kappa, min and max rate by the same factor). An optax name: that
    optimizer with ``learning_rate = lr`` (default 1e-3).
    """
    from mpnc_jax.mpnc.optim import Optimizer
    from mpnc_jax.scenario import default_optimizer

    if s.opt is None and s.lr is None:
        return None
    if s.opt in (None, "delta_bar_delta"):
        base = sc.optimizer
        if base is None or getattr(base, "name", None) != "delta_bar_delta":
            base = default_optimizer(sc.model, sc.weights, s.horizon if horizon is None else horizon)
        return base if s.lr is None else base.starting_at(float(s.lr))
    return Optimizer(s.opt, {"learning_rate": 1e-3 if s.lr is None else float(s.lr)})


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


def _mpnc_row(sc, level, epochs, update, horizon, hidden, n_seeds, steps, *, optimizer=None, alpha=None,
              cost_to_go=None, timing=None) -> dict:
    """The row of one MPNC setting: ``n_seeds`` seeds' statistics, then seed 0's chunked flight for
    compute and latency. ``alpha``/``cost_to_go`` None: 0.7 / on (what the 4-field rows always flew). ``timing``: a
    dict of seed-0 measurements to use instead of flying seed 0 (``--time-once``)."""
    from benchmarks.mpnc import mpnc_flight
    from benchmarks.seeds import mpnc_seeds

    # None: the benchmarks' own defaults (alpha 0.7, cost-to-go on: mpnc_seeds / mpnc_flight), as before
    alpha = 0.7 if alpha is None else float(alpha)
    cost_to_go = True if cost_to_go is None else bool(cost_to_go)
    common = dict(level=level, hidden=hidden, horizon=horizon, update=update, epochs=epochs, steps=steps,
                  alpha=alpha, cost_to_go=cost_to_go, optimizer=optimizer)
    stats = mpnc_seeds(sc, n_seeds=n_seeds, **common)
    timed = {} if timing is None else {"compute_from": timing["label"]}
    one = timing["one"] if timing is not None else mpnc_flight(sc, seed=0, progress=False, **common)
    return {**stats, "compute_s": one["seconds"], "compile_s": one["compile_s"],
            "latency_median_ms": 1e3 * one["update_median_s"], "latency_p95_ms": 1e3 * one["update_p95_s"],
            "latency_kind": "per update (plan)", "seed0_cost_chunked": None if timing is not None else one["cost"],
            "sees": sees(sc, "trains"), "n_steps": one["n_steps"], "alpha": alpha, "cost_to_go": cost_to_go,
            "optimizer": None if optimizer is None else {"name": optimizer.name, **optimizer.hyperparams},
            "_one": one, **timed}


def _timed_mpnc_row(sc, st: MPNCSetting, hidden, n_seeds, steps, timings) -> dict:
    """:func:`_mpnc_row` of setting ``st``; with ``timings`` (a dict, ``--time-once``) seed 0's chunked
    flight is flown once per program structure (all but ``lr`` and ``alpha``, which are traced
    values) and reused by the settings that differ only there (their rows say ``compute_from``);
    a seed-0 flight that crashed is not reused (it flew fewer samples)."""
    opt = setting_optimizer(sc, st)
    name = getattr(opt if opt is not None else sc.optimizer, "name", None)   # None: the generic default
    structure = (st.level, st.epochs, st.update, st.horizon, hidden, name, True if st.ctg is None else st.ctg)
    timing = None if timings is None else timings.get(structure)
    row = _mpnc_row(sc, st.level, st.epochs, st.update, st.horizon, hidden, n_seeds, steps, optimizer=opt,
                    alpha=st.alpha, cost_to_go=st.ctg, timing=timing)
    one = row.pop("_one")
    if timings is not None and timing is None and not one.get("crashed"):   # a crash flies a shorter flight
        timings[structure] = {"label": st.label(), "one": one}
    return row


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
    timings: dict = {}
    for st in grid:
        st = st if isinstance(st, MPNCSetting) else MPNCSetting(*st)
        hidden = st.hidden if st.hidden is not None else a.hidden
        extras = {k: v for k, v in st.extras().items() if k != "hidden"}
        settings = {"controller": "mpnc", "level": st.level, "epochs": st.epochs, "update": st.update,
                    "horizon": st.horizon, "hidden": hidden, "seeds": a.seeds, "steps": steps_s, **sys_settings,
                    **extras, "label": st.label()}
        key = "|".join(f"{k}={v}" for k, v in settings.items() if k != "label")
        items.append((key, settings, lambda st=st, hidden=hidden: _timed_mpnc_row(
            sc, st, hidden, a.seeds, a.steps, timings if a.time_once else None)))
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
