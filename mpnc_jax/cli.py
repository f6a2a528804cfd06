"""``mpnc`` command line: trim, fly, compare, sweep, montecarlo.

    mpnc trim [--speed FT_S] [--altitude FT] [--json]
    mpnc fly --controller {lq,lq-heading,sdre,mpnc} [--system NAME] [--speed V] [--out DIR] [MPNC options]
    mpnc compare [--controllers sdre,mpnc] [--system NAME] [--speed V] [--out DIR] [MPNC options]
    mpnc sweep [--controllers lq,lq-heading,sdre] [--system NAME] [--speeds 6:40:2] [--out DIR]
    mpnc montecarlo --controller C --n N [--system NAME] [--wind LEVEL[,LEVEL]] [--uncertainty S] --out DIR

``--system`` (default helicopter) names a registered system (``mpnc_jax.registry``:
the built-ins helicopter, quadrotor and cartpole, a user's entry point, or
``module:attribute``); controllers, speeds and wind levels are the system's.

All commands run in float64 (the CLI turns on ``jax_enable_x64`` at start-up).

Every argument is checked before any expensive work (trim, compile, flight); a
bad one gets a single ``mpnc <command>: error: ...`` line on stderr. ``--out`` is
created and tested for writing at start, and results are written as soon as
they exist (each flight's JSON and trajectory first, plots after them), so a
later failure loses nothing computed.

Cache: on by default, in ``$MPNC_CACHE_DIR`` or else ``$XDG_CACHE_HOME/mpnc_jax``
(``~/.cache/mpnc_jax``): JAX's persistent compilation cache in ``jax/``, the systems'
set-up (the helicopter's trimmed hover plant, keyed by parameters and code version) in
``plants/``. ``--cache-dir DIR`` moves it, ``--no-cache`` or ``MPNC_CACHE_DIR=off`` turns
it off. One status line says where it is.

Exit status: 0 done (every flight flown to the end); 1 failed (trim did not
converge, or an error while running); 2 usage error (nothing was run);
3 done, but a ``fly``/``compare`` flight crashed or left the envelope (its
results are written all the same). ``sweep`` and ``montecarlo`` report crashes
as results and exit 0.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_CRASHED = 0, 1, 2, 3

#: Commands whose process sets XLA:CPU's small-loop hoisting (``mpnc_jax.xla_cpu``, whose
#: docstring has the measurements): they fly single flights, which ran faster with it on
#: jaxlib 0.10; ``montecarlo`` and ``sweep`` fly batches, which did not, and keep XLA's default.
SINGLE_FLIGHT_COMMANDS = ("trim", "fly", "compare")

EPILOG = ("exit status: 0 done; 1 failed (e.g. trim did not converge); 2 usage error (nothing run); "
          "3 done but a flight crashed (fly, compare). Cache: --cache-dir / --no-cache / MPNC_CACHE_DIR.")


class UsageError(Exception):
    """A bad argument found by the CLI's own checks (exit status 2, nothing has run)."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``prog: error: message (see prog --help)``, exit 2."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Appends ``(default: X)`` to every option that has a default worth showing."""

    def _get_help_string(self, action):
        h = action.help or ""
        if "%(default)" in h or action.default in (None, argparse.SUPPRESS) or action.required:
            return h
        if isinstance(action, (argparse._StoreTrueAction, argparse._HelpAction)):
            return h
        return f"{h} (default: %(default)s)"


class Status:
    """One line per set-up phase on stderr, ``[  t s] message``; keeps the timeline."""

    def __init__(self, stream=None, enabled: bool = True):
        self.t0 = time.perf_counter()
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.timeline: list[dict] = []

    def __call__(self, message: str) -> None:
        t = time.perf_counter() - self.t0
        self.timeline.append({"t_s": round(t, 3), "phase": message})
        if self.enabled:
            print(f"[{t:6.1f}s] {message}", file=self.stream, flush=True)


# --- argument checks (no JAX work) -----------------------------------------------------------
def _names(text: str, valid, what: str) -> list[str]:
    """Comma list -> names, each in ``valid``; no empty list, no empty item, no repeats."""
    items = [t.strip() for t in str(text).split(",")]
    if not any(items):
        raise UsageError(f"{what}: empty list; choose from {', '.join(valid)}")
    if any(not t for t in items):
        raise UsageError(f"{what}: empty item in {text!r}; give a comma list such as {','.join(valid[:2])}")
    bad = [t for t in items if t not in valid]
    if bad:
        raise UsageError(f"{what}: unknown name(s) {', '.join(bad)}; choose from {', '.join(valid)}")
    dup = sorted({t for t in items if items.count(t) > 1})
    if dup:
        raise UsageError(f"{what}: repeated name(s) {', '.join(dup)}")
    return items


def _number(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise UsageError(f"{what}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise UsageError(f"{what}: {text!r} is not a finite number")
    return v


def parse_speeds(text: str, system) -> list[float]:
    """``LO:HI:STEP`` or a comma list of speeds -> sorted unique list, each in the system's range."""
    if system.speed is None:
        raise UsageError(f"--speeds: system {system.name!r} has no target-speed parameter to sweep")
    text = str(text).strip()
    if not text:
        raise UsageError("--speeds: empty; give LO:HI:STEP or a comma list, e.g. 6:40:2 or 10,20")
    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise UsageError(f"--speeds: {text!r}: a range is LO:HI:STEP")
        lo, hi, st = (_number(v, "--speeds") for v in parts)
        if st <= 0 or hi < lo:
            raise UsageError(f"--speeds: {text!r}: LO:HI:STEP needs STEP > 0 and HI >= LO")
        n = int(math.floor((hi - lo) / st + 1e-9)) + 1
        if n > 1000:
            raise UsageError(f"--speeds: {text!r} gives {n} speeds (at most 1000)")
        speeds = [lo + i * st for i in range(n)]
    else:
        items = [v.strip() for v in text.split(",")]
        if any(not v for v in items):
            raise UsageError(f"--speeds: empty item in {text!r}")
        speeds = [_number(v, "--speeds") for v in items]
    for v in speeds:
        try:
            system.speed.check(v)
        except ValueError as err:
            raise UsageError(f"--speeds: {err}") from None
    return sorted(set(speeds))


def prepare_out(path: str | None) -> str | None:
    """Create ``--out`` (parents too) and check that it takes a file; ``UsageError`` if not."""
    if path is None:
        return None
    if not str(path).strip():
        raise UsageError("--out: empty path")
    if os.path.exists(path) and not os.path.isdir(path):
        raise UsageError(f"--out {path}: exists and is not a directory")
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, f".mpnc-write-test-{os.getpid()}")
        with open(probe, "w") as fh:
            fh.write("ok")
        os.remove(probe)
    except OSError as err:
        raise UsageError(f"--out {path}: cannot write there ({err.strerror or err})") from None
    return path


def _check_mpnc_options(a) -> None:
    if a.alpha is not None and not (math.isfinite(a.alpha) and 0.0 <= a.alpha <= 1.0):
        raise UsageError(f"--alpha must lie in [0, 1], got {a.alpha}")
    if getattr(a, "lr", None) is not None and not (math.isfinite(a.lr) and a.lr > 0):
        raise UsageError(f"--lr must be > 0, got {a.lr}")
    for k in ("hidden", "horizon", "update", "epochs"):
        if getattr(a, k) is not None and getattr(a, k) < 1:
            raise UsageError(f"--{k} must be >= 1, got {getattr(a, k)}")
    # only a pair given in full is checked here: an option left out takes the system's default,
    # known once its scenario is built (where the pair is checked again, with a one-line error)
    if a.horizon is not None and a.update is not None and a.horizon < a.update:
        raise UsageError(f"--horizon ({a.horizon}) must be >= --update ({a.update})")


def _check_flight_speed(a) -> None:
    sp = a.system_obj.speed
    if sp is None:
        if a.speed is not None:
            raise UsageError(f"--speed: system {a.system_obj.name!r} has no target-speed parameter")
        return
    try:
        a.speed = sp.check(sp.default if a.speed is None else a.speed)
    except ValueError as err:
        raise UsageError(f"--{err}") from None


# --- JAX set-up ------------------------------------------------------------------------------
def default_cache_dir() -> str | None:
    """``$MPNC_CACHE_DIR`` (``off``/``0``/``none``/empty: no cache), else the user cache dir."""
    env = os.environ.get("MPNC_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in ("", "0", "off", "none", "false") else env
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "mpnc_jax")


def setup_jax(a, status: Status) -> None:
    """float64, and the caches: JAX's persistent compilation cache (every program, however
    small) in ``CACHE/jax``, the flight programs' executables keyed before tracing in
    ``CACHE/executables`` (:mod:`mpnc_jax.executables`: a warm run neither traces nor
    compiles them) and the systems' set-up cache (e.g. trimmed plants) in ``CACHE/plants``.
    Sets ``a.plant_cache`` (None when off)."""
    import jax

    import mpnc_jax
    from mpnc_jax.compile import use_executable_store

    mpnc_jax.enable_x64()
    if getattr(a, "xla_hoist", None):
        status(f"XLA:CPU: small loops compiled whole ({a.xla_hoist}; mpnc_jax.xla_cpu)")
    a.plant_cache = None
    use_executable_store(None)
    cache = None if a.no_cache else (a.cache_dir or default_cache_dir())
    if cache is None:
        status("compilation cache: off")
        return
    try:
        os.makedirs(os.path.join(cache, "jax"), exist_ok=True)
    except OSError as err:
        status(f"compilation cache: off ({cache} not writable: {err.strerror or err})")
        return
    jax.config.update("jax_compilation_cache_dir", os.path.join(cache, "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    use_executable_store(os.path.join(cache, "executables"))
    a.plant_cache = os.path.join(cache, "plants")
    status(f"compilation cache: {cache} (--no-cache or MPNC_CACHE_DIR=off to disable)")


def _scenario(a, status: Status, compile_ahead=(), mpnc_opts=None):
    """The system's scenario. ``compile_ahead``: controller names whose costliest flight is
    compiled meanwhile, on the system's placeholder scenario (:func:`_compile_ahead`)."""
    if compile_ahead:
        a.ahead = _compile_ahead(a, compile_ahead, mpnc_opts or {}, status)
    return a.system_obj.build(a.speed, status=status, cache_dir=getattr(a, "plant_cache", None))


#: The latest :func:`_compile_ahead` thread of this process (tests read its outcome).
_last_ahead = None


def _compile_ahead(a, names, mpnc_opts, status: Status):
    """Start compiling the programs of one flight of ``names`` in a thread of its own, on the
    system's placeholder scenario (:attr:`mpnc_jax.registry.System.placeholder`: the real
    one's structure and shapes, meaningless values), while the real set-up (the helicopter's
    trim) runs here: the first flight whose controller plans (MPNC's training, the costly
    program), else the first named. :func:`mpnc_jax.compile.aot` keys executables on
    structure and shapes, so the real flight's compile then finds them done or waits for
    them; the other flights compile after the set-up as before, and fly (and are plotted)
    while that one still compiles. Returns the thread (None without a placeholder); its
    ``flight`` is the name compiled, its ``error`` what failed (also logged at INFO on the
    ``mpnc_jax`` logger), else None: the real set-up and compile report their own errors.
    Not a daemon thread (see :func:`mpnc_jax.systems.helicopter.plant.hover_plant`); a
    failing command does not wait for it (:func:`main`)."""
    import logging
    import threading

    from mpnc_jax.compile import compiling_phrase

    global _last_ahead
    system = a.system_obj
    if system.placeholder is None:
        return None

    def job():
        try:
            ph = system.build_placeholder(a.speed)
            prepared = {n: _prepare(n, ph, mpnc_opts) for n in names}
            thread.flight = next((n for n in names if prepared[n][0].controller.plans), names[0])
            spec, key, jit_whole = prepared[thread.flight]
            status(f"{thread.flight}: {compiling_phrase()} its flight programs meanwhile, on placeholder values")
            from mpnc_jax.flight import compile_flight

            compile_flight(spec, ph.s0, key, jit_whole=jit_whole)
        except Exception as err:  # noqa: BLE001 - only a lost head start: the real compile reports real errors
            thread.error = err
            logging.getLogger("mpnc_jax").info("mpnc_jax: compiling ahead on the placeholder failed", exc_info=True)

    thread = threading.Thread(target=job, name="mpnc compile ahead", daemon=False)
    thread.flight, thread.error = None, None
    _last_ahead = thread
    thread.start()
    return thread


def _mpnc_options(a) -> dict:
    """The MPNC options given on the command line (None: the system's default). ``lr`` only when
    given, so that the Monte-Carlo resume keys of runs without it stay as they were."""
    opts = dict(level=a.level, hidden=a.hidden, horizon=a.horizon, update=a.update, epochs=a.epochs,
                alpha=a.alpha, cost_to_go=False if a.no_cost_to_go else None, seed=a.seed)
    if a.lr is not None:
        opts["lr"] = a.lr
    return opts


def _write_json(path: str, obj) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=2)
    os.replace(tmp, path)


def _plot_safely(status: Status, what: str, fn, *args, **kwargs) -> bool:
    """Run one plotting call; a failure is reported and loses nothing else."""
    try:
        fn(*args, **kwargs)
        return True
    except Exception as err:  # noqa: BLE001 - a plot must never cost the computed results
        print(f"mpnc: warning: could not write {what}: {type(err).__name__}: {err}", file=sys.stderr)
        status(f"plot {what} failed")
        return False


# --- flights ---------------------------------------------------------------------------------
def _prepare(name, sc, mpnc_opts):
    """``(spec, key, jit_whole)`` of the flight of controller ``name`` on scenario ``sc``."""
    import jax

    from mpnc_jax.scenario import flight_spec, make_controller

    ctrl = make_controller(name, sc, **(mpnc_opts if name == "mpnc" else {}))
    return flight_spec(sc, ctrl), jax.random.PRNGKey(int(mpnc_opts.get("seed", 0))), not ctrl.plans


def _compile_all(prepared: dict, s0):
    """Start compiling every prepared flight; ``({name: future of compile seconds}, event)``,
    the event set once every flight's programs are traced and lowered.

    Tracing and lowering hold the GIL, XLA's compiles do not: the flights whose
    controllers plan (the expensive programs, e.g. MPNC's training) are traced first,
    and each next flight starts tracing only once the one before it is lowered, so
    the tracings do not interleave (which delays the costliest program for all) while
    the XLA compiles still overlap.
    """
    import concurrent.futures
    import threading

    from mpnc_jax.flight import compile_flight

    order = sorted(prepared, key=lambda n: not prepared[n][0].controller.plans)
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=len(order))
    futures, gate = {}, None
    for n in order:
        spec, key, jit_whole = prepared[n]
        lowered = threading.Event()

        def job(spec=spec, key=key, jit_whole=jit_whole, before=gate, lowered=lowered):
            if before is not None:
                before.wait()
            return compile_flight(spec, s0, key, jit_whole=jit_whole, on_lowered=lowered.set)

        futures[n] = pool.submit(job)
        gate = lowered
    pool.shutdown(wait=False)
    return futures, gate


def _fly_one(name, sc, out_dir, mpnc_opts, status: Status, progress=True, prepared=None, compiling=None,
             plotter=None):
    """Fly one controller and write its results. ``prepared``: a :func:`_prepare` result;
    ``compiling``: a future of its compile (:func:`mpnc_jax.flight.compile_flight`), waited for;
    ``plotter``: where the plots go (:func:`_save`)."""
    import numpy as np

    from mpnc_jax.flight import flight_metrics, fly

    spec, key, jit_whole = prepared or _prepare(name, sc, mpnc_opts)
    ctrl = spec.controller
    compile_s = None
    if compiling is not None:
        compile_s = compiling.result()
    t0 = time.perf_counter()
    res = fly(spec, sc.s0, key, progress=(name if (not jit_whole and progress) else False), jit_whole=jit_whole,
              status=lambda msg: status(f"{name}: {msg}"))
    wall = time.perf_counter() - t0
    if compile_s is not None:
        res = res._replace(compile_seconds=compile_s)
    status(f"{name}: flown in {res.wall_seconds:.2f} s (compile {res.compile_seconds:.1f} s)")
    m = flight_metrics(res.records, res.final, spec)
    m.update({"system": sc.name, "controller": name, "speed": speed_of(sc),
              "wall_seconds": wall, "run_seconds": res.wall_seconds, "compile_seconds": res.compile_seconds,
              "n_steps": sc.n_steps, "dt_s": sc.plant.dt})
    if ctrl.plans:
        m["training"] = training_health(res.plan_info)
        for line in m["training"]["warnings"]:
            print(f"mpnc: warning: {name}: {line}", file=sys.stderr)
    if name == "mpnc":
        from mpnc_jax.mpnc.jacobians import LEVELS

        cfg = ctrl.cfg
        m["mpnc"] = {"level": next((k for k, v in LEVELS.items() if type(ctrl.strategy) is v), None),
                     "hidden": cfg.hidden, "horizon": cfg.horizon, "update": cfg.update, "epochs": cfg.epochs,
                     "alpha": float(cfg.alpha), "cost_to_go": bool(cfg.use_cost_to_go), "seed": mpnc_opts.get("seed", 0),
                     "learning_rate": getattr(ctrl.optimizer, "hyperparams", {}).get("learning_rate")}
        lat = np.asarray(res.update_seconds)
        m["update_latency_s"] = {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95)),
                                 "max": float(lat.max()), "n": int(lat.size)}
        m["real_time_factor"] = float(sc.n_steps * sc.plant.dt / res.wall_seconds)
        pi = res.plan_info
        if isinstance(pi, dict) and "train_cost_first" in pi:
            m["training_cost_per_update"] = {"first_epoch": np.asarray(pi["train_cost_first"]).tolist(),
                                             "last_epoch": np.asarray(pi["train_cost_last"]).tolist()}
    if out_dir:
        _save(out_dir, name, sc, res, m, status, plotter)
    return res, m


#: A training cost this many times the first update's is reported as divergence.
DIVERGENCE_GROWTH = 1e3


def training_health(plan_info) -> dict:
    """Skipped / non-finite training epochs and cost growth of a planning controller's flight.

    ``plan_info``: per-update info with ``train_costs (U, E)`` and ``train_ok (U, E)``.
    ``diverged`` is True when any epoch was skipped (non-finite cost or gradient) or the
    training cost grew by more than ``DIVERGENCE_GROWTH`` over the first update's;
    ``warnings`` are one-line messages for the CLI.
    """
    import numpy as np

    if not isinstance(plan_info, dict) or "train_costs" not in plan_info:
        return {"diverged": False, "warnings": []}
    costs = np.asarray(plan_info["train_costs"], dtype=float)
    ok = np.asarray(plan_info["train_ok"], dtype=bool)
    skipped = int((~ok).sum())
    nonfinite = int((~np.isfinite(costs)).sum())
    first = costs.reshape(-1)[0] if costs.size else float("nan")
    finite = costs[np.isfinite(costs)]
    growth = float(finite.max() / first) if finite.size and np.isfinite(first) and first > 0 else float("nan")
    warnings = []
    if skipped:
        warnings.append(f"{skipped} of {ok.size} training epochs skipped (non-finite cost or gradient)")
    if np.isfinite(growth) and growth > DIVERGENCE_GROWTH:
        warnings.append(f"training cost grew {growth:.3g}x over the first update's ({first:.3g}): diverging; "
                        "lower the optimizer rates or raise alpha's SDRE share")
    return {"skipped_epochs": skipped, "nonfinite_costs": nonfinite, "epochs": int(ok.size),
            "cost_growth": growth, "diverged": bool(warnings), "warnings": warnings}


def speed_of(sc):
    """The scenario task's target speed (None when it has none)."""
    path = getattr(sc.task, "path", None)
    sp = getattr(path, "speed", getattr(sc.task, "speed", None))
    return None if sp is None else float(sp)


def _controls_plot(sc, t, controls, path, title):
    from mpnc_jax import plots

    m = sc.model
    plots.plot_controls(t, controls, m.u_min, m.u_max, path, names=getattr(m, "control_names", None),
                        units=getattr(m, "control_units", ""), scale=getattr(m, "control_scale", 1.0), title=title)


def _positions(sc, r, field="x"):
    import numpy as np

    idx = sc.task.position_index
    return None if idx is None else np.asarray(getattr(r, field))[:, list(idx)]


def _path_plot(sc, paths, r, path, title):
    import numpy as np

    from mpnc_jax import plots

    wp = getattr(sc.task, "waypoints", None)
    plots.plot_path_3d(paths, _positions(sc, r, "x_des"), path, title=title,
                       waypoints=None if wp is None else np.asarray(wp),
                       frame=getattr(sc.task, "position_frame", "NED"), units=sc.task.position_units)


def _save(out_dir, name, sc, res, m, status: Status, plotter=None):
    """Result JSON and trajectory first (they exist once written), then the plots: drawn
    here, or handed to ``plotter`` (``plotter(fn)``, e.g. a one-thread executor's ``submit``:
    the next flight then flies while they are drawn)."""
    import numpy as np

    r = res.records
    t = np.asarray(r.k) * sc.plant.dt
    _write_json(os.path.join(out_dir, f"result_{name}.json"), m)
    np.savez_compressed(os.path.join(out_dir, f"trajectory_{name}.npz"), t=t, s=np.asarray(r.s), x=np.asarray(r.x),
                        x_des=np.asarray(r.x_des), e=np.asarray(r.e), u=np.asarray(r.u), c=np.asarray(r.c),
                        cost=np.asarray(r.cost), scored=np.asarray(r.scored))
    status(f"{name}: wrote result_{name}.json and trajectory_{name}.npz")
    sc_ = np.asarray(r.scored)
    pos = _positions(sc, r)
    sp = m.get("speed")

    def draw():
        if pos is not None and pos.shape[1] == 3:
            _plot_safely(status, f"path3d_{name}.png", _path_plot, sc, {name: pos[sc_]}, r,
                         os.path.join(out_dir, f"path3d_{name}.png"), f"{name}" + (f" at {sp:g}" if sp else ""))
        _plot_safely(status, f"controls_{name}.png", _controls_plot, sc, t[sc_], {name: np.asarray(r.c)[sc_]},
                     os.path.join(out_dir, f"controls_{name}.png"), f"Commanded controls, {name}")

    draw() if plotter is None else plotter(draw)


def _summary_table(rows: list[dict]) -> str:
    units = next((r["position_units"] for r in rows if r.get("position_units")), "")
    pu = f" [{units}]" if units else ""
    cols = [("controller", "controller", "{}"), ("cost", "cost", "{:.1f}"), ("crashed", "crashed", "{}"),
            ("crash_time_s", "crash t [s]", "{:.2f}"), ("rms_position_error", f"rms pos err{pu}", "{:.2f}"),
            ("max_position_error", f"max pos err{pu}", "{:.2f}"), ("control_effort", "effort [u^2 s]", "{:.4f}"),
            ("run_seconds", "run [s]", "{:.2f}"), ("compile_seconds", "compile [s]", "{:.1f}")]
    head = "| " + " | ".join(c[1] for c in cols) + " |"
    sep = "|" + "|".join("---" for _ in cols) + "|"
    lines = [head, sep]
    for r in rows:
        vals = []
        for key, _, fmt in cols:
            v = r.get(key)
            vals.append("-" if v is None else (fmt.format(v) if not isinstance(v, bool) else str(v)))
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines)


def _crash_lines(rows: list[dict]) -> list[str]:
    return [f"{m['controller']}: CRASHED at t = {m['crash_time_s']:.2f} s: {m['crash_reason']}"
            for m in rows if m["crashed"]]


def _write_timeline(out, status: Status, argv) -> None:
    if out:
        _write_json(os.path.join(out, "timings.json"),
                    {"argv": list(argv), "phases": status.timeline,
                     "total_s": round(time.perf_counter() - status.t0, 3)})


def cmd_fly(a, status: Status) -> int:
    out = prepare_out(a.out)
    setup_jax(a, status)
    opts = _mpnc_options(a)
    sc = _scenario(a, status, compile_ahead=(a.controller,), mpnc_opts=opts)
    _, m = _fly_one(a.controller, sc, out, opts, status)
    print(_summary_table([m]))
    crashes = _crash_lines([m])
    for line in crashes:
        print(f"\n{line}")
    if out:
        _write_json(os.path.join(out, "result.json"), m)
        _write_timeline(out, status, a.argv)
        print(f"\nwrote {out}/result.json, result_{a.controller}.json, trajectory_{a.controller}.npz, "
              f"path3d_{a.controller}.png, controls_{a.controller}.png")
    return EXIT_CRASHED if crashes else EXIT_OK


def cmd_compare(a, status: Status) -> int:
    out = prepare_out(a.out)
    setup_jax(a, status)
    import concurrent.futures
    import importlib

    from mpnc_jax.compile import compiling_phrase

    opts = _mpnc_options(a)
    sc = _scenario(a, status, compile_ahead=tuple(a.controllers), mpnc_opts=opts)
    prepared = {n: _prepare(n, sc, opts) for n in a.controllers}
    status(f"{compiling_phrase()} the programs of {', '.join(a.controllers)} concurrently")
    compiling, all_lowered = _compile_all(prepared, sc.s0)
    # one thread draws every plot while the flights fly; it imports matplotlib (~0.4 s of
    # Python) once the tracings, which need the GIL as much, are done
    drawer = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="mpnc plots")
    if out:   # an import error is reported by the first plot that needs the module
        drawer.submit(lambda: all_lowered.wait() and importlib.import_module("mpnc_jax.plots"))
    rows, results = {}, {}
    waiting = {fut: n for n, fut in compiling.items()}
    for fut in concurrent.futures.as_completed(waiting):   # fly each as soon as it is compiled
        n = waiting[fut]
        res, m = _fly_one(n, sc, out, opts, status, prepared=prepared[n], compiling=fut, plotter=drawer.submit)
        rows[n] = m
        results[n] = res
        if out:   # the side-by-side file grows with every finished flight
            _write_json(os.path.join(out, "compare.json"), [rows[c] for c in a.controllers if c in rows])
        err = (f", rms position error {m['rms_position_error']:.2f} {m['position_units']}"
               if "rms_position_error" in m else "")
        print(f"  {n}: cost {m['cost']:.1f}, crashed {m['crashed']}{err}, {m['wall_seconds']:.1f} s", file=sys.stderr)
    rows = [rows[n] for n in a.controllers]
    results = {n: results[n] for n in a.controllers}
    sp = f" at {a.speed:g} {a.system_obj.speed.units}" if a.speed is not None else ""
    print(f"{a.system_obj.name}: {a.system_obj.description}\nTask{sp}, {sc.n_steps} samples of {sc.plant.dt} s\n")
    print(_summary_table(rows))
    for m in rows:
        if m.get("update_latency_s"):
            L = m["update_latency_s"]
            print(f"\n{m['controller']}: update latency median {L['median'] * 1e3:.0f} ms, p95 {L['p95'] * 1e3:.0f} ms "
                  f"(interval {m['mpnc']['update'] * sc.plant.dt * 1e3:.0f} ms); real-time factor "
                  f"{m['real_time_factor']:.2f}")
    crashes = _crash_lines(rows)
    for line in crashes:
        print(f"\n{line}")
    if out:
        drawer.submit(_plot_safely, status, "the comparison plots", _compare_plots, sc, results, out, status)
    drawer.shutdown(wait=True)   # every plot is written (or its failure reported) before the timeline
    if out:
        _write_timeline(out, status, a.argv)
        print(f"\nwrote {out}/compare.json, result_*.json, trajectory_*.npz and plots")
    return EXIT_CRASHED if crashes else EXIT_OK


def _compare_plots(sc, results: dict, out: str, status: Status) -> None:
    """The side-by-side plots of :func:`cmd_compare` (each failure reported, the rest kept)."""
    import numpy as np

    from mpnc_jax import plots

    t = np.arange(sc.n_steps) * sc.plant.dt
    scored = {n: np.asarray(r.records.scored) for n, r in results.items()}
    idx = sc.task.position_index
    first = next(iter(results.values())).records
    if idx is not None and len(idx) == 3:
        paths = {n: _positions(sc, r.records)[scored[n]] for n, r in results.items()}
        _plot_safely(status, "path3d_compare.png", _path_plot, sc, paths, first,
                     os.path.join(out, "path3d_compare.png"), "Position in the XYZ space")
    _plot_safely(status, "controls_compare.png", _controls_plot, sc, t,
                 {n: np.asarray(r.records.c)[scored[n]] for n, r in results.items()},
                 os.path.join(out, "controls_compare.png"), "Commanded controls")
    if idx is not None:
        pe = {n: np.linalg.norm(np.asarray(r.records.e)[scored[n]][:, list(idx)], axis=1)
              for n, r in results.items()}
        _plot_safely(status, "errors_compare.png", plots.plot_errors, t, pe,
                     os.path.join(out, "errors_compare.png"), units=sc.task.position_units)


def cmd_trim(a, status: Status) -> int:
    setup_jax(a, status)
    rep = a.system_obj.trim_report(a.speed, a.altitude, status=status)
    code = EXIT_OK if rep["converged"] else EXIT_FAILED
    if a.json or a.system_obj.trim_format is None:
        print(json.dumps(rep, indent=2))
    else:
        print(a.system_obj.trim_format(rep))
    if not rep["converged"]:
        print(f"mpnc trim: error: trim did not converge (residual {rep['residual_norm']:.1e})", file=sys.stderr)
    return code


def cmd_sweep(a, status: Status) -> int:
    out = prepare_out(a.out)
    setup_jax(a, status)
    from mpnc_jax.sweep import speed_sweep

    table, first_fail = speed_sweep(a.system_obj, a.controllers, a.speeds, out=out, progress=True, status=status,
                                    cache_dir=a.plant_cache)
    print(table)
    units = a.system_obj.speed.units
    for n in a.controllers:
        ff = first_fail[n]
        print(f"{n}: first failure at {ff['speed']:g} {units} ({ff['reason']})" if ff else
              f"{n}: no failure up to {max(a.speeds):g} {units}")
    if out:
        _write_timeline(out, status, a.argv)
        print(f"\nwrote {out}/sweep.json")
    return EXIT_OK


def cmd_montecarlo(a, status: Status) -> int:
    from mpnc_jax import distributed

    out = prepare_out(a.out)
    if a.dist.local_processes is not None:   # this process supervises N local ones
        child = ["-m", "mpnc_jax.cli", *distributed.strip_options(a.argv, ["--local-processes", "--process-timeout"])]
        return distributed.launch_local(a.dist.local_processes, child, label="mpnc montecarlo",
                                        process_timeout=a.dist.process_timeout,
                                        keeps=f"wind levels already finished are kept in {out}")
    if distributed.initialize(a.dist, label="mpnc montecarlo", code=EXIT_FAILED):
        status(f"process {distributed.process_index()} of {distributed.process_count()} "
               f"(jax.distributed, {len(__import__('jax').local_devices())} local devices)")
    lead = distributed.process_index() == 0   # only process 0 prints results and writes files
    if not lead:
        status.enabled = False
    try:
        return _montecarlo(a, status, out, lead)
    except distributed.ProcessFailure as err:
        distributed.fail("mpnc montecarlo", err, EXIT_FAILED)


def _user_sources(system) -> list[str]:
    """Source files of a system registered from outside mpnc_jax (part of a resume key)."""
    import inspect

    try:
        f = inspect.getsourcefile(system.scenario)
    except TypeError:
        return []
    from pathlib import Path

    import mpnc_jax

    if not f or Path(f).resolve().is_relative_to(Path(mpnc_jax.__file__).resolve().parent):
        return []
    return [f]


def _montecarlo(a, status: Status, out, lead: bool) -> int:
    system = a.system_obj
    if lead and a.wind == ["none"] and a.uncertainty == 0.0:
        print(f"mpnc montecarlo: note: no wind and no uncertainty: all {a.n} flights are identical "
              "(give --wind and/or --uncertainty for a spread)", file=sys.stderr)
    setup_jax(a, status)
    from mpnc_jax.montecarlo import ChunkStore, run_montecarlo, settings_key, train_frozen_mpnc, write_outputs
    from mpnc_jax.scenario import make_controller

    sc = _scenario(a, status)
    perts = {}
    for w in a.wind:   # every perturbation is checked before anything flies
        try:
            perts[w] = system.perturbation(sc, w, a.uncertainty) if system.perturbation else None
        except ValueError as err:
            raise UsageError(str(err)) from None
    opts = {k: v for k, v in _mpnc_options(a).items() if k != "seed"}
    if a.controller == "mpnc-frozen":
        status("training the frozen MPNC network on the nominal flight")
        ctrl = train_frozen_mpnc(sc, a.steps or sc.n_steps, a.seed, lead, **opts)
    else:
        ctrl = make_controller(a.controller, sc, **(opts if a.controller == "mpnc" else {}))
    meta = {"system": system.name, "controller": a.controller, "n": a.n, "wind": a.wind,
            "processes": __import__("jax").process_count(),
            "uncertainty": a.uncertainty, "seed": a.seed, "chunk": a.chunk, "steps": a.steps or sc.n_steps,
            "speed": a.speed, "mpnc": opts if a.controller.startswith("mpnc") else None}
    results, files = {}, []
    import jax

    chunk_eff = a.chunk if a.chunk is not None else -(-a.n // jax.process_count())
    extra = _user_sources(system)
    for w in a.wind:
        settings = {k: v for k, v in meta.items() if k not in ("processes", "wind", "chunk")}
        store = ChunkStore(os.path.join(out, "chunks"),
                           settings_key({**settings, "wind": w, "chunk": chunk_eff}, *extra))
        status(f"flying {a.n} flights, wind {w}, uncertainty {a.uncertainty:g} (finished chunks kept in {store.dir})")
        res = run_montecarlo(sc, ctrl, a.n, perts[w], a.seed, a.chunk, n_steps=a.steps, progress=lead,
                             label=f"montecarlo {a.controller} {w}", store=store)
        if res.resumed_chunks:
            status(f"wind {w}: {res.resumed_chunks} of {-(-a.n // chunk_eff)} chunks resumed from {store.dir}")
        results[w] = res
        if not lead:
            continue
        s = res.summary
        print(f"{a.controller} wind={w} uncertainty={a.uncertainty:g}: n={s['n']} crash rate "
              f"{100 * s['crash_rate']:.1f}% {s['crash_reasons'] or ''}; cost median {s['cost_all']['p50']:.1f} "
              f"(p5 {s['cost_all']['p5']:.1f}, p95 {s['cost_all']['p95']:.1f}); {res.wall_seconds:.1f} s")
        # every finished wind level is on disk before the next one starts
        files = write_outputs(out, results, meta, waypoints=getattr(sc.task, "waypoints", None))
    if not lead:
        return EXIT_OK
    _write_timeline(out, status, a.argv)
    print("wrote " + ", ".join(files))
    return EXIT_OK


# --- parser ----------------------------------------------------------------------------------
def _common(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("set-up")
    g.add_argument("--cache-dir", default=None, metavar="DIR",
                   help="cache directory: compiled programs in DIR/jax, trimmed plants in DIR/plants "
                        "(default: $MPNC_CACHE_DIR, else ~/.cache/mpnc_jax)")
    g.add_argument("--no-cache", action="store_true", help="run without the persistent compilation cache")
    g.add_argument("--quiet", action="store_true", help="no status lines on stderr")


def _system_arg(p: argparse.ArgumentParser) -> None:
    from mpnc_jax import registry

    p.add_argument("--system", default="helicopter", metavar="NAME",
                   help=f"system to fly: {', '.join(registry.names())}, or module:attribute of a user's "
                        "mpnc_jax.registry.System")


def _add_mpnc_options(p: argparse.ArgumentParser) -> None:
    from mpnc_jax.mpnc.jacobians import LEVELS

    from mpnc_jax.scenario import mpnc_defaults

    d = mpnc_defaults()
    sys_d = " (default: the system's; otherwise {})"
    g = p.add_argument_group("MPNC options (controller mpnc; defaults: the system's own, else the paper's)")
    g.add_argument("--level", default=None, choices=list(LEVELS),
                   help="Jacobian strategy / simplification level" + sys_d.format(d["level"]))
    g.add_argument("--hidden", type=int, default=None, help="hidden neurons" + sys_d.format(d["hidden"]))
    g.add_argument("--horizon", type=int, default=None, help="horizon N in samples" + sys_d.format(d["horizon"]))
    g.add_argument("--update", type=int, default=None, help="update interval in samples" + sys_d.format(d["update"]))
    g.add_argument("--epochs", type=int, default=None, help="training epochs per update" + sys_d.format(d["epochs"]))
    g.add_argument("--alpha", type=float, default=None, help="NN share alpha in [0, 1]" + sys_d.format(d["alpha"]))
    g.add_argument("--no-cost-to-go", action="store_true", help="drop the SDRE cost-to-go e'P(x)e")
    g.add_argument("--lr", type=float, default=None,
                   help="initial learning rate of the MPNC optimizer: the system's rates scaled to start at LR "
                        "(default: the system's; helicopter 6e-6, 2e-6 before session 6)")
    g.add_argument("--seed", type=int, default=0, help="PRNG seed of the network initialization")


def _out_arg(p, what: str, required: bool = False) -> None:
    p.add_argument("--out", default=None, required=required, metavar="DIR",
                   help=f"directory for {what}; created at start (default: write nothing)" if not required
                   else f"directory for {what}; created at start")


def build_parser() -> argparse.ArgumentParser:
    from mpnc_jax.montecarlo import MC_CONTROLLERS
    from mpnc_jax.scenario import CONTROLLERS
    from mpnc_jax.sweep import SWEEP_CONTROLLERS

    kw = dict(formatter_class=_Formatter, epilog=EPILOG)
    p = _Parser(prog="mpnc", description=__doc__.split("\n\n")[0], **kw)
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser, metavar="COMMAND")

    t = sub.add_parser("trim", help="trim the system and print its trim report (helicopter: controls, attitude, "
                       "flapping, inflow, power)", description="Trim of the system's truth model in level flight "
                       "(systems with a trim report: the helicopter).", **kw)
    _system_arg(t)
    t.add_argument("--speed", type=float, default=0.0, help="level forward speed in [0, 250] ft/s (0: hover)")
    t.add_argument("--altitude", type=float, default=100.0, help="altitude in [0, 20000] ft")
    t.add_argument("--json", action="store_true", help="print the report as JSON")
    _common(t)
    t.set_defaults(fn=cmd_trim)

    speed_help = "target speed along the system's path (default: the system's, 20 ft/s for the helicopter)"
    f = sub.add_parser("fly", help="fly the system's test path with one controller",
                       description="Fly the system's test path with one controller; print its metrics.", **kw)
    _system_arg(f)
    f.add_argument("--controller", required=True, choices=list(CONTROLLERS),
                   help="controller: constant-gain LQ, heading-scheduled LQ, SDRE or MPNC (required)")
    f.add_argument("--speed", type=float, default=None, help=speed_help)
    _out_arg(f, "result.json, trajectory .npz and PNG plots")
    _add_mpnc_options(f)
    _common(f)
    f.set_defaults(fn=cmd_fly)

    c = sub.add_parser("compare", help="fly several controllers on the test trajectory, side by side",
                       description="Fly several controllers on the system's test path and tabulate them.", **kw)
    _system_arg(c)
    c.add_argument("--controllers", default="sdre,mpnc",
                   help=f"comma list of controllers from {','.join(CONTROLLERS)}")
    c.add_argument("--speed", type=float, default=None, help=speed_help)
    _out_arg(c, "compare.json, per-flight results, trajectories and plots")
    _add_mpnc_options(c)
    _common(c)
    c.set_defaults(fn=cmd_compare)

    s = sub.add_parser("sweep", help="find the target speed at which each controller first fails",
                       description="Fly each controller at many target speeds (one vmapped batch) and report "
                                   "the first failing speed.", **kw)
    _system_arg(s)
    s.add_argument("--controllers", default=None,
                   help=f"comma list of controllers from {','.join(SWEEP_CONTROLLERS)} (default: those the "
                        "system offers; helicopter: lq,lq-heading,sdre)")
    s.add_argument("--speeds", default="6:40:2", help="LO:HI:STEP or a comma list, in the system's speed units")
    _out_arg(s, "sweep.json")
    _common(s)
    s.set_defaults(fn=cmd_sweep)

    m = sub.add_parser("montecarlo", help="Monte-Carlo flights in wind with plant-parameter uncertainty",
                       description="Vmapped Monte-Carlo flights of one controller in Dryden turbulence with "
                                   "plant-parameter uncertainty.", **kw)
    _system_arg(m)
    m.add_argument("--controller", required=True, choices=list(MC_CONTROLLERS),
                   help="controller (mpnc-frozen: trained once on the nominal flight, then fixed; "
                        "mpnc: retrains online) (required)")
    m.add_argument("--n", type=int, required=True, help="flights per wind level, > 0 (required)")
    m.add_argument("--wind", default="none", help="turbulence level or a comma list of levels of the system "
                   "(helicopter: none, light, moderate, severe)")
    m.add_argument("--uncertainty", type=float, default=0.0, help="parameter-uncertainty scale, >= 0")
    m.add_argument("--chunk", type=int, default=None, help="flights per compiled call (default: all N)")
    m.add_argument("--steps", type=int, default=None, help="samples per flight (default: the whole test path)")
    m.add_argument("--speed", type=float, default=None, help=speed_help)
    _out_arg(m, "montecarlo.json/.csv and plots", required=True)
    _add_mpnc_options(m)
    _common(m)
    from mpnc_jax import distributed

    distributed.add_options(m)
    m.set_defaults(fn=cmd_montecarlo)
    return p


def _validate(a) -> None:
    """All argument checks; raises UsageError. Runs before any JAX work."""
    from mpnc_jax import registry
    from mpnc_jax.sweep import SWEEP_CONTROLLERS

    try:
        a.system_obj = system = registry.get(a.system)
    except ValueError as err:
        raise UsageError(f"--system: {err}") from None
    if a.cmd == "trim":
        if system.trim_report is None:
            raise UsageError(f"--system {system.name}: has no trim report")
        try:
            if system.trim_check is not None:
                system.trim_check(a.speed, a.altitude)
        except ValueError as err:
            raise UsageError(str(err).replace("trim speed", "--speed").replace("trim altitude", "--altitude")) from None
        return
    if hasattr(a, "alpha"):
        _check_mpnc_options(a)
    if a.cmd in ("fly", "compare", "montecarlo"):
        _check_flight_speed(a)
    if a.cmd in ("fly", "montecarlo") and a.controller not in (*system.controllers, "mpnc-frozen"):
        raise UsageError(f"--controller {a.controller}: system {system.name} offers {', '.join(system.controllers)}")
    if a.cmd == "compare":
        a.controllers = _names(a.controllers, list(system.controllers), "--controllers")
    if a.cmd == "sweep":
        if system.speed is None:
            raise UsageError(f"--system {system.name}: has no target-speed parameter to sweep")
        offered = [c for c in SWEEP_CONTROLLERS if c in system.controllers]
        a.controllers = _names(",".join(offered) if a.controllers is None else a.controllers, offered,
                               "--controllers")
        a.speeds = parse_speeds(a.speeds, system)
    if a.cmd == "montecarlo":
        a.wind = _names(a.wind, list(system.wind_levels), "--wind")
        if a.n <= 0:
            raise UsageError(f"--n must be positive, got {a.n}")
        if a.chunk is not None and not (1 <= a.chunk <= a.n):
            raise UsageError(f"--chunk must lie in [1, N={a.n}], got {a.chunk}")
        if not math.isfinite(a.uncertainty) or a.uncertainty < 0:
            raise UsageError(f"--uncertainty must be finite and >= 0, got {a.uncertainty}")
        if a.uncertainty > 0 and system.perturbation is None:
            raise UsageError(f"--uncertainty: system {system.name} has no perturbation model")
        if a.steps is not None and a.steps < 1:
            raise UsageError(f"--steps must be >= 1, got {a.steps}")
        from mpnc_jax import distributed

        try:
            a.dist = distributed.settings_from_args(a)
        except ValueError as err:
            raise UsageError(str(err)) from None


def main(argv=None) -> int:
    """The ``mpnc`` command: ``argv`` (default ``sys.argv[1:]``) -> exit status. Called
    without ``argv`` (as a program), a failing command exits at once, without waiting for a
    compile still running in a worker thread; with ``argv`` (in-process) it always returns."""
    program = argv is None
    argv = list(sys.argv[1:] if argv is None else argv)
    # "--speeds -5,10": argparse would read -5,10 as an option; bind it to --speeds so
    # that the range check can answer
    for i, tok in enumerate(argv[:-1]):
        if tok == "--speeds" and argv[i + 1].startswith("-"):
            argv[i:i + 2] = [f"--speeds={argv[i + 1]}"]
            break
    status = Status()
    p = build_parser()
    try:
        a = p.parse_args(argv)
    except SystemExit as ex:   # argparse: --help (0) or a usage error (2), already printed
        return int(ex.code or 0)
    a.argv = argv
    status.enabled = not a.quiet
    from mpnc_jax.xla_cpu import hoist_small_loops

    # before any JAX computation starts the CPU client (jaxlib < 0.12 only; mpnc_jax.xla_cpu),
    # for the commands that fly single flights (measured faster); not for the batched ones
    a.xla_hoist = hoist_small_loops() if a.cmd in SINGLE_FLIGHT_COMMANDS else None
    sub = f"mpnc {a.cmd}"
    try:
        _validate(a)
        return a.fn(a, status)
    except UsageError as err:
        print(f"{sub}: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except (ValueError, RuntimeError) as err:   # e.g. a trim that does not converge, an LQ design that fails
        print(f"{sub}: error: {err}", file=sys.stderr)
        ahead = getattr(a, "ahead", None)
        if program and ahead is not None and ahead.is_alive():
            _exit_now(EXIT_FAILED)   # the flights' compile started ahead is of no use now
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(f"{sub}: interrupted (results written so far are kept)", file=sys.stderr)
        _exit_now(130)


def _exit_now(code: int) -> None:
    """Flush both streams and end the process with ``code`` at once, without waiting for
    compiles still running in worker threads (``os._exit``: no interpreter shutdown)."""
    sys.stderr.flush()
    sys.stdout.flush()
    os._exit(code)


if __name__ == "__main__":
    sys.exit(main())
