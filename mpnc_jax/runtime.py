"""Process-level runtime knobs: the size of XLA's CPU thread pool.

Why this exists (measured on the 2-core development VM, jax 0.10.2; numbers in
``benchmarks/RESULTS.md``, "CPU thread pool"): mpnc_jax's hot programs are long
chains of tiny kernels (12 x 12 Riccati doublings, Gauss-Jordan steps, the
rotor's blade grid). XLA:CPU splits each kernel over its intra-op thread pool
(one thread per core by default), and on small kernels the cross-core hand-off
costs more than the split gains: a vmapped batch of 1000 DAREs (n = 12, m = 4)
ran in 196 us per solve with the default 2-thread pool and in 95 us with a
1-thread pool. Compilation uses the same pool, so a 1-thread pool compiles
more slowly (that batch: 2.1 s -> 3.4 s). It is a trade-off, not a free win:
measure with ``python -m benchmarks ... --cpu-threads N``.

JAX offers no option for the pool size: XLA sizes it from the process's CPU
affinity when the CPU backend is created. :func:`set_cpu_threads` therefore
narrows the calling thread's affinity to ``n`` cores for the moment the backend
is created and restores it at once (the process keeps all its cores; only the
pool is smaller). It must run before JAX's first computation, and mpnc_jax never
calls it at import: the ``mpnc`` CLI and the benchmarks call it when asked
(``--cpu-threads N`` or the ``MPNC_CPU_THREADS`` environment variable).
Linux only (``os.sched_setaffinity``).
"""
from __future__ import annotations

import os

__all__ = ["set_cpu_threads", "cpu_threads_from_env", "ENV_VAR"]

#: Environment variable read by the CLI and the benchmarks (not at import).
ENV_VAR = "MPNC_CPU_THREADS"


def _backends_initialized() -> bool:
    from jax._src import xla_bridge  # noqa: PLC0415 - private, but the only way to ask

    return bool(xla_bridge.backends_are_initialized())


def _tids() -> set[int]:
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:
        return set()


def set_cpu_threads(n: int | None) -> int | None:
    """Create JAX's CPU backend with an ``n``-thread XLA pool (see module docstring).

    Args:
      n: pool size, ``1 <= n <= cores available``; ``None`` or ``0`` leaves JAX's
        default (one thread per available core) and does nothing.

    Returns:
      The pool size requested, or None when nothing was done.

    Raises:
      ValueError: ``n`` negative or above the cores this process may use.
      RuntimeError: JAX's backends already exist (the pool can no longer change),
        or the platform has no ``os.sched_setaffinity``.
    """
    if n is None or int(n) == 0:
        return None
    n = int(n)
    if not hasattr(os, "sched_setaffinity"):
        raise RuntimeError("set_cpu_threads needs os.sched_setaffinity (Linux)")
    full = os.sched_getaffinity(0)
    if n < 0 or n > len(full):
        raise ValueError(f"set_cpu_threads: n must be in 1..{len(full)} (cores available), got {n}")
    if _backends_initialized():
        raise RuntimeError(
            "set_cpu_threads must run before JAX's first computation (the CPU backend, and "
            "its thread pool, already exist); call it at the top of the program")
    if n == len(full):
        return n
    import jax  # noqa: PLC0415

    before = _tids()
    os.sched_setaffinity(0, set(sorted(full)[:n]))
    try:
        jax.devices()          # creates the backends (and XLA's CPU pool) now
    finally:
        os.sched_setaffinity(0, full)
        # Threads created during backend start-up inherited the narrow mask; give them
        # the process's cores back (the pool stays n threads; they may float).
        for tid in _tids() - before:
            try:
                os.sched_setaffinity(tid, full)
            except OSError:
                pass
    return n


def cpu_threads_from_env(default: int | None = None) -> int | None:
    """``MPNC_CPU_THREADS`` as an int (``default`` when unset or empty)."""
    raw = os.environ.get(ENV_VAR, "").strip()
    if not raw:
        return default
    try:
        return int(raw)
    except ValueError:
        raise ValueError(f"{ENV_VAR} must be an integer, got {raw!r}") from None
