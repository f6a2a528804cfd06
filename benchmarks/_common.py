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
import re
import resource
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import jax.extend.core  # noqa: F401 - jaxpr types for jaxpr_flops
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


# --------------------------------------------------------------------------- resumable rows


def row_machine() -> dict[str, Any]:
    """The compact machine record stored in every row: CPU, cores, JAX, backend, load, date (UTC)."""
    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = None
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "jax": jax.__version__,
            "backend": jax.default_backend(), "loadavg": load, "git": git_revision(),
            "date_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}


def git_revision() -> str | None:
    """``HEAD`` commit of the repository the benchmarks run from, ``+dirty`` with uncommitted edits."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (head + ("+dirty" if dirty else "")) or None


def _nonfinite_fields(d: dict) -> list[str]:
    bad = []
    for k, v in d.items():
        if isinstance(v, (float, np.floating)) and not np.isfinite(v):
            bad.append(k)
    return bad


_SEEDS_SUFFIX = re.compile(r"\|seeds=\d+$")


class RowStore:
    """Benchmark rows written as they complete; a rerun with the same ``out`` resumes.

    Rows go to ``out/<name>.jsonl``, one JSON object per line, appended and flushed
    as each finishes (an interrupted run keeps them). On construction the file is
    read back and rows whose ``key`` is already there are not run again
    (:meth:`run` returns the stored row with ``"resumed": True``). Without ``out``
    nothing is written and nothing is resumed.

    Every row carries ``key``, the ``settings`` given, ``status`` (``"ok"``,
    ``"error"``: an exception, message in ``error``; ``"non-finite"``: a float
    result was NaN/inf, fields in ``nonfinite``), ``row_seconds`` and ``machine``
    (:func:`row_machine`). Exceptions are caught and recorded: the benchmark goes on.

    ``reuse``: names of other benchmarks whose rows in the same ``out`` may stand in
    for this one's (same key = same measurement, e.g. ``mpnc`` reusing the flights
    ``levels`` made); a reused row is copied into this file with ``reused_from``.
    A row of another benchmark whose key ends in ``|seeds=N`` (a seed row of
    ``levels`` or ``grid``: its timed flight is seed 0, the single-seed measurement,
    plus the other seeds' statistics) also stands in for the key without that suffix.
    """

    def __init__(self, out: str | os.PathLike | None, name: str, *, progress_desc: str | None = None,
                 total: int | None = None, reuse: Sequence[str] = ()):
        self.path = Path(out) / f"{name}.jsonl" if out else None
        self.done: dict[str, dict] = {}
        self.reusable: dict[str, dict] = {}
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.done = self._read(self.path)
            for other in reuse:
                for k, row in self._read(self.path.parent / f"{other}.jsonl").items():
                    if row.get("status") == "ok":
                        self.reusable[k] = {**row, "reused_from": other}
                        base = _SEEDS_SUFFIX.sub("", k)
                        if base != k:
                            self.reusable.setdefault(base, {**row, "key": base, "reused_from": other})
        self.bar = None
        if progress_desc is not None and total:
            from mpnc_jax.progress import Progress

            self.bar = Progress(total, desc=progress_desc)

    @staticmethod
    def _read(path: Path) -> dict[str, dict]:
        rows: dict[str, dict] = {}
        if path.exists():
            for line in path.read_text().splitlines():
                line = line.strip()
                if not line:
                    continue
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:   # a line cut short by an interruption
                    continue
                rows[row["key"]] = row
        return rows

    def _append(self, row: dict) -> None:
        if self.path is not None:
            import fcntl

            with open(self.path, "a") as f:   # several processes of one job may share the store
                fcntl.flock(f, fcntl.LOCK_EX)
                try:
                    f.write(json.dumps(row, default=_json_default) + "\n")
                    f.flush()
                    os.fsync(f.fileno())
                finally:
                    fcntl.flock(f, fcntl.LOCK_UN)

    def refresh(self) -> dict[str, dict]:
        """Read the file again (rows other processes of the job appended); returns ``done``."""
        if self.path is not None:
            self.done.update(self._read(self.path))
        return self.done

    def run(self, key: str, settings: dict, fn: Callable[[], dict]) -> dict:
        """Row ``key``: the stored one if finished before, else ``{**settings, **fn()}`` (recorded)."""
        if key in self.done:
            row = dict(self.done[key])
            row["resumed"] = True
            self._tick(key)
            return row
        if key in self.reusable:
            row = {**self.reusable[key], **settings}
            self._append(row)
            self.done[key] = row
            self._tick(key)
            return dict(row)
        t0 = time.perf_counter()
        try:
            res = fn()
            status = "ok"
            err = None
        except Exception as exc:   # noqa: BLE001 - one failed configuration must not stop the benchmark
            import traceback

            res = {}
            status = "error"
            err = f"{type(exc).__name__}: {exc}"
            traceback.print_exc(file=sys.stderr)
        row = {"key": key, **settings, **res}
        bad = _nonfinite_fields(res)
        if status == "ok" and bad:
            status = "non-finite"
            row["nonfinite"] = bad
        row["status"] = status
        if err:
            row["error"] = err[:2000]
        row["row_seconds"] = time.perf_counter() - t0
        row["machine"] = row_machine()
        self._append(row)
        self.done[key] = row
        self._tick(key)
        return row

    def _tick(self, key):
        if self.bar is not None:
            self.bar.update(1, last=key)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


# --------------------------------------------------------------------------- XLA analyses


def xla_cost(compiled) -> dict[str, float]:
    """``flops``, ``transcendentals``, ``bytes_accessed`` from XLA's cost analysis of a compiled program.

    Note: XLA's HLO cost analysis counts the body of a while loop (every ``lax.scan``,
    ``fori_loop`` and ``while_loop``) ONCE, whatever its trip count; see
    :func:`jaxpr_flops` for a loop-aware count.
    """
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    ca = ca or {}
    return {"flops": float(ca.get("flops", float("nan"))),
            "transcendentals": float(ca.get("transcendentals", float("nan"))),
            "bytes_accessed": float(ca.get("bytes accessed", float("nan")))}


def xla_memory_mb(compiled) -> dict[str, float]:
    """XLA memory analysis of a compiled program, MiB: arguments, outputs, temporaries, total."""
    m = compiled.memory_analysis()
    if m is None:
        return {}
    mb = 2.0 ** 20
    arg, out, tmp = m.argument_size_in_bytes, m.output_size_in_bytes, m.temp_size_in_bytes
    alias = getattr(m, "alias_size_in_bytes", 0)
    return {"arg_mb": arg / mb, "out_mb": out / mb, "temp_mb": tmp / mb, "total_mb": (arg + out + tmp - alias) / mb}


# --------------------------------------------------------------------------- loop-aware flop count

#: Elementwise primitives XLA counts as transcendentals (not in ``flops``).
_TRANSCENDENTAL = {"exp", "exp2", "log", "log1p", "expm1", "sin", "cos", "tan", "tanh", "asin", "acos",
                   "atan", "atan2", "sinh", "cosh", "asinh", "acosh", "atanh", "logistic", "pow", "sqrt",
                   "rsqrt", "cbrt", "erf", "erfc", "erf_inv", "lgamma", "digamma"}
#: Elementwise primitives counted as one flop per output element.
_ELEMENTWISE = {"add", "sub", "mul", "div", "rem", "neg", "max", "min", "abs", "sign", "floor", "ceil",
                "round", "integer_pow", "square", "select_n", "clamp", "eq", "ne", "lt", "le", "gt", "ge",
                "and", "or", "not", "xor", "is_finite", "nextafter", "add_any", "reciprocal", "copysign"}
_REDUCE = {"reduce_sum", "reduce_max", "reduce_min", "reduce_prod", "reduce_and", "reduce_or",
           "argmax", "argmin", "cumsum", "cumprod", "cummax", "cummin", "cumlogsumexp"}


def _size(aval) -> int:
    shape = getattr(aval, "shape", ())
    return int(np.prod(shape)) if shape else 1


def _sub_jaxprs(params):
    for v in params.values():
        for item in (v if isinstance(v, (tuple, list)) else (v,)):
            if isinstance(item, jax.extend.core.ClosedJaxpr):
                yield item.jaxpr
            elif isinstance(item, jax.extend.core.Jaxpr):
                yield item


def jaxpr_flops(jaxpr, *, while_trips: float = 1.0) -> dict[str, float]:
    """Loop-aware flop count of a jaxpr (``jax.make_jaxpr(f)(*args)``), XLA's conventions.

    * ``dot_general``: ``2 * batch * M * N * K``; elementwise arithmetic and comparisons:
      one flop per output element; transcendental functions (exp, sin, sqrt, pow, ...):
      counted in ``transcendentals`` as XLA does; reductions: one flop per input element;
      data movement (reshape, slice, gather, broadcast, ...): zero.
    * ``scan``: body x ``length`` (so ``fori_loop`` with static bounds is exact);
      ``cond``: the most expensive branch; ``while`` (data-dependent trip count, e.g. the
      SDA Riccati iteration): (cond + body) x ``while_trips``, and the number of such
      loop executions is returned in ``while_executions`` so the assumption is visible.
    * calls (``pjit``, ``custom_jvp_call``, ``custom_vjp_call``, ``remat``, ...): recursed once.

    Returns ``{"flops", "transcendentals", "while_executions"}`` (per call of the jaxpr).
    """
    if isinstance(jaxpr, jax.extend.core.ClosedJaxpr):
        jaxpr = jaxpr.jaxpr
    fl = tr = wh = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        p = eqn.params
        if name == "scan":
            sub = jaxpr_flops(p["jaxpr"], while_trips=while_trips)
            n = float(p["length"])
            fl, tr, wh = fl + n * sub["flops"], tr + n * sub["transcendentals"], wh + n * sub["while_executions"]
        elif name == "while":
            b = jaxpr_flops(p["body_jaxpr"], while_trips=while_trips)
            c = jaxpr_flops(p["cond_jaxpr"], while_trips=while_trips)
            fl += while_trips * (b["flops"] + c["flops"])
            tr += while_trips * (b["transcendentals"] + c["transcendentals"])
            wh += 1.0 + while_trips * (b["while_executions"] + c["while_executions"])
        elif name == "cond":
            subs = [jaxpr_flops(br, while_trips=while_trips) for br in p["branches"]]
            best = max(subs, key=lambda d: d["flops"] + d["transcendentals"])
            fl, tr, wh = fl + best["flops"], tr + best["transcendentals"], wh + best["while_executions"]
        elif name == "dot_general":
            (lc, rc), (lb, rb) = p["dimension_numbers"]
            lhs, rhs = eqn.invars[0].aval.shape, eqn.invars[1].aval.shape
            batch = int(np.prod([lhs[i] for i in lb])) if lb else 1
            k = int(np.prod([lhs[i] for i in lc])) if lc else 1
            m = int(np.prod([d for i, d in enumerate(lhs) if i not in lc and i not in lb]))
            n = int(np.prod([d for i, d in enumerate(rhs) if i not in rc and i not in rb]))
            fl += 2.0 * batch * m * n * k
        elif name in _TRANSCENDENTAL:
            tr += sum(_size(v.aval) for v in eqn.outvars)
        elif name in _ELEMENTWISE:
            fl += sum(_size(v.aval) for v in eqn.outvars)
        elif name in _REDUCE:
            fl += _size(eqn.invars[0].aval)
        else:
            for sub_j in _sub_jaxprs(p):
                sub = jaxpr_flops(sub_j, while_trips=while_trips)
                fl, tr, wh = fl + sub["flops"], tr + sub["transcendentals"], wh + sub["while_executions"]
    return {"flops": fl, "transcendentals": tr, "while_executions": wh}


# --------------------------------------------------------------------------- systems


def add_system_options(p, *, speed: bool = True):
    """``--system NAME`` (default helicopter; any name of :func:`mpnc_jax.registry.names`
    or ``module:attribute``) and, with ``speed``, ``--speed V`` (the task's target speed,
    default the system's own; only for systems with a speed parameter)."""
    p.add_argument("--system", default="helicopter", metavar="NAME",
                   help="system from the registry (default helicopter; mpnc_jax.registry.names(), "
                        "or module:attribute)")
    if speed:
        p.add_argument("--speed", type=float, default=None, metavar="V",
                       help="target speed of the system's task (default: the system's default; only for "
                            "systems with a speed parameter)")
    return p


def load_scenario(system: str = "helicopter", speed: float | None = None):
    """``(System, Scenario, settings)`` for a ``--system`` name: the registry's system, its
    scenario at ``speed`` (its default when None) and the row settings that identify it
    (``system``, ``speed``, ``speed_units``; speed None for a system without one)."""
    from mpnc_jax import registry

    try:
        sysm = registry.get(system)
        sc = sysm.build(speed=speed)
    except ValueError as err:   # a bad --system or --speed: one line, no traceback
        raise SystemExit(f"python -m benchmarks: error: {err}") from None
    if sysm.speed is None:
        settings = {"system": sysm.name, "speed": None, "speed_units": None}
    else:
        v = sysm.speed.check(sysm.speed.default if speed is None else speed)
        settings = {"system": sysm.name, "speed": v, "speed_units": sysm.speed.units}
    return sysm, sc, settings


def describe_system(settings: dict) -> str:
    """``helicopter at 20 ft/s`` / ``pendulum`` for notes."""
    s = settings["system"]
    return f"{s} at {settings['speed']:g} {settings['speed_units']}" if settings.get("speed") is not None else s


def tolerated_errors(weights) -> np.ndarray:
    """Per-component tolerated error ``e_max = 1 / sqrt(Q_ii)`` (Bryson's rule read back;
    the helicopter's ``E_MAX`` at its default weights), ones where ``Q_ii <= 0``."""
    q = np.diag(np.asarray(weights.Q, dtype=float))
    return np.where(q > 0, 1.0 / np.sqrt(np.where(q > 0, q, 1.0)), 1.0)
