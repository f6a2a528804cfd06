"""XLA:CPU small-loop hoisting (``mpnc_jax.xla_cpu``): set only where it acts, and it acts."""
import os
import subprocess
import sys

import pytest

from hoisting import FLAG, env_without_hoisting, users_backend_options

from mpnc_jax import xla_cpu


@pytest.fixture
def old_jaxlib(monkeypatch):
    monkeypatch.setattr(xla_cpu, "_jaxlib_version", lambda: (0, 10, 2))


def test_appends_the_flag_to_existing_flags_on_an_old_jaxlib(old_jaxlib):
    env = {"XLA_FLAGS": "--xla_backend_optimization_level=0"}
    assert xla_cpu.hoist_small_loops(environ=env) == FLAG
    assert env["XLA_FLAGS"] == "--xla_backend_optimization_level=0 " + FLAG
    empty = {}
    assert xla_cpu.hoist_small_loops(4096, environ=empty) == xla_cpu.hoist_flag(4096)
    assert empty["XLA_FLAGS"] == f"--xla_backend_extra_options={xla_cpu.HOIST_OPTION}=4096"


def test_a_users_backend_options_are_left_alone(old_jaxlib):
    mine = f"--xla_backend_extra_options={xla_cpu.HOIST_OPTION}=1024"
    env = {"XLA_FLAGS": mine}
    assert xla_cpu.hoist_small_loops(environ=env) is None
    assert env["XLA_FLAGS"] == mine


def test_nothing_is_set_on_a_jaxlib_that_hoists_by_default(monkeypatch):
    monkeypatch.setattr(xla_cpu, "_jaxlib_version", lambda: (0, 12, 1))
    env = {}
    assert xla_cpu.hoist_small_loops(environ=env) is None and env == {}


def test_too_late_once_the_backends_exist(old_jaxlib, monkeypatch):
    import jax.numpy as jnp

    jnp.ones(1).block_until_ready()           # this process's CPU client exists now
    # without the session's flag (conftest), so that only the backends check can refuse
    monkeypatch.setenv("XLA_FLAGS", env_without_hoisting()["XLA_FLAGS"])
    before = dict(os.environ)
    assert xla_cpu.hoist_small_loops() is None
    assert xla_cpu.hoist_small_loops(environ=os.environ) is None   # os.environ passed explicitly
    assert dict(os.environ) == before
    assert xla_cpu.hoist_small_loops(environ={}) == FLAG           # another mapping: not this process's


@pytest.mark.parametrize("version,parsed", [("0.10.2", (0, 10, 2)), ("0.12.0.dev20260101", (0, 12, 0)),
                                            ("0.11.0rc1", (0, 11, 0)), ("1.0rc1", (1, 0))])
def test_the_jaxlib_version_is_read_by_its_leading_numbers(version, parsed, monkeypatch):
    import jaxlib.version

    monkeypatch.setattr(jaxlib.version, "__version__", version)
    assert xla_cpu._jaxlib_version() == parsed


@pytest.mark.parametrize("bad", [-1, 1.5, True, "65536"])
def test_bad_thresholds_are_refused(bad):
    with pytest.raises(ValueError, match="nbytes"):
        xla_cpu.hoist_small_loops(bad, environ={})


_PROBE = """
import sys
from mpnc_jax.xla_cpu import hoist_small_loops
if sys.argv[1] == "on":
    hoist_small_loops()
import jax, jax.numpy as jnp
from jax import lax

def f(x):   # a loop of small elementwise kernels, no custom call
    def body(c, _):
        return 0.5 * (jnp.tanh(0.1 * c) + jnp.sin(c).sum(0)) + 0.1, None
    return lax.scan(body, x, None, length=100)[0]

print(jax.jit(f).lower(jnp.ones((12, 12))).compile().as_text().count("xla_cpu_small_call"))
"""


def _hoisted_loops(mode: str) -> int:
    r = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, timeout=300,
                       env=env_without_hoisting())
    assert r.returncode == 0, r.stderr[-2000:]
    return int(r.stdout.split()[-1])


@pytest.mark.timeout(600)
@users_backend_options
def test_a_process_that_calls_it_first_compiles_small_loops_whole():
    """Fresh processes (XLA reads the flag when its CPU client starts): with the call, the loop
    is one compiled function (XLA marks it ``xla_cpu_small_call``) on the running jaxlib,
    whether the call set the flag (jaxlib < 0.12) or the jaxlib does it by default. Without
    the call, jaxlib < 0.12 leaves it to the thunk runtime: the flag is what changed it."""
    assert _hoisted_loops("on") >= 1
    if xla_cpu._jaxlib_version() < xla_cpu._HOISTS_BY_DEFAULT:
        assert _hoisted_loops("off") == 0
