"""Compiler options are requested, never imposed; drivers compile ahead and run once."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnc_jax import compile as mcompile
from mpnc_jax import pytree
from mpnc_jax.control.controller import Controller
from mpnc_jax.flight import FlightSpec, fly
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.systems.base import SetpointTask
from mpnc_jax.systems.envelope import CrashMonitor

from test_flight import DoubleIntegrator

BOGUS = "xla_mpnc_jax_option_that_does_not_exist"


def test_a_rejected_option_is_dropped_and_the_program_still_runs():
    assert BOGUS not in mcompile.accepted_options({BOGUS: True})
    f = mcompile.jit(lambda x: 2.0 * x + 1.0, compiler_options={BOGUS: True, **mcompile.DEFAULT_COMPILER_OPTIONS})
    np.testing.assert_allclose(np.asarray(f(jnp.arange(3.0))), [1.0, 3.0, 5.0])
    # AOT path of the drivers too
    exe, seconds = mcompile.aot(f, jnp.arange(4.0))
    np.testing.assert_allclose(np.asarray(exe(jnp.arange(4.0))), [1.0, 3.0, 5.0, 7.0])
    assert seconds > 0.0


def test_accepted_options_are_detected_by_compiling_not_by_version():
    # whatever this XLA says about the default option, the answer is what a compile says
    for name, value in mcompile.DEFAULT_COMPILER_OPTIONS.items():
        probe = jax.jit(lambda x: x + 1).lower(np.float32(0))
        try:
            probe.compile(compiler_options={name: value})
            accepted = True
        except Exception:
            accepted = False
        assert (name in mcompile.accepted_options()) == accepted
    with pytest.raises(TypeError):
        mcompile.DEFAULT_COMPILER_OPTIONS["x"] = 1   # read-only: settings are values, not a mutable global


def test_aot_reuses_the_executable_for_the_same_shapes():
    f = mcompile.jit(lambda x: x * 3.0)
    _, first = mcompile.aot(f, jnp.ones(5))
    _, again = mcompile.aot(f, jnp.zeros(5))
    _, other = mcompile.aot(f, jnp.ones(6))
    assert first > 0.0 and again == 0.0 and other > 0.0


def test_aot_call_for_a_key_being_compiled_waits_for_that_compile_instead_of_repeating_it():
    import threading

    lowered_calls = []
    f = mcompile.jit(lambda x: jnp.sin(x) * 2.0)
    real_lower = f.lower
    started, release = threading.Event(), threading.Event()

    class SlowLower:   # the first lowering blocks until released, so a second caller arrives mid-compile
        def __getattr__(self, name):
            return getattr(f, name)

        def lower(self, *args):
            lowered_calls.append(1)
            started.set()
            release.wait(30)
            return real_lower(*args)

    g = SlowLower()
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("first", mcompile.aot(g, jnp.ones(3))))
    t.start()
    assert started.wait(30)
    told = []
    waiter = threading.Thread(target=lambda: out.setdefault("second", mcompile.aot(g, jnp.zeros(3),
                                                                                  on_lowered=lambda: told.append(1))))
    waiter.start()
    waiter.join(0.5)
    assert waiter.is_alive() and told == [1]   # waiting, told at once that it needs no GIL
    release.set()
    t.join(30)
    waiter.join(30)
    assert len(lowered_calls) == 1             # compiled once
    assert out["second"][0] is out["first"][0] and out["second"][1] > 0.0   # the wait is its compile time
    np.testing.assert_allclose(np.asarray(out["second"][0](jnp.zeros(3))), 0.0)


def test_aot_compile_failure_lets_the_next_call_compile():
    f = mcompile.jit(lambda x: x.reshape(7))   # lowering fails for a 3-vector
    for _ in range(2):                           # the failed key is not left pending (no hang)
        with pytest.raises(Exception):
            mcompile.aot(f, jnp.ones(3))
    assert mcompile.aot(f, jnp.ones(7))[1] > 0.0


def test_lq_design_precompiled_on_placeholder_values_is_the_design_of_the_real_plant():
    from mpnc_jax.control import feedback
    from mpnc_jax.control.lqr import dlqr

    w = CostWeights.bryson([0.5, 1.0], [2.0])
    x0 = jnp.zeros(2)
    # compiled on a plant with other values of the same shapes, then designed on the real one
    assert feedback.precompile_lq_gain(DoubleIntegrator(a=jnp.asarray(123.0)), w.Q, w.R) > 0.0
    real = DoubleIntegrator(a=jnp.asarray(0.2))
    assert mcompile.is_compiled(feedback._lq_gain, real, x0, jnp.asarray(w.Q), jnp.asarray(w.R))
    K = feedback.design_lq_gain(real, x0, w.Q, w.R)
    Phi, Gamma = real.sdc(x0)
    K_ref = dlqr(Phi, Gamma, w.Q, w.R)[0]   # the same design through an uncompiled path
    np.testing.assert_allclose(np.asarray(K), np.asarray(K_ref), rtol=1e-10, atol=1e-12)


class CountingLQ(Controller):
    """u = -K e, reporting every executed plan and act to a host callback (counts runs, not traces)."""

    K: jax.Array
    tag: int = pytree.field(pytree_node=False, default=0)

    plans = True

    def init(self, model, task, m0, key):
        return jnp.zeros(())

    def plan(self, model, task, state, obs, k):
        jax.debug.callback(lambda: _COUNTS.__setitem__("plan", _COUNTS["plan"] + 1), ordered=False)
        return state, {}

    def act(self, model, task, state, obs, k):
        jax.debug.callback(lambda: _COUNTS.__setitem__("act", _COUNTS["act"] + 1), ordered=False)
        return -self.K @ obs.e, state, {}


_COUNTS = {"plan": 0, "act": 0}


@pytest.mark.parametrize("jit_whole", [True, False])
def test_fly_runs_each_program_once_and_times_the_compile_apart(jit_whole):
    plant = DoubleIntegrator(a=jnp.asarray(0.0))
    ctrl = CountingLQ(K=jnp.array([[1.0, 1.5]]), update_every=4, tag=int(jit_whole))
    w = CostWeights.create(jnp.eye(2), jnp.eye(1), jnp.eye(1))
    spec = FlightSpec(truth=plant, model=plant, controller=ctrl, task=SetpointTask(jnp.zeros(2)), weights=w,
                      monitor=CrashMonitor(max_error=1e3), n_steps=10)
    s0 = jnp.array([1.0, 0.0])
    _COUNTS.update(plan=0, act=0)
    res = fly(spec, s0, jit_whole=jit_whole)
    jax.effects_barrier()
    # 10 samples in chunks of 4: 3 plans and 12 acts (the last chunk is padded), each run once
    assert _COUNTS == {"plan": 3, "act": 12}
    assert res.compile_seconds > 0.0
    _COUNTS.update(plan=0, act=0)
    res2 = fly(spec, s0, jit_whole=jit_whole)
    jax.effects_barrier()
    assert _COUNTS == {"plan": 3, "act": 12}
    assert res2.compile_seconds == 0.0          # same shapes: nothing compiled again
    np.testing.assert_array_equal(np.asarray(res.records.s), np.asarray(res2.records.s))


def test_compile_flight_tells_when_lowered_before_the_plan_program_is_compiled(monkeypatch):
    """Chunked flights: the signal comes once init, plan and advance are lowered, while XLA may
    still compile the plan. Here the plan's compile waits (up to 60 s) for the signal: a
    signal sent only after the compiles would time that wait out."""
    import threading

    from mpnc_jax import flight

    told = threading.Event()
    waited = []
    real_aot = flight.aot

    def aot(jitted, *args, on_lowered=None):
        if jitted is not flight.plan_jit:
            return real_aot(jitted, *args, on_lowered=on_lowered)

        def then_wait():
            on_lowered()
            waited.append(told.wait(60))   # lowered; compile only once the caller was told
        return real_aot(jitted, *args, on_lowered=then_wait)

    monkeypatch.setattr(flight, "aot", aot)
    plant = DoubleIntegrator(a=jnp.asarray(0.0))
    ctrl = CountingLQ(K=jnp.array([[1.0, 1.5]]), update_every=4, tag=20)
    w = CostWeights.create(jnp.eye(2), jnp.eye(1), jnp.eye(1))
    spec = FlightSpec(truth=plant, model=plant, controller=ctrl, task=SetpointTask(jnp.zeros(2)), weights=w,
                      monitor=CrashMonitor(max_error=1e3), n_steps=10)
    assert flight.compile_flight(spec, jnp.array([1.0, 0.0]), jit_whole=False, on_lowered=told.set) > 0.0
    assert waited == [True]
    # the programs compiled on the abstract initial state are the ones fly runs
    res = fly(spec, jnp.array([1.0, 0.0]), jit_whole=False)
    assert res.compile_seconds == 0.0


@pytest.mark.parametrize("jit_whole", [True, False])
def test_compile_flight_tells_when_lowered_once_before_compiling_and_also_on_failure(jit_whole):
    """The CLI traces its flights one after another on this signal: it must come once, after every
    program is lowered and before XLA's compile finishes, and also when compiling fails early."""
    from mpnc_jax.flight import compile_flight

    plant = DoubleIntegrator(a=jnp.asarray(0.0))
    ctrl = CountingLQ(K=jnp.array([[1.0, 1.5]]), update_every=4, tag=10 + int(jit_whole))
    w = CostWeights.create(jnp.eye(2), jnp.eye(1), jnp.eye(1))
    spec = FlightSpec(truth=plant, model=plant, controller=ctrl, task=SetpointTask(jnp.zeros(2)), weights=w,
                      monitor=CrashMonitor(max_error=1e3), n_steps=10)
    calls = []
    seconds = compile_flight(spec, jnp.array([1.0, 0.0]), jit_whole=jit_whole, on_lowered=lambda: calls.append(1))
    assert calls == [1] and seconds > 0.0
    calls.clear()
    assert compile_flight(spec, jnp.array([1.0, 0.0]), jit_whole=jit_whole,
                          on_lowered=lambda: calls.append(1)) == 0.0   # compiled already: told at once
    assert calls == [1]
    calls.clear()
    with pytest.raises(ValueError, match="s0 must have shape"):
        compile_flight(spec, jnp.ones(3), jit_whole=jit_whole, on_lowered=lambda: calls.append(1))
    assert calls == [1]
