"""Monte-Carlo flights: nominal equivalence with fly(), reproducibility, crash bookkeeping, bad input.

All batched runs share one compiled program (LQ, 40 samples, chunks of 4 flights).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnc_jax.flight import FlightSpec, flight_metrics, fly
from mpnc_jax.montecarlo import NoPerturbation, run_montecarlo
from mpnc_jax.scenario import make_controller
from mpnc_jax.systems.helicopter.scenario import helicopter_scenario
from mpnc_jax.systems.helicopter import uncertainty as unc
from mpnc_jax.systems.helicopter.disturbed import DisturbedHelicopter, helicopter_perturbation
from mpnc_jax.systems.helicopter.params import HelicopterParams
from mpnc_jax.systems.helicopter.wind import wind_model

N_STEPS = 40


@pytest.fixture(scope="module")
def sc():
    return helicopter_scenario(20.0)


def _mc(sc, n, wind, scale, **kw):
    return run_montecarlo(sc, make_controller("lq", sc), n, helicopter_perturbation(sc, wind, scale),
                          seed=kw.pop("seed", 0), chunk=kw.pop("chunk", min(n, 4)), n_steps=N_STEPS, **kw)


def test_nominal_batch_equals_plain_flight(sc):
    # no wind, no uncertainty: every Monte-Carlo flight is the nominal flight of flight.fly
    res = _mc(sc, 4, "none", 0.0)
    ctrl = make_controller("lq", sc)
    spec = FlightSpec(truth=sc.plant, model=sc.plant, controller=ctrl, task=sc.task, weights=sc.weights,
                      monitor=sc.monitor, n_steps=N_STEPS)
    ref = fly(spec, sc.s0)
    m = flight_metrics(ref.records, ref.final, spec)
    for r in res.rows:
        for k in ("cost", "rms_position_error", "max_position_error", "control_effort", "saturation_fraction"):
            np.testing.assert_allclose(r[k], m[k], rtol=1e-10, err_msg=k)
        assert r["saturation_time_s"] == pytest.approx(m["saturation_fraction"] * m["flight_time_s"])
        assert r["crashed"] == m["crashed"] and r["scored_steps"] == m["scored_steps"] == N_STEPS
    pos = np.asarray(ref.records.x)[::5, 9:12]
    np.testing.assert_allclose(res.paths[0], pos, rtol=1e-10, atol=1e-9)


def test_disturbed_flights_reproducible_and_chunk_independent(sc):
    a = _mc(sc, 6, "moderate", 1.0, chunk=4)  # two chunks, the second padded
    b = _mc(sc, 4, "moderate", 1.0)
    assert len(a.rows) == 6
    for ra, rb in zip(a.rows[:4], b.rows):
        for k in ("cost", "rms_position_error", "pert_mass", "pert_cg_x"):
            assert ra[k] == rb[k], k
    costs = np.array([r["cost"] for r in a.rows])
    assert np.all(np.isfinite(costs)) and np.ptp(costs) > 0.01 * costs.mean()  # flights differ
    masses = np.array([r["pert_mass"] for r in a.rows])
    assert np.all(np.abs(masses - 1.0) <= 2 * unc.SIGMA.mass + 1e-12) and np.ptp(masses) > 0
    c = _mc(sc, 4, "moderate", 1.0, seed=1)
    assert c.rows[0]["cost"] != b.rows[0]["cost"]


def test_chunk_store_resumes_only_the_missing_chunks_with_equal_rows(sc, tmp_path):
    """A run killed after its first chunk keeps it; the rerun flies only the rest and its rows are
    the uninterrupted run's. A chunk file of other settings is never read (the key differs)."""
    from mpnc_jax.montecarlo import ChunkStore, settings_key

    full = _mc(sc, 6, "moderate", 1.0, chunk=4)
    key = settings_key({"n": 6, "chunk": 4, "wind": "moderate"})
    assert key != settings_key({"n": 6, "chunk": 4, "wind": "light"})
    store = ChunkStore(tmp_path, key)
    store.put(0, store_out := _chunk0(sc))
    res = _mc(sc, 6, "moderate", 1.0, chunk=4, store=store)
    assert res.resumed_chunks == 1
    assert [r["cost"] for r in res.rows] == [r["cost"] for r in full.rows]
    assert [r["pert_mass"] for r in res.rows] == [r["pert_mass"] for r in full.rows]
    assert store.get(1) is not None   # the chunk it flew is on disk
    again = _mc(sc, 6, "moderate", 1.0, chunk=4, store=store)
    assert again.resumed_chunks == 2 and [r["cost"] for r in again.rows] == [r["cost"] for r in full.rows]
    (tmp_path / key / "chunk-000001.pkl").write_bytes(b"partial")   # a torn file is flown again
    assert _mc(sc, 6, "moderate", 1.0, chunk=4, store=store).resumed_chunks == 1
    assert store_out is not None


def _chunk0(sc):
    """The outputs of flights 0..3 as the first chunk of a 6-flight run with chunk 4 computes them."""
    from mpnc_jax.montecarlo import ChunkStore

    class Keep(ChunkStore):
        def __init__(self):
            self.kept = {}

        def has(self, c):
            return False

        def get(self, c):
            return None

        def put(self, c, out):
            self.kept[c] = out

    k = Keep()
    _mc(sc, 4, "moderate", 1.0, chunk=4, store=k)
    return k.kept[0]


def test_crashes_are_recorded_not_dropped(sc):
    # a 250 ft/s side wind (same compiled program: a custom WindModel) throws the helicopter off the path
    wm = wind_model("severe", airspeed_ftps=20.0, dt=sc.plant.dt, steady_ned=(0.0, 250.0, 0.0))
    res = _mc(sc, 4, wm, 1.0)
    assert len(res.rows) == 4
    crashed = [r for r in res.rows if r["crashed"]]
    assert crashed, [r["max_position_error"] for r in res.rows]
    for r in crashed:
        assert r["crash_code"] != 0 and isinstance(r["crash_reason"], str)
        assert 0 < r["crash_time_s"] <= N_STEPS * sc.plant.dt and r["scored_steps"] < N_STEPS
    assert res.summary["crash_rate"] == len(crashed) / 4
    assert sum(res.summary["crash_reasons"].values()) == len(crashed)


def test_bad_input(sc):
    lq = make_controller("lq", sc)
    for kw, msg in [(dict(n=0), "positive"), (dict(n=-3), "positive"), (dict(n=4, chunk=5), "exceed")]:
        args = dict(sc=sc, controller=lq, n=4)
        args.update(kw)
        with pytest.raises(ValueError, match=msg):
            run_montecarlo(**args)
    for kw, msg in [(dict(wind="gale"), "wind"), (dict(uncertainty=float("nan")), "finite"),
                    (dict(uncertainty=-1.0), ">= 0"), (dict(uncertainty=10.0), "multiplier"),
                    # scale 2 samples servo lags down to 0.2 tau: h / tau = 4.9, beyond RK4's
                    # real-axis limit (measured: such a flight went non-finite within 0.4 s for
                    # every controller)
                    (dict(uncertainty=2.0), "integrable")]:
        with pytest.raises(ValueError, match=msg):
            helicopter_perturbation(sc, **{"wind": "none", "uncertainty": 0.0, **kw})
    with pytest.raises(ValueError, match="Controller object"):
        run_montecarlo(sc, "pid", 4)
    # nothing drawn: the default perturbation says its flights are identical
    assert NoPerturbation(truth=sc.truth).identical and helicopter_perturbation(sc, "none", 0.0).identical
    assert not helicopter_perturbation(sc, "light", 0.0).identical


def test_perturbation_apply_and_validation(sc):
    p = HelicopterParams()
    pert = unc.Perturbation(mass=1.1, Ixx=0.9, Iyy=1.0, Izz=1.2, lift_slope=0.95, tau_servo=1.5, cg_x=0.5, cg_z=-0.2)
    q = unc.apply(p, pert)
    assert q.mass == pytest.approx(1.1 * p.mass) and q.Izz == pytest.approx(1.2 * p.Izz)
    assert q.lift_slope == pytest.approx(0.95 * p.lift_slope) and q.tau_servo == pytest.approx(1.5 * p.tau_servo)
    assert q.r_hub_x == pytest.approx(p.r_hub_x - 0.5) and q.r_tr_z == pytest.approx(p.r_tr_z + 0.2)
    assert q.Ixz == p.Ixz and q.R == p.R
    with pytest.raises(ValueError, match="non-finite"):
        unc.apply(p, pert.replace(Iyy=float("nan")))
    with pytest.raises(ValueError, match="positive"):
        unc.apply(p, pert.replace(mass=-1.0))
    # samples respect the truncation and have roughly the documented spread
    z = jax.vmap(lambda k: unc.sample(k, 1.0))(jax.random.split(jax.random.PRNGKey(0), 4000))
    assert z.tau_servo.dtype == jnp.float64                       # a Python float scale: the default type
    z32 = unc.sample(jax.random.PRNGKey(0), jnp.float32(1.0))     # a float32 scale: a float32 flight's draw
    assert {getattr(z32, f).dtype for f in unc.MULTIPLIERS + unc.OFFSETS} == {jnp.dtype(jnp.float32)}
    m = np.asarray(z.tau_servo)
    assert np.all(np.abs(m - 1) <= 2 * 0.2 + 1e-12)
    # std of N(0,1) truncated at +-2 is 0.8796
    np.testing.assert_allclose(np.std(m), 0.2 * 0.8796, rtol=0.05)
    # the disturbed plant with nominal params and no wind steps exactly like the nominal plant
    dp = DisturbedHelicopter(model=sc.plant, params=sc.plant.params, wind=wind_model("none"),
                             key=jax.random.PRNGKey(0))
    # a controller learns only the 26 helicopter states: the filter states and counter stay hidden
    np.testing.assert_array_equal(np.asarray(dp.measure(dp.initial_state(sc.s0))), np.asarray(sc.s0))
    assert dp.u_trim is sc.plant.u_trim and dp.n_x == 12 and dp.dt == sc.plant.dt
    u = jnp.array([0.01, -0.005, 0.002, 0.0])
    s1 = jax.jit(dp.step)(dp.initial_state(sc.s0), u)
    # Not bitwise: the zero wind still enters the rotor's inflow arithmetic, and jaxlib 0.12's XLA
    # fuses (contracts) that differently from the nominal program (observed 3.7e-15 relative;
    # jaxlib 0.10 happened to give identical bits). 1e-13 is a few tens of ulps.
    np.testing.assert_allclose(np.asarray(s1[:26]), np.asarray(jax.jit(sc.plant.step)(sc.s0, u)), rtol=1e-13, atol=0)
    assert float(s1[-1]) == 1.0
