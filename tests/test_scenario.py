"""The generic scenario and registry: controllers for any plant, defaults scaled to the plant."""
import jax.numpy as jnp
import numpy as np
import pytest

from mpnc_jax import registry
from mpnc_jax.flight import FlightSpec, flight_metrics, fly
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.scenario import build_scenario, default_optimizer, flight_spec, make_controller
from mpnc_jax.systems.base import SetpointTask, TrajectoryTask
from mpnc_jax.systems.envelope import CrashMonitor

from test_flight import DoubleIntegrator


def test_default_rates_reproduce_the_helicopters_measured_rate():
    # DBD_GAIN is calibrated on the helicopter (HELICOPTER_DBD was measured by a sweep)
    from mpnc_jax.systems.helicopter.scenario import HELICOPTER_DBD, default_weights
    from mpnc_jax.systems.helicopter.truth import control_limits
    from mpnc_jax.systems.helicopter.params import HelicopterParams

    class Box:
        u_max = np.asarray(control_limits(HelicopterParams()))
        u_min = -u_max
    hp = default_optimizer(Box, default_weights(), 25).hyperparams
    for k in ("learning_rate", "kappa", "max_rate"):
        assert hp[k] == pytest.approx(HELICOPTER_DBD[k], rel=1e-12)
    # rates follow the cost's curvature: 100x the control weight gives 1/100 the rate
    w = default_weights()
    w100 = CostWeights.create(w.Q, 100 * w.R, w.R_sat)
    assert default_optimizer(Box, w100, 25).hyperparams["learning_rate"] == pytest.approx(hp["learning_rate"] / 100)


def test_bryson_weights():
    w = CostWeights.bryson([2.0, 0.5], [0.1], sat_factor=10.0)
    np.testing.assert_allclose(np.asarray(w.Q), np.diag([0.25, 4.0]))
    np.testing.assert_allclose(np.asarray(w.R), [[100.0]])
    np.testing.assert_allclose(np.asarray(w.R_sat), [[1000.0]])
    with pytest.raises(ValueError, match="positive"):
        CostWeights.bryson([1.0, 0.0], [1.0])


def _scenario(task=None):
    plant = DoubleIntegrator(a=jnp.asarray(0.0))
    task = SetpointTask(jnp.array([1.0, 0.0])) if task is None else task
    w = CostWeights.bryson([0.5, 1.0], [2.0])
    return build_scenario("di", plant, task, w, n_steps=60, s0=jnp.zeros(2), monitor=CrashMonitor(max_error=50.0))


def test_every_controller_flies_a_plant_the_factory_never_saw():
    sc = _scenario()
    for name in ("lq", "sdre", "mpnc"):
        ctrl = make_controller(name, sc, hidden=8, horizon=6, update=3, epochs=2)
        spec = flight_spec(sc, ctrl)
        res = fly(spec, sc.s0, jit_whole=not ctrl.plans)
        m = flight_metrics(res.records, res.final, spec)
        assert not m["crashed"] and np.isfinite(m["cost"]), (name, m)
        # the set point is reached
        assert abs(float(res.records.x[-1, 0]) - 1.0) < 0.1, name
    # the setpoint task declares no position: those metrics are omitted, not made up
    assert "rms_position_error" not in m
    with pytest.raises(ValueError, match="heading"):
        make_controller("lq-heading", sc)
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("pid", sc)


def test_the_sdre_controller_flies_the_unrolled_solve_and_mpnc_keeps_the_default():
    """``make_controller("sdre")`` solves with SDRE_FLIGHT_OPTIONS (the doubling's solve an
    unrolled elimination: no library call in its loop), MPNC's inner SDRE with the defaults;
    the flight agrees with one flown on the default settings to round-off."""
    from mpnc_jax.control.feedback import SDREController
    from mpnc_jax.linalg.options import DEFAULT_OPTIONS
    from mpnc_jax.scenario import SDRE_FLIGHT_OPTIONS, sdre_design

    sc = _scenario()
    flown = make_controller("sdre", sc)
    assert flown.sdre.options == SDRE_FLIGHT_OPTIONS and SDRE_FLIGHT_OPTIONS.unbatched == "unrolled"
    assert SDRE_FLIGHT_OPTIONS.replace(unbatched=DEFAULT_OPTIONS.unbatched) == DEFAULT_OPTIONS
    assert make_controller("mpnc", sc, hidden=8, horizon=6, update=3, epochs=2).sdre.options == DEFAULT_OPTIONS
    a = fly(flight_spec(sc, flown), sc.s0).records
    b = fly(flight_spec(sc, SDREController(sdre=sdre_design(sc))), sc.s0).records
    assert bool(np.all(np.asarray(a.info["sdre_ok"]))) and bool(np.all(np.asarray(b.info["sdre_ok"])))
    np.testing.assert_allclose(np.asarray(a.u), np.asarray(b.u), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(float(np.sum(a.cost)), float(np.sum(b.cost)), rtol=1e-12)


def test_trajectory_task_from_a_function_of_time_gives_position_metrics():
    task = TrajectoryTask.from_function(lambda t: jnp.array([jnp.sin(t), jnp.cos(t)]), 60, 0.1,
                                        position_index=(0,), position_units="m")
    sc = _scenario(task)
    spec = flight_spec(sc, make_controller("sdre", sc))
    res = fly(spec, sc.s0)
    m = flight_metrics(res.records, res.final, spec)
    assert m["position_units"] == "m" and 0 < m["rms_position_error"] < 1.0
    e = np.asarray(res.records.e)[:, 0]
    np.testing.assert_allclose(m["rms_position_error"], np.sqrt(np.mean(e ** 2)), rtol=1e-12)


def test_flight_spec_names_a_shape_mismatch():
    plant = DoubleIntegrator(a=jnp.asarray(0.0))
    w = CostWeights.bryson([0.5, 1.0], [2.0])
    lq = make_controller("lq", _scenario())
    with pytest.raises(ValueError, match="measures a state of shape"):
        class Bigger(DoubleIntegrator):
            n_state: int = 3

            def measure(self, s):
                return s
        FlightSpec(truth=Bigger(a=jnp.asarray(0.0)), model=plant, controller=lq, task=SetpointTask(jnp.zeros(2)),
                   weights=w, monitor=CrashMonitor(), n_steps=10)
    with pytest.raises(ValueError, match="weights"):
        FlightSpec(truth=plant, model=plant, controller=lq, task=SetpointTask(jnp.zeros(2)),
                   weights=CostWeights.bryson([1.0, 1.0, 1.0], [1.0]), monitor=CrashMonitor(), n_steps=10)


def test_registry_resolves_names_entry_points_and_module_attributes():
    assert registry.names()[0] == "helicopter"
    heli = registry.get("helicopter")
    assert heli.speed.max == pytest.approx(52.64, abs=0.01)
    assert registry.get("mpnc_jax.systems.helicopter.app:SYSTEM") is heli
    with pytest.raises(ValueError, match="unknown system"):
        registry.get("zeppelin")
    with pytest.raises(ValueError, match="has no attribute"):
        registry.get("mpnc_jax.systems.helicopter.app:NOPE")
    with pytest.raises(ValueError, match="speed must lie in"):
        heli.build(1e6)
    mine = registry.System(name="di-test", description="double integrator", scenario=lambda status=None: _scenario())
    registry.register(mine)
    assert registry.get("di-test") is mine and "di-test" in registry.names()
    assert mine.build().name == "di"


def test_default_rates_stay_inside_their_bounds_for_a_wide_control_box():
    # a box of +-100 with a 0.05 tolerance: the designed rate is far below delta-bar-delta's
    # library min_rate (1e-8); the bounds must follow the designed rate, not clip or reject it
    class WideBox:
        u_min, u_max = np.full(1, -100.0), np.full(1, 100.0)
    w = CostWeights.bryson([1.0, 1.0], [0.05])
    opt = default_optimizer(WideBox, w, 25)
    hp = opt.hyperparams
    assert hp["min_rate"] <= hp["learning_rate"] <= hp["max_rate"] and hp["learning_rate"] < 1e-8
    state = opt.build().init({"w": jnp.zeros(3)})
    np.testing.assert_allclose(np.asarray(state[0].rates["w"]), hp["learning_rate"], rtol=1e-12)


def test_lq_gain_cache_returns_the_designed_gain_bit_for_bit_and_is_keyed_by_the_inputs(tmp_path, monkeypatch):
    import mpnc_jax.scenario as scenario

    plant = DoubleIntegrator(a=jnp.asarray(0.0))
    task = SetpointTask(jnp.array([1.0, 0.0]))
    w = CostWeights.bryson([0.5, 1.0], [2.0])
    lines = []

    def build(weights=w, p=plant):
        return build_scenario("di", p, task, weights, n_steps=10, s0=jnp.zeros(2), cache_dir=str(tmp_path),
                              status=lines.append)

    K = np.asarray(build().lq_gain)
    files = list(tmp_path.glob("lq-*.npy"))
    assert len(files) == 1 and "designing the LQ gain" in lines[-1]
    # the same inputs: read back, no design (a design now would fail the test)
    real = scenario.design_lq_gain
    monkeypatch.setattr(scenario, "design_lq_gain", lambda *a: pytest.fail("designed again on a cache hit"))
    K2 = np.asarray(build().lq_gain)
    assert K2.tobytes() == K.tobytes() and "from the cache" in lines[-1]
    # other weights, or another plant value: another key, designed afresh
    monkeypatch.setattr(scenario, "design_lq_gain", real)
    w2 = CostWeights.bryson([0.5, 1.0], [0.5])
    K3 = np.asarray(build(w2).lq_gain)
    assert not np.allclose(K3, K) and "designing" in lines[-1]
    build(p=DoubleIntegrator(a=jnp.asarray(0.3)))
    assert "designing" in lines[-1] and len(list(tmp_path.glob("lq-*.npy"))) == 3
    # an unreadable entry is designed again (and overwritten), never trusted
    files[0].write_bytes(b"not an array")
    assert np.asarray(build().lq_gain).tobytes() == K.tobytes() and "designing" in lines[-1]
    assert np.load(files[0]).tobytes() == K.tobytes()


def test_lq_gain_of_a_plant_without_a_source_file_is_designed_and_not_cached(tmp_path):
    ns = {}
    exec("from test_flight import DoubleIntegrator\nclass Anon(DoubleIntegrator):\n    pass\n", ns)
    plant = ns["Anon"](a=jnp.asarray(0.0))
    w = CostWeights.bryson([0.5, 1.0], [2.0])
    sc = build_scenario("anon", plant, SetpointTask(jnp.array([1.0, 0.0])), w, n_steps=10, s0=jnp.zeros(2),
                        cache_dir=str(tmp_path))
    assert np.all(np.isfinite(np.asarray(sc.lq_gain))) and not list(tmp_path.glob("lq-*"))


@pytest.mark.timeout(20)
def test_mpnc_lr_scales_the_scenarios_rates():
    from mpnc_jax.mpnc.optim import Optimizer

    sc = _scenario()
    base = default_optimizer(sc.model, sc.weights, 6)
    ctrl = make_controller("mpnc", sc, hidden=8, horizon=6, update=3, epochs=2, lr=3.0 * base.hyperparams["learning_rate"])
    hp = ctrl.optimizer.hyperparams
    for k in ("learning_rate", "kappa", "min_rate", "max_rate"):
        assert hp[k] == pytest.approx(3.0 * base.hyperparams[k], rel=1e-12)
    assert hp["phi"] == base.hyperparams["phi"] and hp["theta"] == base.hyperparams["theta"]
    adam = make_controller("mpnc", sc, hidden=8, horizon=6, update=3, optimizer=Optimizer("adam", {"learning_rate": 1e-3}),
                           lr=2e-3).optimizer
    assert adam == Optimizer("adam", {"learning_rate": 2e-3})
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="lr must be a positive number"):
            make_controller("mpnc", sc, hidden=8, horizon=6, update=3, lr=bad)
