"""Shared benchmark utilities: machine info, honest timing, tables, result files.

Timing follows brax's practice: the first call (compile) is timed separately and
discarded from the statistics, every run ends with ``block_until_ready``.
"""
from __future__ import annotations

import csv
import datetime as _dt
import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import numpy as np


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict[str, Any]:
    """CPU model, cores, library versions, JAX backend/devices, BLAS env, date (UTC)."""
    import scipy

    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "x64": bool(jax.config.read("jax_enable_x64")),
        "env": {k: os.environ.get(k) for k in
                ("OPENBLAS_NUM_THREADS", "OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE",
                 "OMP_NUM_THREADS", "XLA_FLAGS") if os.environ.get(k) is not None},
        "date_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }


def peak_rss_mb() -> float:
    """Peak resident set size of this process, MiB (Linux ru_maxrss is KiB)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024.0 if sys.platform != "darwin" else r / 2 ** 20


def _block(x):
    return jax.block_until_ready(x)


def time_fn(fn: Callable, *args, repeats: int = 7, number: int = 1) -> dict[str, float]:
    """Time ``fn(*args)``: the first call (compile + run) is reported and discarded.

    Args:
      fn: callable returning JAX arrays (or anything ``block_until_ready`` accepts).
      repeats: timed samples after the first call.
      number: calls per sample (the sample is divided by it).

    Returns:
      ``{"first_s", "median_s", "p95_s", "min_s", "repeats"}`` in seconds per call.
    """
    t0 = time.perf_counter()
    _block(fn(*args))
    first = time.perf_counter() - t0
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(number):
            out = fn(*args)
        _block(out)
        samples.append((time.perf_counter() - t0) / number)
    return {
        "first_s": first,
        "median_s": statistics.median(samples),
        "p95_s": float(np.percentile(samples, 95)),
        "min_s": min(samples),
        "repeats": repeats,
    }


def markdown_table(rows: Sequence[dict], columns: Sequence[str]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    head = "| " + " | ".join(columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def write_results(out_dir: str | os.PathLike, name: str, report: dict) -> list[Path]:
    """Write ``<name>.json`` (everything) and ``<name>.csv`` (the rows) to ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jpath = out / f"{name}.json"
    cpath = out / f"{name}.csv"
    with open(jpath, "w") as f:
        json.dump(report, f, indent=2, default=float)
    rows = report.get("rows", [])
    columns = report.get("columns") or (list(rows[0]) if rows else [])
    with open(cpath, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
    return [jpath, cpath]
