"""XLA:CPU's small-loop hoisting, set by processes that own their start-up (the CLI, the benchmarks).

XLA:CPU runs a while loop (a ``lax.scan``, ``fori_loop`` or ``while_loop``) in one of two
ways. By default each iteration is a sequence of runtime "thunks", one dispatch per kernel.
A loop that holds no library call (no LAPACK call; observed: no ``dot`` either) and whose
cost analysis reads fewer bytes than ``xla_cpu_small_while_loop_byte_threshold`` is instead
compiled into one function (``xla_cpu_small_call``), which saves that per-kernel dispatch.
mpnc_jax's flights are loops of small kernels (the truth plant's RK4 stages, the Riccati
doubling of 12 x 12 matrices), so which way they run matters.

jaxlib 0.10.2 (what pip installs on Python 3.11) leaves those loops to the thunk runtime;
jaxlib 0.12.1 (Python 3.12+) hoists them with its defaults. With the threshold at 64 KiB,
jaxlib 0.10.2 flew the helicopter's LQ flight ~3x faster and its SDRE flight ~1.25x faster,
for up to ~1 s more compile time per flight program; on jaxlib 0.12.1 the setting changed
nothing measurable (``benchmarks/RESULTS.md``, session 18). The threshold is now 256 KiB: the
SDRE controller's doubling iteration written without library calls
(:data:`mpnc_jax.scenario.SDRE_FLIGHT_OPTIONS`) is hoisted only above 128 KiB; with it the
SDRE flight ran in 0.055 s instead of 0.067 s on jaxlib 0.10.2 (session 21).

The threshold is not a per-program compiler option (XLA rejects it in ``compiler_options``);
only the ``XLA_FLAGS`` environment variable sets it, once per process, before JAX starts its
CPU client. So the library never sets it (importing mpnc_jax changes no global setting);
the ``mpnc`` commands that fly single flights (``trim``, ``fly``, ``compare``) and ``python -m
benchmarks`` (but its Monte-Carlo ones), which own their process, call :func:`hoist_small_loops`
at start-up. Wide batches are another matter: 1024 SDRE Monte-Carlo flights ran *slower* with
it on jaxlib 0.10.2 (33.5-35.9 s against 31.0-31.4 s), and ``mpnc sweep`` (18 speeds as
vmapped batches) gained nothing (19.2 / 9.7 s cold / warm without, 20.2 / 9.9 s with), so
``montecarlo`` and ``sweep`` keep XLA's default. In a script of your own that flies single
flights on jaxlib < 0.12, call it before the first JAX computation, or set the variable
yourself::

    XLA_FLAGS=--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=262144

It is left alone where it cannot act or should not: jaxlib >= 0.12 (hoists these loops by
default; a later XLA may not know the option), an ``XLA_FLAGS`` that already names
``xla_backend_extra_options`` (the user's own setting wins: set the threshold there to choose
another value), and a process whose JAX backends already exist (the variable is read only when
they start). Results of a hoisted loop differ from the thunk runtime's at round-off only (the
helicopter's SDRE flight cost: 2714.732417407275 against ...2733).
"""
from __future__ import annotations

import os
import re
from typing import MutableMapping

__all__ = ["HOIST_OPTION", "HOIST_BYTES", "hoist_flag", "hoist_small_loops", "users_own_setting"]

#: The ``XLA_FLAGS`` flag that carries XLA's backend options (the threshold is one of them).
EXTRA_OPTIONS = "xla_backend_extra_options"
#: The key of ``--xla_backend_extra_options`` that sets XLA:CPU's small-loop threshold (bytes).
HOIST_OPTION = "xla_cpu_small_while_loop_byte_threshold"
#: The threshold set by :func:`hoist_small_loops`, bytes. On jaxlib 0.10.2 the doubling loop of
#: the SDRE flight's Riccati solves (``RiccatiOptions(unbatched="unrolled")``, n = 12) is
#: hoisted at 256 KiB and not at 128 KiB (in a scan of the flight's 450 solves: 35.7 us per
#: solve at 256 KiB, 59.7 at 128 KiB, 78.8 at 64 KiB); 1 MiB and 1e8 were no faster (54.8,
#: 45.1 us; session 21).
HOIST_BYTES = 262144
#: First jaxlib version measured to hoist the flights' loops with its defaults.
_HOISTS_BY_DEFAULT = (0, 12)


def _jaxlib_version() -> tuple[int, ...]:
    """The leading numbers of jaxlib's version: '0.10.2' -> (0, 10, 2), '0.12.0.dev2026' -> (0, 12, 0)."""
    import jaxlib.version

    parts = []
    for p in jaxlib.version.__version__.split(".")[:3]:
        m = re.match(r"\d+", p)
        if m is None:
            break
        parts.append(int(m.group()))
        if m.end() < len(p):   # '0rc1': a pre-release tag ends the number
            break
    return tuple(parts)


def hoist_flag(nbytes: int = HOIST_BYTES) -> str:
    """The ``XLA_FLAGS`` entry that sets the small-loop threshold to ``nbytes``."""
    return f"--{EXTRA_OPTIONS}={HOIST_OPTION}={nbytes}"


def users_own_setting(flags: str) -> bool:
    """Whether ``flags`` (an ``XLA_FLAGS`` value) already names the backend options: the
    user's own setting, which :func:`hoist_small_loops` leaves alone."""
    return EXTRA_OPTIONS in flags


def _backends_started() -> bool:
    try:
        from jax._src import xla_bridge
    except ImportError:   # pragma: no cover - a JAX without that module: assume the worst
        return True
    started = getattr(xla_bridge, "backends_are_initialized", None)
    return True if started is None else bool(started())


def hoist_small_loops(nbytes: int = HOIST_BYTES, environ: MutableMapping[str, str] | None = None) -> str | None:
    """Raise XLA:CPU's small-while-loop threshold to ``nbytes`` in ``XLA_FLAGS``, where that helps.

    Sets ``--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=<nbytes>`` in
    ``environ`` (default ``os.environ``: this process and the processes it starts), appended to
    any flags already there, on jaxlib < 0.12 only, if no ``xla_backend_extra_options`` is set
    yet and (where ``environ`` is ``os.environ``) no JAX backend of this process has started.
    Call it before the first JAX computation; importing jax first is fine.

    Returns the flag it added, or None where it changed nothing (see the module docstring).
    """
    if not isinstance(nbytes, int) or isinstance(nbytes, bool) or nbytes < 0:
        raise ValueError(f"hoist_small_loops: nbytes must be a non-negative int, got {nbytes!r}")
    env = os.environ if environ is None else environ
    flags = env.get("XLA_FLAGS", "")
    if users_own_setting(flags) or _jaxlib_version() >= _HOISTS_BY_DEFAULT:
        return None
    if env is os.environ and _backends_started():
        return None
    flag = hoist_flag(nbytes)
    env["XLA_FLAGS"] = f"{flags} {flag}".strip()
    return flag
