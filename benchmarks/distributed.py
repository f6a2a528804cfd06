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
    p.add_argument("--n", type=int, default=8 if quick else 64, help="flights (default 64; quick 8)")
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
                     "fly_s": res["wall_seconds"]["moderate"], "command_s": wall})
    t1, t2 = rows[0], rows[1]
    for key in ("fly_s", "command_s"):
        t2[f"efficiency_{key}"] = t1[key] / (2 * t2[key])
    t2["identical_rows"] = costs[1] == costs[2]
    load = os.getloadavg()[0]
    return {"rows": rows, "columns": ["processes", "flights", "chunk", "fly_s", "command_s", "efficiency_fly_s",
                                      "efficiency_command_s", "identical_rows"],
            "notes": [f"efficiency = t_1 / (2 t_2); load average at the end {load:.1f} on {os.cpu_count()} cores "
                      "(other sessions share the machine)"]}
