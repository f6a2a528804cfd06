"""The on-disk executable store (mpnc_jax.executables): a later process loads a program
without tracing it, never a program of other code, and a program that cannot be stored
safely is compiled as usual.

The cross-process cases run fresh interpreters (a store is only useful across processes,
and JAX fixes its persistent cache at the first compile); each checks the values against
the same formula evaluated by numpy in the test, and whether the program was traced (the
traced function writes a line to stdout while tracing).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnc_jax import compile as C
from mpnc_jax import pytree
from mpnc_jax.executables import ExecutableStore

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

PROGRAM = '''
import jax, jax.numpy as jnp, numpy as np
from mpnc_jax import pytree

TABLE = np.arange(300.0) * TABLE_SCALE    # a closed-over constant (JAX 0.12 hoists it out of the text)

class Cfg(pytree.PyTreeNode):
    scale: jax.Array
    n: int = pytree.field(pytree_node=False)

def program(cfg, A, b):
    print("TRACED", flush=True)
    x = jnp.linalg.solve(A, b)          # an unbatched LU: a LAPACK call on CPU
    for _ in range(cfg.n):
        x = jnp.tanh(x) * cfg.scale + FORMULA
    return x + jnp.asarray(TABLE)[:3]
'''

DRIVER = '''
import json, sys, os
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
if os.environ.get("JAX_CACHE"):
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
from mpnc_jax import compile as C
import prog
if os.environ.get("STORE"):
    C.use_executable_store(os.environ["STORE"])
A = np.array([[4.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 2.0]])
b = np.array([1.0, -2.0, 0.5])
cfg = prog.Cfg(scale=np.float64(0.7), n=3)
exe, _ = C.aot(C.jit(prog.program), cfg, A, b)
print("RESULT " + json.dumps(np.asarray(exe(cfg, A, b)).tolist()))
'''


def _expected(offset: float, table_scale: float = 1.0) -> np.ndarray:
    A = np.array([[4.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 2.0]])
    x = np.linalg.solve(A, np.array([1.0, -2.0, 0.5]))
    for _ in range(3):
        x = np.tanh(x) * 0.7 + offset
    return x + np.arange(3.0) * table_scale


def _write_program(d, formula: str, table_scale: str = "1.0") -> None:
    d.mkdir(parents=True, exist_ok=True)
    (d / "prog.py").write_text(textwrap.dedent(PROGRAM).replace("FORMULA", formula).replace("TABLE_SCALE", table_scale))


def _run(d, prog_dir=None, **env) -> tuple[bool, np.ndarray]:
    """Run the driver in ``d`` with ``prog.py`` from ``prog_dir`` (default ``d``)."""
    if not (d / "driver.py").exists():   # written once: it is loaded code too (a change is a miss)
        (d / "driver.py").write_text(DRIVER)
    e = {**os.environ, "PYTHONPATH": f"{prog_dir or d}{os.pathsep}{ROOT}", **{k: str(v) for k, v in env.items()}}
    p = subprocess.run([sys.executable, str(d / "driver.py")], capture_output=True, text=True, timeout=300, env=e)
    assert p.returncode == 0, p.stderr[-3000:]
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("RESULT "))
    return "TRACED" in p.stdout, np.asarray(json.loads(line[7:]))


def test_a_later_process_loads_the_program_untraced_and_never_one_of_changed_code(tmp_path):
    store = tmp_path / "store"
    _write_program(tmp_path, "0.25")
    traced, x = _run(tmp_path, STORE=store)
    assert traced and np.allclose(x, _expected(0.25), rtol=1e-13, atol=1e-15)
    assert len(list(store.glob("*.exe"))) == 1
    # loaded: not traced, the same values (the LAPACK kernel it calls was set up first:
    # without that, running the loaded program crashed the process)
    traced, y = _run(tmp_path, STORE=store)
    assert not traced and np.array_equal(x, y)
    # the traced code changed: traced anew, the new formula's values
    _write_program(tmp_path, "0.5")
    traced, z = _run(tmp_path, STORE=store)
    assert traced and np.allclose(z, _expected(0.5), rtol=1e-13, atol=1e-15)
    traced, z2 = _run(tmp_path, STORE=store)
    assert not traced and np.array_equal(z, z2)
    # only touched (same program): traced once to compare, then loaded again
    os.utime(tmp_path / "prog.py", ns=(1, 1))
    traced, z3 = _run(tmp_path, STORE=store)
    assert traced and np.array_equal(z, z3)
    traced, z4 = _run(tmp_path, STORE=store)
    assert not traced and np.array_equal(z, z4)
    # only a closed-over constant changed (on JAX 0.12 it is not in the lowered text): the
    # new values, not the stored program's
    _write_program(tmp_path, "0.5", table_scale="3.0")
    traced, w = _run(tmp_path, STORE=store)
    assert traced and np.allclose(w, _expected(0.5, 3.0), rtol=1e-13, atol=1e-15)


FN_PROGRAM = '''
import jax, jax.numpy as jnp
from typing import Callable
from mpnc_jax import pytree

def act(x):
    return jnp.tanh(x) + 0.25

class Cfg(pytree.PyTreeNode):
    f: Callable = pytree.field(pytree_node=False)   # a function in static data (as FlightSpec holds)

def program(cfg, x):
    print("TRACED", flush=True)
    return cfg.f(x) * 2.0
'''

FN_DRIVER = '''
import json, os
import jax, jax.stages, numpy as np
jax.config.update("jax_enable_x64", True)
_compile = jax.stages.Lowered.compile
def compile_(self, *a, **k):       # an XLA compile of the program (not of an option probe)
    if "@jit_program" in self.as_text():
        print("COMPILED", flush=True)
    return _compile(self, *a, **k)
jax.stages.Lowered.compile = compile_
from mpnc_jax import compile as C
import fnprog
C.use_executable_store(os.environ["STORE"])
x = np.array([0.5, -1.0])
exe, _ = C.aot(C.jit(fnprog.program), fnprog.Cfg(f=fnprog.act), x)
print("RESULT " + json.dumps(np.asarray(exe(fnprog.Cfg(f=fnprog.act), x)).tolist()))
'''


def test_a_stale_entry_of_the_same_program_is_compiled_afresh_and_replaced(tmp_path):
    """A program whose arguments hold a function (the flight programs hold the plant's feature
    map): when only an unrelated loaded file changed, the program is traced and compiled
    again, with the same result, and the new entry is loaded by the next process. (Reusing
    the stale executable after the trace broke the next program's trace on jax 0.12.1: the
    test below.)"""
    (tmp_path / "fnprog.py").write_text(textwrap.dedent(FN_PROGRAM))
    (tmp_path / "driver.py").write_text(textwrap.dedent(FN_DRIVER))
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{ROOT}", "STORE": str(tmp_path / "store")}

    def run():
        p = subprocess.run([sys.executable, str(tmp_path / "driver.py")], capture_output=True, text=True,
                           timeout=300, env=env)
        assert p.returncode == 0, p.stderr[-3000:]
        out = p.stdout.splitlines()
        x = np.asarray(json.loads(next(ln for ln in out if ln.startswith("RESULT "))[7:]))
        return "TRACED" in out, "COMPILED" in out, x

    expected = (np.tanh(np.array([0.5, -1.0])) + 0.25) * 2.0
    traced, compiled, x = run()
    assert traced and compiled and np.allclose(x, expected, rtol=1e-14)
    assert run()[:2] == (False, False)                 # loaded, untraced
    os.utime(tmp_path / "driver.py", ns=(1, 1))        # __main__ "changed": the entry is stale
    traced, compiled, y = run()
    assert traced and compiled and np.array_equal(x, y)
    assert run()[:2] == (False, False)                 # replaced: loaded again


def test_a_module_of_the_same_name_from_another_file_is_not_served_the_stored_program(tmp_path):
    # two checkouts (or scripts) with a module "prog" of different code, one store
    store = tmp_path / "store"
    _write_program(tmp_path / "a", "0.25")
    _write_program(tmp_path / "b", "0.75")
    traced, x = _run(tmp_path, prog_dir=tmp_path / "a", STORE=store)
    assert traced and np.allclose(x, _expected(0.25), rtol=1e-13, atol=1e-15)
    traced, y = _run(tmp_path, prog_dir=tmp_path / "b", STORE=store)
    assert traced and np.allclose(y, _expected(0.75), rtol=1e-13, atol=1e-15)


def test_a_program_already_in_jax_persistent_cache_is_compiled_afresh_for_the_store(tmp_path):
    # XLA:CPU cannot serialize again an executable it loaded from JAX's cache (running the
    # copy failed with "Function ... not found"): the store's entry must still run
    jax_cache, store = tmp_path / "jax", tmp_path / "store"
    _write_program(tmp_path, "0.25")
    _run(tmp_path, JAX_CACHE=jax_cache)                      # JAX's cache holds the program
    assert any(jax_cache.iterdir())
    _run(tmp_path, JAX_CACHE=jax_cache, STORE=store)
    traced, x = _run(tmp_path, JAX_CACHE=jax_cache, STORE=store)
    assert not traced and np.allclose(x, _expected(0.25), rtol=1e-13, atol=1e-15)


class _Static(pytree.PyTreeNode):
    v: jax.Array
    tag: object = pytree.field(pytree_node=False)


def _module_level(cfg, x):
    return x * cfg.v


class _Stepper:
    def __init__(self, k):
        self.k = k

    def step(self, x):
        return x * self.k


def test_calls_without_a_stable_key_are_not_stored(tmp_path):
    s = ExecutableStore(tmp_path)
    x = jnp.ones(3)
    ok = lambda tag: (_Static(jnp.ones(()), tag=tag), x)  # noqa: E731
    assert s.key(C.jit(_module_level), ok(("a", 1))) is not None
    assert s.key(jax.jit(_module_level), ok(("a", 1))) is None             # a plain jax.jit: options unknown
    assert s.key(C.jit(lambda x: x), (x,)) is None                         # a lambda
    k = 2.0
    assert s.key(C.jit(lambda x: x * k), (x,)) is None                     # a closure
    assert s.key(C.jit(_Stepper(2.0).step), (x,)) is None                  # a bound method: self not in the key
    assert s.key(C.jit(jax.grad(_plain_sum)), (x,)) is None                # a transformed function
    assert s.key(C.jit(_module_level), ok(object())) is None               # an address in a repr
    assert s.key(C.jit(_module_level), ok(_module_level)) is not None      # a named function
    assert s.key(C.jit(_module_level), ok(jax.grad(_plain_sum))) is None   # a function with a closure
    big = np.arange(5000.0)   # numpy elides it in its repr: keyed by a hash of its bytes
    k1 = s.key(C.jit(_module_level), ok(big))
    k2 = s.key(C.jit(_module_level), ok(big + (big == 2500)))
    assert k1 is not None and k2 is not None and k1 != k2
    # static values, shapes, dtypes, jit arguments and JAX settings are all in the key
    keys = {s.key(C.jit(_module_level), args) for args in [
        ok(("a", 1)), ok(("a", 2)), (_Static(jnp.ones(()), tag=("a", 1)), jnp.ones(4)),
        (_Static(jnp.ones(()), tag=("a", 1)), jnp.ones(3, jnp.int32))]}
    keys.add(s.key(C.jit(_module_level, donate_argnums=1), ok(("a", 1))))
    with jax.default_matmul_precision("highest"):
        keys.add(s.key(C.jit(_module_level), ok(("a", 1))))
    assert len(keys) == 6 and None not in keys

    class Bad:
        def __repr__(self):
            raise RuntimeError("no repr today")
    assert s.key(C.jit(_module_level), ok(Bad())) is None                  # not stored, no error


def _plain_sum(x):
    return jnp.sum(x)


def _with_callback(x):
    jax.debug.print("x = {}", x)
    return x + 1


def _plain(x):
    return jnp.sin(x) * 2


def test_a_store_returned_by_use_executable_store_restores_it(tmp_path):
    first = C.use_executable_store(str(tmp_path / "a"))
    try:
        assert C.executable_store_path() == str(tmp_path / "a")
        assert C.compiling_phrase() == "compiling (or loading from the cache)"
        prev = C.use_executable_store(str(tmp_path / "b"))
        assert C.executable_store_path() == str(tmp_path / "b")
        C.use_executable_store(prev)
        assert C.executable_store_path() == str(tmp_path / "a")
        C.use_executable_store(None)
        assert C.executable_store_path() is None
        assert C.compiling_phrase() == "compiling"
    finally:
        C.use_executable_store(first)


def test_programs_with_host_callbacks_are_not_stored_and_bad_entries_are_ignored(tmp_path):
    prev = C.use_executable_store(str(tmp_path))
    try:
        C.clear_cache()
        x = jnp.arange(3.0)
        exe, _ = C.aot(C.jit(_with_callback), x)
        assert np.array_equal(exe(x), x + 1)
        assert not list(tmp_path.glob("*.exe"))            # it holds a host callback
        f = C.jit(_plain)
        exe, _ = C.aot(f, x)
        (entry,) = tmp_path.glob("*.exe")
        good = entry.read_bytes()
        entry.write_bytes(b"not a pickle")                   # a damaged entry: only a miss
        C.clear_cache()
        exe, _ = C.aot(f, x)
        assert np.allclose(exe(x), np.sin(np.arange(3.0)) * 2)
        assert entry.stat().st_size > 1000                   # written again
        # a flipped byte inside the executable: caught by the entry's digest, compiled anew
        damaged = bytearray(good)
        damaged[len(damaged) // 2] ^= 0xFF
        entry.write_bytes(bytes(damaged))
        C.clear_cache()
        exe, _ = C.aot(f, x)
        assert np.allclose(exe(x), np.sin(np.arange(3.0)) * 2)
    finally:
        C.use_executable_store(prev)
        C.clear_cache()


def test_two_entry_points_of_the_cli_share_one_cache(tmp_path):
    """``python -m mpnc_jax.cli`` and a script calling ``mpnc_jax.cli.main`` (as the ``mpnc``
    console script does) have different ``__main__`` files, so each finds the other's entries
    stale. On jax 0.12.1 the second one crashed while tracing MPNC's update ("scan body
    function carry input and carry output must have equal types ... the layouts do not
    match") when the store reused the stale executable of the same program; both must fly."""
    cache = tmp_path / "cache"
    (tmp_path / "entry.py").write_text("import sys\nfrom mpnc_jax.cli import main\nsys.exit(main())\n")
    args = ["compare", "--system", "cartpole", "--controllers", "mpnc", "--quiet", "--cache-dir", str(cache), "--out"]
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
    costs = []
    for i, head in enumerate([["-m", "mpnc_jax.cli"], [str(tmp_path / "entry.py")], ["-m", "mpnc_jax.cli"]]):
        p = subprocess.run([sys.executable, *head, *args, str(tmp_path / f"out{i}")], capture_output=True, text=True,
                           timeout=600, env=env)
        assert p.returncode == 0, p.stderr[-2000:]
        rows = json.loads((tmp_path / f"out{i}" / "compare.json").read_text())
        costs.append([(r["controller"], r["cost"]) for r in rows])
    assert costs[0] == costs[1] == costs[2] and costs[0][0][0] == "mpnc"   # the same program each time


def test_the_cli_main_job_loads_its_flight_programs_from_the_store(tmp_path):
    cache = tmp_path / "cache"
    cmd = [sys.executable, "-m", "mpnc_jax.cli", "fly", "--controller", "sdre", "--quiet",
           "--cache-dir", str(cache), "--out"]
    first = subprocess.run(cmd + [str(tmp_path / "a")], capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-2000:]
    stored = {p.name: p.stat().st_mtime_ns for p in (cache / "executables").glob("*.exe")}
    assert stored
    second = subprocess.run(cmd + [str(tmp_path / "b")], capture_output=True, text=True, timeout=600)
    assert second.returncode == 0, second.stderr[-2000:]
    ra, rb = (json.loads((tmp_path / d / "result.json").read_text()) for d in "ab")
    assert ra["cost"] == rb["cost"] and ra["rms_position_error"] == rb["rms_position_error"]
    # loaded, not compiled again: no entry was rewritten
    assert {p.name: p.stat().st_mtime_ns for p in (cache / "executables").glob("*.exe")} == stored
