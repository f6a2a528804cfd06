"""Start-up: cold and warm wall time of the README's main job and of ``mpnc fly --controller sdre``, by phase.

Each command runs as a user runs it, in a fresh process (``python -m mpnc_jax.cli``):
*cold* with an empty persistent compilation cache (a new ``--cache-dir``), then
*warm*, the same command again with that cache. The wall time is measured around
the process; the phases come from the CLI's own status timeline (``timings.json``
in ``--out``):

* ``startup_s``: interpreter start, imports and argument checks (wall minus the
  CLI's own timeline);
* ``trim_s``: Newton trim of the truth model; ``linearize_design_s``: the
  quasi-steady linearization and the hover LQ design;
* ``flights_s``: compiling and flying every controller, writing each flight's JSON
  and trajectory (the per-flight compile is in the result files), from the end of the
  set-up (the costliest flight's compile may have started before, during the trim);
* ``finish_s``: plots and the side-by-side files after the last flight.

Goals (issue 11, this 2-core machine): main job cold <= 20 s, warm <= 8 s;
``mpnc fly --controller sdre`` warm <= 5 s. ``--quick`` (CI) times ``mpnc trim``
instead of the flights.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

GOALS = {("main job", "cold"): 20.0, ("main job", "warm"): 8.0, ("fly sdre", "warm"): 5.0}

COMMANDS = {
    "main job": ["compare", "--out", "{out}"],
    "fly sdre": ["fly", "--controller", "sdre", "--out", "{out}"],
    "trim": ["trim", "--json"],
}


def options(quick: bool = False) -> argparse.ArgumentParser:
    """This benchmark's own options (the dispatcher adds --quick, --out, --cpu-devices)."""
    p = argparse.ArgumentParser(prog="python -m benchmarks startup", add_help=False)
    p.add_argument("--repeats", type=int, default=1,
                   help="cold/warm pairs per command; rows report the median (default 1)")
    p.add_argument("--commands", default="trim" if quick else "main job,fly sdre",
                   help=f"comma list from {', '.join(COMMANDS)} (default: main job,fly sdre; quick: trim)")
    return p


def _first(timeline, word, unless=None):
    return next((p["t_s"] for p in timeline if word in p["phase"] and not (unless and unless in p["phase"])), None)


def _last(timeline, word):
    hits = [p["t_s"] for p in timeline if word in p["phase"]]
    return hits[-1] if hits else None


def _diff(a, b):
    return None if a is None or b is None else round(b - a, 3)


def phases(wall: float, timing: dict | None) -> dict:
    """Phase durations (s) from the CLI's ``timings.json`` (see the module docstring)."""
    if not timing:
        return {}
    tl, total = timing["phases"], timing["total_s"]
    t_trim, t_lin = _first(tl, "trimming"), _first(tl, "linearizing")
    # the flights' compile after the set-up, not the costliest flight's compile that the CLI
    # starts on placeholder values before it ("... meanwhile, on placeholder values")
    t_comp, t_flown = _first(tl, "compiling", unless="meanwhile"), _last(tl, "flown in")
    return {"startup_s": round(wall - total, 3), "trim_s": _diff(t_trim, t_lin),
            "linearize_design_s": _diff(t_lin, t_comp), "flights_s": _diff(t_comp, t_flown),
            "finish_s": _diff(t_flown, total)}


def run_once(command: str, cache_dir: str, workdir: str) -> dict:
    """One CLI process; returns wall seconds, exit code and the phases."""
    out = os.path.join(workdir, f"out-{time.monotonic_ns()}")
    argv = [a.replace("{out}", out) for a in COMMANDS[command]] + ["--cache-dir", cache_dir]
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "mpnc_jax.cli", *argv], capture_output=True, text=True,
                       timeout=900)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"mpnc {' '.join(argv)} exited {r.returncode}: {r.stderr.strip()[-500:]}")
    timing = None
    if os.path.exists(os.path.join(out, "timings.json")):
        with open(os.path.join(out, "timings.json")) as fh:
            timing = json.load(fh)
    return {"wall_s": wall, **phases(wall, timing)}


def _median_row(samples: list[dict]) -> dict:
    keys = samples[0].keys()
    return {k: (statistics.median(s[k] for s in samples) if all(s.get(k) is not None for s in samples) else None)
            for k in keys}


def run(quick: bool = False, out=None, argv=()) -> dict:
    a = options(quick).parse_args(list(argv or []))
    commands = [c.strip() for c in a.commands.split(",") if c.strip()]
    bad = [c for c in commands if c not in COMMANDS]
    if bad or a.repeats < 1:
        raise SystemExit(f"python -m benchmarks startup: unknown command(s) {bad}; choose from {list(COMMANDS)}"
                         if bad else "python -m benchmarks startup: --repeats must be >= 1")
    rows = []
    with tempfile.TemporaryDirectory(prefix="mpnc-startup-") as work:
        for command in commands:
            samples = {"cold": [], "warm": []}
            for i in range(a.repeats):
                cache = os.path.join(work, f"cache-{command.replace(' ', '_')}-{i}")
                samples["cold"].append(run_once(command, cache, work))
                samples["warm"].append(run_once(command, cache, work))
            for cache_state, ss in samples.items():
                row = {"command": f"mpnc {' '.join(COMMANDS[command]).replace('{out}', 'DIR')}",
                       "cache": cache_state, "repeats": a.repeats, **_median_row(ss)}
                goal = GOALS.get((command, cache_state))
                row["goal_s"] = goal
                row["met"] = None if goal is None else bool(row["wall_s"] <= goal)
                rows.append(row)
    columns = ["command", "cache", "wall_s", "startup_s", "trim_s", "linearize_design_s", "flights_s",
               "finish_s", "goal_s", "met", "repeats"]
    return {"rows": rows, "columns": columns,
            "notes": ["cold: empty persistent compilation cache; warm: the same command again with it",
                      "phases from the CLI's timings.json; startup_s = wall - the CLI's own timeline"]}
