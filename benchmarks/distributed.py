"""Monte Carlo across processes: 1 -> 2 local processes (jax.distributed), efficiency t_1 / (2 t_2).

``python -m benchmarks distributed [--quick] [--out DIR] [--n N] [--chunk C] [--steps S]``

Runs ``mpnc montecarlo --controller sdre --local-processes P`` for P = 1, 2 (helicopter,
moderate wind, uncertainty 1), each P twice into a private compilation cache: the first
run of each P warms the cache for that job layout (a multi-process job's programs need
not share the 1-process job's cache entries), the second is timed; every run writes to
its own directory (finished chunks are resumed from the output directory, so a reused
one would fly nothing). It reports the flying wall time (``wall_seconds`` in
montecarlo.json: process 0's chunks plus the exchange) and the whole command's wall time
(process start-up, trim and design included). Both runs give the same rows (checked).

It also reports what the walls are made of: each process's compile of the chunk program
(``compile_s``; a process compiles before it claims any chunk, and claims the next
unflown chunk whenever it is free), the median seconds per chunk and chunks flown per
process, and ``efficiency_steady`` = (flights per second while flying, summed over the
processes that flew) / (2 x the 1-process figure). The walls and the steady state differ
on CPU because JAX writes persistent-cache entries from process 0 only and a CPU cache
key includes the device assignment: process 1's programs (device 1) are compiled afresh
in every job, so it joins late and small jobs gain little from it.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time


def options(quick: bool = False) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks distributed", add_help=False)
    p.add_argument("--n", type=int, default=16 if quick else 512, help="flights (default 512; quick 16)")
    p.add_argument("--chunk", type=int, default=4 if quick else 16, help="flights per chunk (default 16; quick 4)")
    p.add_argument("--steps", type=int, default=40 if quick else None, help="samples per flight (default all)")
    return p


def run(quick: bool = False, out=None, argv=()) -> dict:
    a = options(quick).parse_args(list(argv or []))
    tmp = tempfile.mkdtemp(prefix="mpnc-dist-bench-")
    env = {**os.environ, "MPNC_CACHE_DIR": os.path.join(tmp, "cache")}
    rows, costs = [], {}
    for procs, timed in ((1, False), (1, True), (2, False), (2, True)):   # untimed: warms the cache
        d = os.path.join(tmp, f"p{procs}-{'timed' if timed else 'warm-up'}")
        cmd = [sys.executable, "-m", "mpnc_jax.cli", "montecarlo", "--controller", "sdre", "--n", str(a.n),
               "--chunk", str(a.chunk), "--wind", "moderate", "--uncertainty", "1", "--out", d, "--quiet",
               "--local-processes", str(procs)] + (["--steps", str(a.steps)] if a.steps else [])
        t0 = time.perf_counter()
        subprocess.run(cmd, env=env, check=True, timeout=3600, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        res = json.load(open(os.path.join(d, "montecarlo.json")))
        if not timed:
            continue
        costs[procs] = [(r["cost"], r["crash_code"]) for r in res["rows"]]
        rows.append({"processes": procs, "flights": a.n, "chunk": a.chunk,
                     "fly_s": res["wall_seconds"]["moderate"], "command_s": wall,
                     **_steady(res["chunk_seconds"]["moderate"], res["compile_seconds"]["moderate"], a.chunk)})
    t1, t2 = rows[0], rows[1]
    for key in ("fly_s", "command_s"):
        t2[f"efficiency_{key}"] = t1[key] / (2 * t2[key])
    if t1["steady_flights_per_s"] and t2["steady_flights_per_s"]:
        t2["efficiency_steady"] = t2["steady_flights_per_s"] / (2 * t1["steady_flights_per_s"])
    t2["identical_rows"] = costs[1] == costs[2]
    load = os.getloadavg()[0]
    return {"rows": rows, "columns": ["processes", "flights", "chunk", "fly_s", "command_s", "compile_s",
                                      "chunks_flown", "chunk_s", "steady_flights_per_s", "efficiency_fly_s",
                                      "efficiency_command_s", "efficiency_steady", "identical_rows"],
            "notes": [f"efficiency = t_1 / (2 t_2); load average at the end {load:.1f} on {os.cpu_count()} cores "
                      "(other sessions share the machine)"]}


def _steady(chunk_seconds: list, compile_seconds: list, chunk: int) -> dict:
    """Per process: compile seconds, chunks flown, median seconds per chunk; and the flights
    per second while flying, summed over the processes that flew (None without any)."""
    by: dict = {}
    for t in chunk_seconds:
        by.setdefault(t["process"], []).append(t["seconds"])
    procs = sorted({c["process"] for c in compile_seconds} | set(by))
    rate = sum(len(v) * chunk / sum(v) for v in by.values() if v) if by else None
    fmt = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
    comp = {c["process"]: c["seconds"] for c in compile_seconds}
    return {"compile_s": "/".join(fmt(comp.get(p)) for p in procs),
            "chunks_flown": "/".join(str(len(by.get(p, []))) for p in procs),
            "chunk_s": "/".join(fmt(sorted(by[p])[len(by[p]) // 2] if by.get(p) else None) for p in procs),
            "steady_flights_per_s": rate}
