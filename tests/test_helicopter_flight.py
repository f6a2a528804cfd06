"""Helicopter plant assembly, crash monitor and closed-loop flights on the test path."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnc_jax.flight import fly, flight_metrics
from mpnc_jax.systems.helicopter.scenario import flight_spec, helicopter_scenario, make_controller
from mpnc_jax.systems.envelope import (
    CRASH_ATTITUDE, CRASH_ENVELOPE, CRASH_GROUND, CRASH_NONFINITE, CRASH_TRACKING,
)
from mpnc_jax.systems.helicopter import design
from mpnc_jax.systems.helicopter.linearize import fast_indices, linearize


@pytest.fixture(scope="module")
def sc():
    return helicopter_scenario(20.0)


def test_quasi_steady_input_matches_numpy_residualization(sc):
    pl = sc.plant
    A, B = (np.asarray(m) for m in linearize(pl.params, pl.s_trim, pl.c_trim))
    slow = np.asarray(design.TRUTH_TO_CONTROLLER)
    fast = np.asarray(fast_indices(pl.params))
    B_r = B[slow] - A[np.ix_(slow, fast)] @ np.linalg.solve(A[np.ix_(fast, fast)], B[fast])
    np.testing.assert_allclose(np.asarray(pl.B_r), B_r, rtol=1e-9, atol=1e-9)
    # published-style hover sensitivities (helicopter-model.md section 3): heave per collective
    # -4.5 ft/s^2/deg, roll per lateral cyclic -0.44 rad/s^2/deg: check sign and magnitude band
    deg = math.pi / 180
    assert -6.0 < B_r[1, 0] * deg < -3.0  # w-dot per deg theta0
    assert -0.6 < B_r[5, 1] * deg < -0.3  # p-dot per deg theta1c
    assert 0.05 < B_r[2, 2] * deg < 0.15  # q-dot per deg theta1s


def test_initial_state_is_hover_trim_at_path_start(sc):
    pl = sc.plant
    x0 = pl.observe(sc.s0)
    pos, vel, psi = sc.task.path.target(0.0)
    np.testing.assert_allclose(np.asarray(x0[9:12]), np.asarray(pos))
    # trimmed: the truth derivative of the rigid body is ~0 at s0 with the trim command
    from mpnc_jax.systems.helicopter import truth

    d = np.asarray(truth.deriv(pl.params, sc.s0, pl.c_trim))
    assert np.max(np.abs(d[:6])) < 1e-6


@pytest.mark.parametrize("case,code", [
    ("ground", CRASH_GROUND), ("attitude", CRASH_ATTITUDE), ("tracking", CRASH_TRACKING),
    ("vrs", CRASH_ENVELOPE), ("nan", CRASH_NONFINITE), ("fine", 0)])
def test_crash_monitor_codes(sc, case, code):
    s = sc.s0
    e = jnp.zeros(12)
    if case == "ground":
        s = s.at[11].set(5.0)  # z down positive: 5 ft below ground
    elif case == "attitude":
        s = s.at[6].set(math.radians(70))
    elif case == "tracking":
        e = e.at[9].set(100.0)
    elif case == "vrs":
        s = s.at[2].set(20.0)  # body w = 20 ft/s down at ~level attitude: 0.5 v_h descent, no forward speed
    elif case == "nan":
        s = s.at[20].set(jnp.nan)
    assert int(sc.monitor.check(s, sc.plant.observe(s), e)) == code


def test_sdre_tracks_the_test_path_at_20_ftps(sc):
    spec = flight_spec(sc, make_controller("sdre", sc))
    res = fly(spec, sc.s0)
    m = flight_metrics(res.records, res.final, spec)
    assert not m["crashed"], m
    assert m["scored_steps"] == sc.n_steps
    assert m["rms_position_error"] < 10.0 and m["position_units"] == "ft"
    assert bool(np.all(np.asarray(res.records.info["sdre_ok"])))
    # the commanded controls stay within the paper's limits
    assert np.all(np.abs(np.asarray(res.records.c)) <= np.asarray(sc.plant.u_limits) + 1e-12)
    # the flight ends near the final hover point
    end = np.asarray(sc.task.path.waypoints)[-1]
    assert np.linalg.norm(np.asarray(res.final.s[9:12]) - end) < 10.0


def test_hover_plant_cache_returns_the_same_plant_bit_for_bit(tmp_path):
    from mpnc_jax.systems.helicopter.plant import _plant_key, hover_plant
    from mpnc_jax.systems.helicopter.params import HelicopterParams

    lines = []
    a = hover_plant(altitude_ft=100.0, cache_dir=str(tmp_path), status=lines.append)
    assert any("trimming" in ln for ln in lines) and len(list(tmp_path.iterdir())) == 1
    lines.clear()
    b = hover_plant(altitude_ft=100.0, cache_dir=str(tmp_path), status=lines.append)
    assert any("from the cache" in ln for ln in lines) and not any("trimming" in ln for ln in lines)
    for f in ("c_trim", "s_trim", "B_r"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
    # the key follows the parameters and the altitude
    p = HelicopterParams()
    assert _plant_key(p, 100.0) != _plant_key(p, 200.0)
    assert _plant_key(p, 100.0) != _plant_key(p.replace(mass=1.01 * p.mass), 100.0)


def _program_keys(spec, s0):
    """The aot keys of every program a flight of ``spec`` runs (whole and chunked)."""
    from mpnc_jax import compile as mcompile
    from mpnc_jax import flight

    key = jax.random.PRNGKey(0)
    fs = jax.eval_shape(flight.init_flight, spec, s0, key)
    j0 = jnp.int32(0)
    return [mcompile._aot_key(None, args) for args in
            ((spec, s0, key), (spec, fs, j0))]


def test_placeholder_scenario_has_the_real_scenarios_programs_for_every_controller(sc):
    """The CLI compiles the costliest flight on the placeholder while the trim runs; a
    placeholder whose structure, static fields or shapes differed would compile it twice."""
    from mpnc_jax import registry
    from mpnc_jax.systems.helicopter.scenario import placeholder_scenario

    system = registry.get("helicopter")
    ph = system.build_placeholder(20.0)
    assert float(jnp.abs(ph.plant.c_trim).max()) == 0.0 and float(jnp.abs(ph.lq_gain).max()) == 0.0   # no trim ran
    for name in system.controllers:
        real, fake = make_controller(name, sc), make_controller(name, ph)
        assert real.plans == fake.plans
        assert _program_keys(flight_spec(ph, fake), ph.s0) == _program_keys(flight_spec(sc, real), sc.s0), name
    # another speed is another path length: other shapes, as for the real scenario
    other = placeholder_scenario(30.0)
    assert _program_keys(flight_spec(other, make_controller("sdre", other)), other.s0) != \
        _program_keys(flight_spec(sc, make_controller("sdre", sc)), sc.s0)
