"""Strict settings for the whole suite: float64 and no silent rank promotion.

The CLI's persistent compilation cache is off for the whole session (``MPNC_CACHE_DIR=off``,
inherited by CLI subprocesses): an in-process ``cli.main`` would otherwise point JAX's
process-wide cache at a directory for every later test, and CLI processes would write
into the user's cache. Tests of the cache pass ``--cache-dir`` explicitly.

Instead, one JAX persistent compilation cache in a fresh temporary directory serves the
whole session (``JAX_COMPILATION_CACHE_DIR``, inherited by every subprocess: CLI runs,
notebooks, multi-process jobs; programs that compile in under 0.1 s are not kept): the
test modules and subprocesses compile many of the same programs (the helicopter trim, its
flight programs), each from scratch before (measured on five CLI/flight/notebook files:
253 s -> 214 s). Every session starts with an empty cache, so no result depends on an
earlier run; a ``JAX_COMPILATION_CACHE_DIR`` already set is used as it is.

XLA's backend (LLVM) optimization level is 0 for the whole session
(``--xla_backend_optimization_level=0`` appended to ``XLA_FLAGS``, inherited by every
subprocess), unless ``XLA_FLAGS`` already names that flag. The suite is bound by compile
time, not run time (thousands of small programs, each run a few times): on a 2-core AMD
EPYC VM three compile-heavy files (test_riccati_forward, test_quadrotor, test_mpnc_train;
one process) took 237 s at level 0 against 321 s at XLA's default. Level 0 changes no
operation and no algorithm, only how LLVM schedules and vectorizes the machine code, so
results differ at round-off, which every test's tolerance already allows (the suite passes
at both levels). Users' programs compile at XLA's default; to run the suite that way,
``XLA_FLAGS=--xla_backend_optimization_level=3 python -m pytest`` (README, "Heavier
checks").

XLA:CPU's small-loop hoisting is set for the whole session, as ``mpnc fly`` sets it for its
process (``mpnc_jax.xla_cpu.hoist_small_loops``: on jaxlib < 0.12 only), so the test process
and every subprocess (CLI runs, notebooks, multi-process jobs) compile alike, whichever test
runs first; otherwise an in-process ``cli.main`` that happened to run before the first JAX
computation of a worker would set it for that worker only. (``mpnc montecarlo`` runs without
it outside the suite: the difference is speed, and results at round-off.)
"""
import atexit
import contextlib
import os
import shutil
import tempfile

os.environ["MPNC_CACHE_DIR"] = "off"
if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    _JAX_CACHE = tempfile.mkdtemp(prefix="mpnc-tests-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _JAX_CACHE
    atexit.register(shutil.rmtree, _JAX_CACHE, True)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.1")
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import jax  # noqa: E402  (after the cache settings, which JAX reads at import)
import pytest  # noqa: E402

from mpnc_jax.xla_cpu import hoist_small_loops  # noqa: E402

hoist_small_loops()   # before any JAX computation of the session (see the docstring)


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Free every compiled program after each test module.

    Each XLA:CPU executable keeps its JIT code in memory maps; the whole suite compiles
    thousands of programs, and one process holding all of them ran past the kernel's
    ``vm.max_map_count`` (65530 here: the Riccati parity file alone reaches 13,500 maps),
    after which LLVM's next mmap fails and the compile segfaults (seen twice in
    ``test_riccati_parity`` late in a full run). Modules share nothing compiled anyway.
    """
    yield
    import gc

    from mpnc_jax import compile as mcompile

    mcompile.clear_cache()
    jax.clear_caches()
    gc.collect()

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture(scope="session")
def _xdist_lock_folder(tmp_path_factory):
    """The folder all workers of this run share: the parent of each worker's basetemp."""
    return tmp_path_factory.getbasetemp().parent


@pytest.fixture(autouse=True, scope="module")
def _module_alone():
    """Where a module's first ``exclusive`` test keeps its hold until the module ends."""
    with contextlib.ExitStack() as stack:
        yield stack


@pytest.fixture(autouse=True)
def _alone_if_exclusive(request, _module_alone):
    """Under pytest-xdist, run a test marked ``exclusive`` while no other test runs.

    The multi-process tests start JAX processes with heartbeat timeouts of a few seconds;
    beside another worker on a 2-core machine they were starved past them once
    (``tests/xdist_lock.py``). The first exclusive test of a module takes the lock alone
    and keeps it to the module's end (its later tests run alone too), so the wait for the
    other worker's running test is paid once per module, not once per exclusive test
    (five waits of 10-68 s in test_distributed.py, in a run on an AMD EPYC). In one
    process this does nothing.
    """
    if not os.environ.get("PYTEST_XDIST_WORKER") or getattr(_module_alone, "held", False):
        yield
        return
    from xdist_lock import hold

    folder = request.getfixturevalue("_xdist_lock_folder")
    if request.node.get_closest_marker("exclusive") is not None:
        _module_alone.enter_context(hold(folder, exclusive=True))
        _module_alone.held = True
        yield
        return
    with hold(folder, exclusive=False):
        yield


# Helicopter fixtures shared by test_trim.py and test_helicopter_truth.py: the default
# parameters and the hover trim at 100 ft, computed once per session.
@pytest.fixture(scope="session")
def params():
    from mpnc_jax.systems.helicopter import HelicopterParams

    return HelicopterParams()


@pytest.fixture(scope="session")
def hover(params):
    from mpnc_jax.systems.helicopter import trim

    return trim(params, 0.0, 100.0)
