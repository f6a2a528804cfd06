"""Strict settings for the whole suite: float64 and no silent rank promotion.

The CLI's persistent compilation cache is off for the whole session (``MPNC_CACHE_DIR=off``,
inherited by CLI subprocesses): an in-process ``cli.main`` would otherwise point JAX's
process-wide cache at a directory for every later test, and CLI processes would write
into the user's cache. Tests of the cache pass ``--cache-dir`` explicitly.
"""
import os

import jax
import pytest

os.environ["MPNC_CACHE_DIR"] = "off"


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
