"""Trim and hover linearization against physical references (helicopter-model.md section 3)."""
import json
import math

import jax
import numpy as np
import pytest

import mpnc_jax.systems.helicopter as H

DEG = math.pi / 180.0


@pytest.fixture(scope="module")
def report(params):
    return H.trim_report(params, 0.0, 100.0)


@pytest.fixture(scope="module")
def forward(params):
    return {V: H.trim_report(params, V, 100.0) for V in (20.0, 40.0)}


def test_hover_trim_converges(hover, report):
    assert bool(hover.converged) and report["converged"]
    assert float(hover.residual_norm) < 1e-8
    # the residual really is the state derivative at the trim point
    d = np.asarray(H.deriv(H.HelicopterParams(), hover.s, hover.c))
    assert np.max(np.abs(d[:9])) < 1e-8 and np.max(np.abs(d[12:])) < 1e-8


def test_hover_inflow_momentum_theory(report, params):
    # momentum theory from the rotor's own thrust: v_i = sqrt(T / (2 rho A))
    rho = float(H.density(params, -100.0))
    vi = math.sqrt(report["thrust_main_lb"] / (2 * rho * math.pi * params.R ** 2))
    lam_mom = vi / (params.Omega * params.R)
    assert report["lambda0"] == pytest.approx(lam_mom, rel=0.05)
    # and from the weight (disc loading; thrust = weight + download + tail lift ~ W)
    vh_w = math.sqrt(params.mass * params.g / (2 * rho * math.pi * params.R ** 2))
    assert report["lambda0"] == pytest.approx(vh_w / (params.Omega * params.R), rel=0.05)


def test_hover_attitude_h60_family(report):
    # H-60 family: 4-5 deg nose up, 2-3 deg left wing down; issue band 3-6 up, 1-4 left
    assert 3.0 <= report["theta_deg"] <= 6.0
    assert -4.0 <= report["phi_deg"] <= -1.0


def test_hover_power_and_figure_of_merit(report, params):
    assert 1400.0 <= report["power_hp"] <= 1800.0
    rho = float(H.density(params, -100.0))
    T = report["thrust_main_lb"]
    p_ideal = T * math.sqrt(T / (2 * rho * math.pi * params.R ** 2)) / 550.0
    fm = p_ideal / report["power_main_hp"]
    assert 0.6 <= fm <= 0.8  # typical figure of merit of a well-designed rotor in hover


def test_hover_controls_inside_limits(report):
    c = report["controls_deg"]
    assert abs(c["theta0"]) < 20 and abs(c["theta1c"]) < 20 and abs(c["theta1s"]) < 20
    assert 0.0 < c["thetaT"] < 45.0  # positive pedal balances the CCW rotor's torque


def test_report_is_json_and_has_keys(report):
    text = json.dumps(report)
    d = json.loads(text)
    for key in ("controls_deg", "theta_deg", "phi_deg", "lambda0", "power_hp", "flapping_deg",
                "converged", "residual_norm", "thrust_main_lb"):
        assert key in d
    assert set(d["controls_deg"]) == {"theta0", "theta1c", "theta1s", "thetaT"}


def test_forward_flight_trims_and_trends(report, forward):
    for V, r in forward.items():
        assert r["converged"] and r["residual_norm"] < 1e-8, V
    t1s = [report["controls_deg"]["theta1s"], forward[20.0]["controls_deg"]["theta1s"],
           forward[40.0]["controls_deg"]["theta1s"]]
    assert t1s[0] > t1s[1] > t1s[2]  # more forward cyclic with speed
    # power falls from hover into translational lift; steady inflow has more downwash aft
    assert forward[40.0]["power_hp"] < report["power_hp"]
    assert forward[40.0]["lambda1c"] > 0.0


def test_response_signs_one_second_after_steps(params, hover):
    f = jax.jit(lambda s, c: H.step(params, s, c))
    n = int(round(1.0 / params.dt))
    out = []
    for k in range(4):
        c = hover.c.at[k].add(1.0 * DEG)
        s = hover.s
        for _ in range(n):
            s = f(s, c)
        out.append(np.asarray(s))
    col, lat, lon, ped = out
    assert col[2] < -1.0 and col[5] > 0.02   # climb (w < 0 is up) and nose-right yaw
    assert lat[3] < -0.05                    # lateral cyclic +theta1c: roll left
    assert lon[4] > 0.02                     # longitudinal cyclic +theta1s: nose up
    assert ped[5] < -0.02                    # tail collective +thetaT: yaw left


def test_hover_rigid_body_modes_articulated_pattern(params, hover):
    Ar, Br = H.rigid_body_linearization(params, hover.s, hover.c)
    A8 = np.asarray(Ar)[:8, :8]
    ev, V = np.linalg.eig(A8)
    real = np.abs(ev.imag) < 1e-9
    # heave subsidence: real, stable, w-dominated velocity, close to Zw
    vel_share_w = np.abs(V[2]) / np.sum(np.abs(V[0:3]), axis=0)
    heave = [i for i in range(8) if real[i] and vel_share_w[i] > 0.5]
    assert len(heave) == 1 and ev[heave[0]].real < 0
    assert ev[heave[0]].real == pytest.approx(A8[2, 2], rel=0.15)
    # yaw subsidence: real, stable, r-dominated rates
    rate_share_r = np.abs(V[5]) / np.sum(np.abs(V[3:6]), axis=0)
    yaw = [i for i in range(8) if real[i] and rate_share_r[i] > 0.5 and i not in heave]
    assert len(yaw) == 1 and ev[yaw[0]].real < 0
    # unstable oscillation, present in the longitudinal (u, w, q, theta) subsystem itself
    assert np.any((ev.real > 0) & (np.abs(ev.imag) > 0.1))
    lon = [0, 2, 4, 7]
    ev_lon = np.linalg.eigvals(A8[np.ix_(lon, lon)])
    assert np.any((ev_lon.real > 0) & (np.abs(ev_lon.imag) > 0.1))
    # quasi-steady control power signs (Padfield-type hover derivatives)
    Bq = np.asarray(Br)
    assert Bq[2, 0] < 0 and Bq[3, 1] < 0 and Bq[4, 2] > 0 and Bq[5, 3] < 0
    # consistency: L_theta1c Ixx ~ M_theta1s Iyy (same hub moment per rad of cyclic)
    assert abs(Bq[3, 1]) * params.Ixx == pytest.approx(Bq[4, 2] * params.Iyy, rel=0.2)


def test_trim_refuses_without_x64(params):
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(RuntimeError, match="float64"):
            H.trim(params, 0.0, 100.0)
    finally:
        jax.config.update("jax_enable_x64", True)


def test_trim_bad_input(params):
    with pytest.raises(ValueError):
        H.trim(params, float("nan"), 100.0)
    with pytest.raises(ValueError):
        H.trim(params, -5.0, 100.0)


def test_hover_plant_runs_work_ahead_while_trimming_only_on_a_cache_miss_and_the_placeholder_matches(tmp_path):
    import threading

    from mpnc_jax import compile as mcompile
    from mpnc_jax.systems.helicopter.plant import hover_plant, placeholder_plant

    ran = []
    ahead = lambda: ran.append(threading.current_thread().name)  # noqa: E731
    real = hover_plant(cache_dir=str(tmp_path), while_trimming=ahead)
    for _ in range(100):
        if ran:
            break
        threading.Event().wait(0.05)
    assert len(ran) == 1 and ran[0] != threading.main_thread().name   # in its own thread
    hover_plant(cache_dir=str(tmp_path), while_trimming=ahead)        # from the cache: nothing to overlap
    assert len(ran) == 1
    # programs compiled ahead on the placeholder are the real plant's (same structure, shapes, dtypes)
    assert mcompile._aot_key(None, (placeholder_plant(),)) == mcompile._aot_key(None, (real,))


AHEAD_THEN_FAIL = """
import sys, jax, jax.numpy as jnp
from jax import lax
import mpnc_jax
from mpnc_jax.systems.helicopter import plant as hp
mpnc_jax.enable_x64()
spin = jax.jit(lambda x: lax.fori_loop(0, 100_000_000, lambda i, y: jnp.sin(y) + 1e-9, x))
spin(0.0).block_until_ready()   # compiled here; the ahead work only runs it (seconds, inside XLA)
def failing_trim(*args, **kw):
    raise SystemExit(3)         # the trim fails at once, while the ahead work runs
hp.trim = failing_trim
hp.hover_plant(while_trimming=lambda: spin(1.0).block_until_ready())
"""


def test_a_failing_trim_exits_with_its_own_status_while_work_ahead_runs():
    """The ahead thread is inside a JAX call when the trim fails: the process still exits 3.

    As a daemon thread it crashed the interpreter's finalization (-6, SIGABRT, on 3.11;
    -11, SIGSEGV, on 3.13).
    """
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-c", AHEAD_THEN_FAIL], capture_output=True, text=True, timeout=300)
    assert p.returncode == 3, (p.returncode, p.stderr[-2000:])
