"""Per-program XLA options for mpnc_jax's top-level drivers, ahead-of-time compiles.

mpnc_jax's programs are long chains of small kernels (the rotor's blade grid,
12 x 12 Riccati doublings, RK4 stages). On XLA:CPU of jaxlib 0.10 the MLIR-based
"fusion emitters" cost far more compile time and compiler memory than the
classic emitters and buy no run time (the measurements: ``benchmarks/RESULTS.md``,
"Compile time"). Newer XLA builds (jaxlib 0.12) removed that option and reject it.

So options are *requested*, not imposed: :func:`accepted_options` probes the
running XLA once per (backend, option, value) by compiling a one-operation
program with that option alone, and :func:`jit` attaches only the accepted ones.
A rejected option is dropped (logged at INFO on the ``mpnc_jax`` logger); it
never stops a flight. Nothing global changes (no ``XLA_FLAGS``, no
``jax.config``): a user's own ``jax.jit`` around mpnc_jax functions compiles
with JAX's defaults. JAX accepts ``compiler_options`` only on a top-level jit
(a nested one raises), so only the drivers that are never traced inside another
program use :func:`jit`: the flight programs (:mod:`mpnc_jax.flight`), the speed
sweep and the sharded Monte-Carlo batch, and the private set-up programs called
eagerly (trim, linearization at trim, design gain, start state, flight metrics:
:data:`SETUP_COMPILER_OPTIONS`). Library functions keep plain ``jax.jit``.

:func:`aot` compiles a jitted function ahead of time for given arguments
(``lower(...).compile()``), times the compile on its own and keeps the
executable per (function, argument structure, shapes), so that a driver runs
each compiled program exactly once per call and never compiles it twice in a
process. With :func:`use_executable_store` (the CLI turns it on), :func:`aot` also keeps
executables on disk keyed by what determines the trace (:mod:`mpnc_jax.executables`), so
that a later process loads them without tracing or lowering. That setting is the one
process-wide value here, like JAX's own ``jax_compilation_cache_dir``: it changes how
fast a program becomes available, not what it computes, within the limits
:mod:`mpnc_jax.executables` states (state a traced function reads beyond its arguments and
source files is not in the key).
"""
from __future__ import annotations

import functools
import logging
import threading
import time
from types import MappingProxyType
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["DEFAULT_COMPILER_OPTIONS", "SETUP_COMPILER_OPTIONS", "accepted_options", "aot", "clear_cache",
           "compiling_phrase", "executable_store_path", "is_compiled", "jit", "use_executable_store"]

_log = logging.getLogger("mpnc_jax")

#: Options :func:`jit` requests by default (read-only; pass ``compiler_options=`` to change).
DEFAULT_COMPILER_OPTIONS: Mapping[str, Any] = MappingProxyType({"xla_cpu_use_fusion_emitters": False})
#: Options for set-up programs that run a handful of times per process (the helicopter's
#: Newton trim and hover linearization, the design LQ gain): the defaults plus XLA's
#: backend optimization level 0. Their run time is milliseconds and their compile seconds:
#: the helicopter's set-up (trim, linearization, design gain) took 9.9 core-seconds under
#: plain ``jax.jit``, 6.5 with the defaults and 4.0 with these (jax 0.10.2; 13.4 -> 7.2 on
#: jax 0.12.1; ``benchmarks/RESULTS.md``, session 8). Results differ from the default
#: level's at round-off only. Not for hot programs: MPNC's update ran ~1.6x slower at
#: level 0.
SETUP_COMPILER_OPTIONS: Mapping[str, Any] = MappingProxyType(
    {**DEFAULT_COMPILER_OPTIONS, "xla_backend_optimization_level": 0})


@functools.lru_cache(maxsize=None)
def _accepts(backend: str, name: str, value: Any) -> bool:
    probe = jax.jit(lambda x: x + 1).lower(np.float32(0))
    try:
        probe.compile(compiler_options={name: value})
    except Exception as err:  # XLA raises JaxRuntimeError / XlaRuntimeError / ValueError by version
        _log.info("mpnc_jax: XLA on %s rejects compiler option %s=%r (%s); compiling without it",
                  backend, name, value, str(err).splitlines()[0][:200])
        return False
    return True


def accepted_options(options: Mapping[str, Any] | None = None, backend: str | None = None) -> dict[str, Any]:
    """The subset of ``options`` (default :data:`DEFAULT_COMPILER_OPTIONS`) the running XLA accepts.

    Detected, not guessed from versions: each option is tried alone on a tiny
    program for ``backend`` (default: JAX's default backend); results are cached
    per process. Calling this initializes JAX's backends.
    """
    options = DEFAULT_COMPILER_OPTIONS if options is None else options
    backend = jax.default_backend() if backend is None else backend
    return {k: v for k, v in options.items() if _accepts(backend, k, v)}


class _Jit:
    """``jax.jit`` built on first use with the accepted compiler options (see module docs).

    Building lazily keeps module import free of backend initialization (so
    ``jax_num_cpu_devices`` can still be set after importing mpnc_jax).
    """

    def __init__(self, fun: Callable, options: Mapping[str, Any], kwargs: dict):
        self._fun, self._options, self._kwargs = fun, dict(options), kwargs
        self._jitted = None
        self._lock = threading.Lock()
        functools.update_wrapper(self, fun)

    @property
    def jitted(self):
        if self._jitted is None:
            with self._lock:
                if self._jitted is None:
                    self._jitted = jax.jit(self._fun, compiler_options=accepted_options(self._options),
                                           **self._kwargs)
        return self._jitted

    def __call__(self, *args, **kwargs):
        return self.jitted(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self.jitted.lower(*args, **kwargs)

    def trace(self, *args, **kwargs):
        return self.jitted.trace(*args, **kwargs)

    def eval_shape(self, *args, **kwargs):
        return self.jitted.eval_shape(*args, **kwargs)


def jit(fun=None, *, compiler_options: Mapping[str, Any] | None = None, **kwargs):
    """``jax.jit(fun, **kwargs)`` with the accepted subset of ``compiler_options``.

    ``compiler_options`` defaults to :data:`DEFAULT_COMPILER_OPTIONS`; options the
    running XLA rejects are dropped (:func:`accepted_options`). Usable as
    ``@jit`` or ``@jit(static_argnames=...)``. Only for top-level programs.
    """
    if fun is None:
        return functools.partial(jit, compiler_options=compiler_options, **kwargs)
    opts = DEFAULT_COMPILER_OPTIONS if compiler_options is None else compiler_options
    return _Jit(fun, opts, kwargs)


def _aval_key(leaf) -> tuple:
    # an abstract argument (jax.ShapeDtypeStruct, e.g. from jax.eval_shape) keys as the arrays
    # it stands for: the executable compiled for it is the one they run
    if isinstance(leaf, (jax.Array, np.ndarray, np.generic, jax.ShapeDtypeStruct)):
        return (tuple(leaf.shape), str(leaf.dtype), bool(getattr(leaf, "weak_type", False)))
    return (type(leaf).__name__, str(jnp.result_type(leaf)))   # Python scalars: weakly typed


_AOT_CACHE: dict = {}
_STORE = None   # an executables.ExecutableStore, or None (off)
_AOT_PENDING: dict = {}   # key -> Event set when the call compiling that key is done
_AOT_LOCK = threading.Lock()


def _aot_key(jitted, args) -> tuple:
    leaves, treedef = jax.tree.flatten(args)
    # the trace-time settings a program depends on besides its arguments (jax.jit's own cache
    # keys on these too)
    context = (bool(jax.config.jax_enable_x64), str(jax.config.jax_default_matmul_precision),
               str(jax.config.jax_numpy_rank_promotion), jax.default_backend())
    return (id(jitted), treedef, tuple(_aval_key(leaf) for leaf in leaves), context)


def use_executable_store(path):
    """Keep :func:`aot`'s executables of :func:`jit` programs on disk under ``path`` (None:
    off, the default), so that later processes load them instead of tracing, lowering and
    compiling again (:mod:`mpnc_jax.executables` says what the key holds, when an entry is
    ignored, and what it cannot see: state a traced function reads beyond its arguments
    and its source files, such as module globals changed at run time).
    ``path`` may also be an :class:`~mpnc_jax.executables.ExecutableStore`, e.g. what an
    earlier call returned, to restore it. Returns the previous store (an
    :class:`~mpnc_jax.executables.ExecutableStore` or None)."""
    global _STORE
    from mpnc_jax.executables import ExecutableStore

    store = path if (path is None or isinstance(path, ExecutableStore)) else ExecutableStore(path)
    previous, _STORE = _STORE, store
    return previous


def executable_store_path() -> str | None:
    """The folder :func:`use_executable_store` set, or None when executables are not stored."""
    store = _STORE
    return None if store is None else store.path


def compiling_phrase() -> str:
    """How a status line names what :func:`aot` is about to do: ``"compiling"``, or with the
    executable store on ``"compiling (or loading from the cache)"`` (a warm run loads)."""
    return "compiling" if executable_store_path() is None else "compiling (or loading from the cache)"


def clear_cache() -> None:
    """Drop every executable :func:`aot` keeps (long-running processes; each compiled CPU
    program holds memory maps until it is freed)."""
    with _AOT_LOCK:
        _AOT_CACHE.clear()


def is_compiled(jitted, *args) -> bool:
    """Whether :func:`aot` already holds an executable of ``jitted`` for such ``args``."""
    with _AOT_LOCK:
        return _aot_key(jitted, args) in _AOT_CACHE


def aot(jitted, *args, on_lowered: Callable[[], None] | None = None) -> tuple[Any, float]:
    """Compile ``jitted`` for ``args`` ahead of time; return ``(executable, compile_seconds)``.

    The executable is kept per (function, argument tree structure, shapes and
    dtypes): a second call with arguments of the same structure returns it with
    ``compile_seconds = 0.0``. Call the executable with arguments of exactly that
    structure (``executable(*args)``). Thread-safe; compiles of different programs
    may run concurrently (XLA compiles without the GIL). ``on_lowered``: called
    (no arguments) once the program is traced and lowered, i.e. when this call
    stops needing the GIL (at once on a cache hit, before loading a stored
    executable): a driver can then start
    tracing the next program while XLA compiles this one. A call for a key that
    another thread is compiling waits for that compile instead of repeating it (its
    ``compile_seconds`` is the wait; it compiles itself if that compile failed), so a
    program can be compiled ahead in a worker thread, e.g. on placeholder values of
    the right shapes while the real ones are still being computed.
    """
    key = _aot_key(jitted, args)
    t0 = time.perf_counter()
    waited = False
    while True:
        with _AOT_LOCK:
            hit = _AOT_CACHE.get(key)
            pending = None if hit is not None else _AOT_PENDING.get(key)
            if hit is None and pending is None:
                _AOT_PENDING[key] = threading.Event()   # this call compiles it
        if hit is not None:
            if on_lowered is not None and not waited:
                on_lowered()
            return hit[1], (time.perf_counter() - t0) if waited else 0.0
        if pending is None:
            break
        if on_lowered is not None and not waited:
            on_lowered()   # waiting needs no GIL
        waited = True
        pending.wait()
    try:
        store = _STORE
        skey = None if store is None else store.key(jitted, args)
        told = [on_lowered is None or waited]

        def lowered_cb():   # tells the caller once
            if not told[0]:
                told[0] = True
                on_lowered()

        compiled = None if skey is None else store.load(skey, args, before_loading=lowered_cb)
        if compiled is None:
            lowered = jitted.lower(*args)
            lowered_cb()
            compiled = lowered.compile() if skey is None else store.compile(skey, lowered)
        seconds = time.perf_counter() - t0
        with _AOT_LOCK:
            # keep ``jitted`` alive with its executable so that id() cannot be reused
            _AOT_CACHE.setdefault(key, (jitted, compiled))
    finally:
        with _AOT_LOCK:
            _AOT_PENDING.pop(key).set()
    return compiled, seconds
