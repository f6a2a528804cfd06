"""An on-disk store of compiled executables, so that a warm process neither traces nor lowers.

JAX's persistent compilation cache (``jax_compilation_cache_dir``) spares a second
process XLA's compile, but it is keyed by the *lowered* program: every process still
traces and lowers each program before it can look it up (MPNC's training update: ~1.1 s
of tracing and ~0.3 s of lowering on a 2-core CPU). This store keys an executable by
what determines the trace, known before tracing, and keeps it serialized
(``jax.experimental.serialize_executable``):

* the traced function: an :func:`mpnc_jax.compile.jit` program of a module-level
  function defined in a file, by module, qualified name and file (closures, lambdas,
  bound methods, transformed functions and plain ``jax.jit`` objects are never stored:
  what they capture, or their jit options, are not in the key);
* the arguments' pytree structure: every node's module-qualified type and its static
  data, spelled out (containers item by item, module-level functions by name and file,
  arrays by a hash of their bytes, anything else by its ``repr``; a repr holding a memory
  address, ``" at 0x"``, or elided items, ``"..."``, is not a stable key: such a call is
  not stored, nor one whose node types come from code without a file);
* every leaf's shape, dtype and weak type; every setting JAX keys its own traces on
  (``jax._src.config.trace_context``: x64, matmul precision, type promotion, PRNG
  implementation and seed offset, ...); the program's compiler options and jit arguments
  (JAX's record of them: donation, shardings) and ``XLA_FLAGS``;
* jax and jaxlib versions, the backend's platform and version, device kind and count, and
  the host CPU's model and feature flags (XLA:CPU compiles for the host's features).

The code that traced a program is checked too: an entry lists every Python module loaded
in the process that saved it (name, file, size, modification time), and it is used only if
none of those files changed and every one of those modules that is loaded now comes from
the same file (another checkout or script under the same module names is a miss). What the
key cannot see is state the traced code reads at run time beyond its arguments and its
files: a module global changed after import, a value read from an environment variable or
a data file at import, a class attribute set at run time. The store is for drivers whose
programs depend only on their arguments and code, as the CLI's flight programs do; keep it
off for code that traces such state. A stale, unreadable or damaged entry (each carries a
digest of its executable's bytes) is ignored (logged at INFO on the ``mpnc_jax`` logger)
and the program is traced and compiled as usual: within those limits a store costs at most
a recompilation, never a result of other code.

Only programs of one process on one CPU device are stored (multi-process and
multi-device executables carry device assignments; other backends were never tested with
this store and go through JAX's cache alone), and only programs without host callbacks
or side effects (those hold pointers into the process that compiled them). Before it
loads an executable, the store initializes jaxlib's LAPACK kernels, which a process
otherwise sets up only while lowering a program that calls them (a loaded executable
calling an uninitialized kernel crashes the process; measured on jaxlib 0.10.2 and
0.12.1). Off unless turned on: the ``mpnc`` CLI turns it on in its cache directory (``CACHE/executables``; ``--no-cache`` turns it off);
library users call :func:`mpnc_jax.compile.use_executable_store`. Entries are pickles,
loaded only from the user's own cache directory (the same trust as JAX's own cache):
never point it at a directory others can write. Nothing evicts entries (a few MB per
program; delete the directory to reclaim the space).
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import logging
import os
import pickle
import platform
import sys
import tempfile
import threading
import types
from typing import Mapping

import jax
import numpy as np

from mpnc_jax.digest import tree_digest

__all__ = ["ExecutableStore"]

_log = logging.getLogger("mpnc_jax")

#: Trace-time settings a program depends on besides its arguments, keyed by name next to
#: JAX's own trace context (``jax._src.config.trace_context``), which lacks some of them
#: (checked: the PRNG implementation and custom-PRNG flag on jax 0.10.2 and 0.12.1, the
#: softmax custom JVP on 0.12.1).
_CONFIG_NAMES = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion",
                 "jax_numpy_dtype_promotion", "jax_default_prng_impl", "jax_threefry_partitionable",
                 "jax_enable_custom_prng", "jax_random_seed_offset", "jax_softmax_custom_jvp")
_FORMAT = 2


def _has_file(module_name: str) -> bool:
    """Whether a module's code is a file the entry can list (builtins count as stable)."""
    if module_name == "builtins":
        return True
    f = getattr(sys.modules.get(module_name), "__file__", None)
    return isinstance(f, str) and os.path.exists(f)


def _plain_function(fn) -> bool:
    """A module-level Python function defined in a file: no closure, no bound ``self``."""
    return (isinstance(fn, types.FunctionType) and not fn.__closure__ and "<" not in fn.__qualname__
            and _has_file(fn.__module__))


def _function_text(fn) -> str | None:
    """``module:qualname@file`` of a plain module-level function (:func:`_plain_function`), else None."""
    return f"{fn.__module__}:{fn.__qualname__}@{fn.__code__.co_filename}" if _plain_function(fn) else None


def _function_name(jitted) -> str | None:
    """``module:qualname@file`` of the function an :func:`mpnc_jax.compile.jit` program wraps;
    None for anything else (a plain ``jax.jit``, whose options the store cannot read; a
    closure, lambda, bound method or transformed function, whose captured values are not in
    the key)."""
    from mpnc_jax.compile import _Jit

    return _function_text(jitted._fun) if isinstance(jitted, _Jit) else None


def _stable(obj) -> str | None:
    """A text of ``obj`` that is the same in every process, or None when there is none.

    Containers are spelled out item by item, module-level functions by module and
    qualified name, arrays by shape, dtype and a hash of their bytes; anything else by its
    ``repr``, unless that names a memory address or elides items.
    """
    if isinstance(obj, (tuple, list)):
        items = [_stable(x) for x in obj]
        return None if None in items else f"{type(obj).__name__}({', '.join(items)})"
    if isinstance(obj, dict):
        items = [(_stable(k), _stable(v)) for k, v in obj.items()]
        if any(k is None or v is None for k, v in items):
            return None
        return "dict(" + ", ".join(sorted(f"{k}: {v}" for k, v in items)) + ")"
    if isinstance(obj, functools.partial):
        return _stable(("partial", obj.func, obj.args, obj.keywords))
    if isinstance(obj, types.FunctionType):
        text = _function_text(obj)
        return None if text is None else f"function {text}"
    if isinstance(obj, types.BuiltinFunctionType):
        mod, qual = getattr(obj, "__module__", None), getattr(obj, "__qualname__", "<")
        return None if (not mod or "<" in qual or getattr(obj, "__self__", None) is not None) else f"builtin {mod}:{qual}"
    if isinstance(obj, np.ndarray):
        return f"ndarray:{tree_digest(obj).hex()}"
    text = repr(obj)
    return None if (" at 0x" in text or "..." in text) else f"{type(obj).__module__}.{type(obj).__qualname__}:{text}"


def _structure(treedef, out: list) -> bool:
    """Append every node's type and static data to ``out``; False when one has no stable text."""
    data = treedef.node_data()
    if data is None:
        out.append("*")
        return True
    typ, aux = data
    aux_text = _stable(aux)
    if aux_text is None or not _has_file(typ.__module__):
        return False
    out.append(f"{typ.__module__}.{typ.__qualname__}[{aux_text}](")
    for child in treedef.children():
        if not _structure(child, out):
            return False
    out.append(")")
    return True


def _leaf(leaf) -> str:
    if hasattr(leaf, "shape") and hasattr(leaf, "dtype"):
        return f"{tuple(leaf.shape)}{leaf.dtype}{bool(getattr(leaf, 'weak_type', False))}"
    return f"{type(leaf).__name__}"


@functools.lru_cache(maxsize=None)
def _host_cpu() -> str:
    """The host CPU's model and feature flags (XLA:CPU compiles for the host's features: an
    executable compiled on another CPU may use instructions this one lacks)."""
    try:
        with open("/proc/cpuinfo") as fh:
            lines = [ln for ln in fh if ln.startswith(("model name", "flags", "Features", "CPU part"))]
        info = "".join(sorted(set(lines)))
    except OSError:
        info = ""
    return hashlib.sha256(f"{platform.processor()} {platform.machine()} {info}".encode()).hexdigest()


def _environment() -> list[str]:
    import jaxlib

    dev = jax.devices()[0]
    cfg = [f"{n}={getattr(jax.config, n, None)!r}" for n in _CONFIG_NAMES]
    try:   # every setting JAX itself keys its traces on (thread-local values included)
        from jax._src import config as jax_config

        cfg += [r for r in map(repr, jax_config.trace_context()) if " at 0x" not in r]
    except Exception:  # noqa: BLE001 - a JAX without it: the fixed list above
        pass
    return cfg + [f"jax {jax.__version__} jaxlib {jaxlib.__version__}", f"python {sys.version}",
                  f"{dev.platform} {getattr(dev.client, 'platform_version', '')} {dev.device_kind}",
                  f"devices {jax.device_count()} processes {jax.process_count()}", f"cpu {_host_cpu()}",
                  f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')}"]


def _loaded_sources() -> dict[str, tuple[str, int, int]]:
    """``{module name: (file, size, mtime in ns)}`` of every loaded module with a file: the
    code that may have traced."""
    out = {}
    for name, mod in list(sys.modules.items()):
        f = getattr(mod, "__file__", None)
        if isinstance(f, str):
            try:
                st = os.stat(f)
            except OSError:
                continue
            out[name] = (f, st.st_size, st.st_mtime_ns)
    return out


def _unchanged(sources: Mapping[str, tuple[str, int, int]]) -> str | None:
    """None when every recorded file is as recorded and every recorded module that is
    loaded now comes from the same file, else the first difference."""
    for name, (f, size, mtime) in sources.items():
        mod = sys.modules.get(name)
        now = getattr(mod, "__file__", None) if mod is not None else f
        if now != f:
            return f"{name} is loaded from {now}, not {f}"
        try:
            st = os.stat(f)
        except OSError:
            return f
        if (st.st_size, st.st_mtime_ns) != (size, mtime):
            return f
    return None


_KERNELS_READY = []
#: Requested for the store's own compiles (see :meth:`ExecutableStore.compile`): ignored by
#: XLA:CPU, it only gives the program a key of its own in JAX's persistent cache.
_FRESH_COMPILE = {"xla_gpu_autotune_level": 0}
_HITS = threading.local()   # .count: JAX persistent-cache hits in this thread since reset
_LISTENING = []


def _no_persistent_cache_write():
    """A context in which this thread's compiles are not written to JAX's persistent cache."""
    try:
        from jax._src import config as jax_config

        return jax_config.persistent_cache_min_compile_time_secs(float("inf"))
    except (ImportError, AttributeError, TypeError):   # a JAX without it: JAX may keep a copy
        return contextlib.nullcontext()


def _listen_for_cache_hits() -> None:
    if _LISTENING:
        return

    def on_event(event, *args, **kwargs):
        if event == "/jax/compilation_cache/cache_hits":
            _HITS.count = getattr(_HITS, "count", 0) + 1

    jax.monitoring.register_event_listener(on_event)
    _LISTENING.append(on_event)


def _initialize_cpu_kernels() -> None:
    """Set up jaxlib's LAPACK kernels, as lowering a LAPACK call does (once per process)."""
    if _KERNELS_READY:
        return
    try:
        from jaxlib import lapack

        lapack._lapack.initialize()
    except (ImportError, AttributeError):   # a jaxlib that moved it: lowering an LU call does it
        jax.jit(jax.lax.linalg.lu).lower(np.eye(2))
    _KERNELS_READY.append(True)


class ExecutableStore:
    """Serialized executables under ``path``, keyed by what determines the trace (module docs)."""

    def __init__(self, path: str):
        self.path = os.fspath(path)

    def key(self, jitted, args: tuple) -> str | None:
        """The entry's file name for ``jitted(*args)``, or None when the call cannot be stored.

        ``jitted``: an :func:`mpnc_jax.compile.jit` program of a module-level function (its
        requested compiler options, jit arguments and JAX's own record of them are part of
        the key); anything else is never stored."""
        try:
            return self._key(jitted, args)
        except Exception as err:  # noqa: BLE001 - e.g. a static value whose repr raises: not stored
            _log.info("mpnc_jax: no executable-store key for %s (%s)", getattr(jitted, "__name__", jitted), err)
            return None

    def _key(self, jitted, args: tuple) -> str | None:
        name = _function_name(jitted)
        if name is None or jax.process_count() > 1 or jax.device_count() > 1 or jax.default_backend() != "cpu":
            return None
        leaves, treedef = jax.tree.flatten(args)
        if any(isinstance(leaf, jax.Array) and len(leaf.sharding.device_set) > 1 for leaf in leaves):
            return None
        parts = [name]
        if not _structure(treedef, parts):
            return None
        parts += [_leaf(leaf) for leaf in leaves]
        options = sorted((jitted._options or {}).items())
        jit_kwargs = sorted((jitted._kwargs or {}).items())
        info = getattr(jitted.jitted, "_jit_info", None)   # donation, shardings, accepted options...
        text = f"options={options!r} jit={jit_kwargs!r} info={info!r}"
        if " at 0x" in text:
            return None
        parts += [text] + _environment()
        return hashlib.sha256("\n".join(parts).encode()).hexdigest() + ".exe"

    def _read(self, key: str):
        """The entry ``(sources, program, blob, in_tree, out_tree)`` under ``key``, or None."""
        path = os.path.join(self.path, key)
        try:
            with open(path, "rb") as fh:
                fmt, sources, program, digest, blob, in_tree, out_tree = pickle.load(fh)
            if fmt != _FORMAT:
                raise ValueError(f"format {fmt!r}, expected {_FORMAT}")
            if hashlib.sha256(blob).hexdigest() != digest:
                raise ValueError("the executable's bytes do not match their digest (a damaged entry)")
            return sources, program, blob, in_tree, out_tree
        except FileNotFoundError:
            return None
        except Exception as err:  # noqa: BLE001 - any unreadable entry is only a miss
            _log.info("mpnc_jax: ignoring unreadable stored executable %s (%s)", path, err)
            return None

    def _deserialize(self, key: str, entry, args: tuple):
        from jax.experimental import serialize_executable

        try:
            _sources, _program, blob, in_tree, out_tree = entry
            if in_tree != jax.tree.structure((tuple(args), {})):
                _log.info("mpnc_jax: stored executable %s was compiled for other arguments", key)
                return None
            _initialize_cpu_kernels()
            return serialize_executable.deserialize_and_load(blob, in_tree, out_tree)
        except Exception as err:  # noqa: BLE001
            _log.info("mpnc_jax: could not load stored executable %s (%s)", key, err)
            return None

    def load(self, key: str, args: tuple, before_loading=None):
        """The stored executable for ``key`` (a :class:`jax.stages.Compiled`), or None when
        there is none, or the code that traced it changed (then :meth:`compile`).
        ``before_loading``: called (no arguments) once a usable entry is found, before
        XLA loads it."""
        entry = self._read(key)
        if entry is None:
            return None
        changed = _unchanged(entry[0])
        if changed is not None:
            _log.info("mpnc_jax: stored executable %s may be stale (%s changed); tracing it again", key, changed)
            return None
        if before_loading is not None:
            before_loading()
        return self._deserialize(key, entry, args)

    def compile(self, key: str, lowered):
        """Compile ``lowered`` (``jitted.lower(*args)``) and store the executable under ``key``.

        A stale entry (a loaded file changed, or the process' ``__main__`` differs) is
        replaced by a fresh compile even when its lowered program is the same. Loading the
        stale executable instead, after this process traced the program, broke the next
        program's trace on jax 0.12.1 (``mpnc compare`` followed by ``python -m mpnc_jax.cli
        compare`` on one cache: "scan body function carry input and carry output must have
        equal types ... the layouts do not match"; jax 0.10.2 was not affected;
        ``tests/test_executables.py``). A new program is
        compiled by XLA itself, not loaded from JAX's persistent cache: XLA:CPU cannot
        serialize again an executable it deserialized (running one fails with "Function
        ... not found"; jaxlib 0.10.2). So the compile requests an option that XLA:CPU
        ignores and that keys it apart in JAX's cache (a GPU autotune level; not requested
        when the running XLA rejects it), and JAX does not write it there (this thread's
        ``jax_persistent_cache_min_compile_time_secs`` is infinite while it compiles): the
        store holds it instead. An executable that came from JAX's cache nonetheless is
        used but not stored.
        """
        from mpnc_jax.compile import accepted_options

        _listen_for_cache_hits()
        _HITS.count = 0
        with _no_persistent_cache_write():
            compiled = lowered.compile(compiler_options=accepted_options(_FRESH_COMPILE))
        if _HITS.count:
            _log.info("mpnc_jax: not storing executable %s (it came from JAX's persistent cache)", key)
        else:
            self.save(key, compiled)
        return compiled

    def save(self, key: str, compiled) -> None:
        """Store ``compiled`` under ``key``; a program that cannot be serialized, or a
        directory that cannot be written, is skipped (logged at INFO)."""
        from jax.experimental import serialize_executable

        try:
            unloaded = getattr(compiled._executable, "_unloaded_executable", None)
            held = [f for f in ("host_callbacks", "keepalive", "ordered_effects", "unordered_effects")
                    if getattr(unloaded, f, None)]
            if unloaded is None or held:
                raise ValueError(f"it holds {', '.join(held)}" if held else "no serializable executable")
            serialized = serialize_executable.serialize(compiled)
        except Exception as err:  # noqa: BLE001 - storing is an optimization only
            _log.info("mpnc_jax: not storing executable %s (%s)", key, err)
            return
        self._write(key, serialized)

    def _write(self, key: str, serialized) -> None:
        path = os.path.join(self.path, key)
        tmp = None
        try:
            blob, in_tree, out_tree = serialized
            # the third field once held a digest of the lowered program (read by nothing now,
            # kept as None so that the format, and entries written before, stay as they are)
            entry = pickle.dumps((_FORMAT, _loaded_sources(), None, hashlib.sha256(blob).hexdigest(),
                                  blob, in_tree, out_tree))
            os.makedirs(self.path, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f"{key}.", suffix=".tmp", dir=self.path)
            with os.fdopen(fd, "wb") as fh:
                fh.write(entry)
            os.replace(tmp, path)
        except Exception as err:  # noqa: BLE001
            _log.info("mpnc_jax: not storing executable %s (%s)", path, err)
            if tmp is not None:
                try:
                    os.remove(tmp)
                except OSError:
                    pass
