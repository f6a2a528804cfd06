"""XLA compiler options for mpnc_jax's own compiled programs, and :func:`jit`.

mpnc_jax's programs are long chains of small kernels (the rotor's blade grid,
12 x 12 Riccati doublings, RK4 stages). On XLA:CPU (jax 0.10.2) the MLIR-based
"fusion emitters" cost far more compile time and compiler memory than the
classic emitters here and buy no run time. Measured on the 2-core development VM
(``benchmarks/RESULTS.md``, "Compile time"), with ``xla_cpu_use_fusion_emitters``
off: the accurate-level MPNC update compiled in 18.4 s instead of 23.4 s (run
0.258 s vs 0.270 s), its flight-step program in 4.2 s instead of 6.7 s, the
process peaked at 1.1 GiB instead of 1.9 GiB; one SDRE flight compiled in 3.6 s
instead of 5.9 s (run 131 vs 136 ms); one 12 x 12 DARE 1.2 s instead of 1.6 s.

:func:`jit` is ``jax.jit`` with these options attached to that one program:
nothing global changes (no ``XLA_FLAGS``, no ``jax.config``), and a user's own
``jax.jit`` around mpnc_jax functions compiles with JAX's defaults. JAX accepts
``compiler_options`` only on a top-level ``jit`` (a nested one raises), so only
the drivers that are never traced inside another program use it: the flight
programs (:mod:`mpnc_jax.flight`), the speed sweep and the sharded Monte-Carlo
batch. Library functions (solvers, trim, the MPNC update) keep plain
``jax.jit``. The options are DebugOptions fields that other backends ignore.
"""
from __future__ import annotations

import functools
from typing import Any

import jax

__all__ = ["COMPILER_OPTIONS", "jit"]

#: Per-program XLA options used by :func:`jit` (edit before first use to experiment).
COMPILER_OPTIONS: dict[str, Any] = {"xla_cpu_use_fusion_emitters": False}


def jit(fun=None, **kwargs):
    """``jax.jit(fun, compiler_options=COMPILER_OPTIONS, **kwargs)``; usable as a decorator.

    ``@jit`` or ``@jit(static_argnames=...)``. An explicit ``compiler_options``
    in ``kwargs`` is merged over the defaults.
    """
    if fun is None:
        return functools.partial(jit, **kwargs)
    opts = {**COMPILER_OPTIONS, **(kwargs.pop("compiler_options", None) or {})}
    return jax.jit(fun, compiler_options=opts, **kwargs)
