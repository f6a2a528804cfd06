"""The shared RK4 and plants from a vector field (mpnc_jax.systems.integrate, .vector_field)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from mpnc_jax.control.controller import Controller
from mpnc_jax.flight import FlightSpec, flight_metrics, fly
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.systems.base import SetpointTask
from mpnc_jax.systems.envelope import CrashMonitor
from mpnc_jax.systems.integrate import rk4
from mpnc_jax.systems.vector_field import (ExtendedTruth, LaggedTruth, TruthExtension, actuator_lag,
                                           make_plant)

G, EPS = 9.81, 0.1


def pvtol(x, c):
    th, vx, vz, q = x[2:]
    T, M = c
    return jnp.stack([vx, vz, q, -T * jnp.sin(th) + EPS * M * jnp.cos(th), T * jnp.cos(th) - G + EPS * M * jnp.sin(th), M])


def _pvtol(substeps=2, **kw):
    return make_plant(pvtol, dt=0.05, substeps=substeps, n_x=6, u_min=[0.0, -10.0], u_max=[3 * G, 10.0], **kw)


def test_rk4_is_fourth_order_against_the_exact_linear_solution():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 3))
    B = rng.normal(size=(3, 1))
    x0, u, T = rng.normal(size=3), np.array([0.7]), 0.4
    # exact ZOH solution: [x; u]' = [[A, B], [0, 0]] [x; u]
    M = np.zeros((4, 4))
    M[:3, :3], M[:3, 3:] = A, B
    exact = (scipy.linalg.expm(M * T) @ np.concatenate([x0, u]))[:3]
    f = lambda x, u: jnp.asarray(A) @ x + jnp.asarray(B) @ u  # noqa: E731
    errs = [np.abs(np.asarray(rk4(f, T, n)(jnp.asarray(x0), jnp.asarray(u))) - exact).max() for n in (2, 4, 8, 16)]
    orders = np.log2(np.asarray(errs[:-1]) / np.asarray(errs[1:]))
    assert np.all((orders > 3.8) & (orders < 4.3)), orders


def test_rk4_rejects_bad_step_settings():
    f = lambda x, u: -x  # noqa: E731
    for dt, n in ((0.0, 1), (-1.0, 1), (0.1, 0), (0.1, 1.5)):
        with pytest.raises(ValueError):
            rk4(f, dt, n)


def test_step_matches_a_fine_reference_and_respects_the_box():
    model, _ = _pvtol()
    x0 = np.array([0.2, -0.1, 0.3, 0.5, -0.4, 0.2])
    c = np.array([12.0, 1.5])
    sol = solve_ivp(lambda t, x: np.asarray(pvtol(jnp.asarray(x), jnp.asarray(c))), (0, model.dt), x0,
                    rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(model.step(jnp.asarray(x0), jnp.asarray(c) - model.u_trim), sol.y[:, -1], atol=1e-8)
    # commands beyond the box act as the box (thrust cannot go below 0)
    big = jnp.array([-100.0, 100.0])
    np.testing.assert_allclose(model.commanded(big), [0.0, 10.0])
    np.testing.assert_array_equal(model.step(jnp.asarray(x0), big),
                                  model.step(jnp.asarray(x0), jnp.array([0.0, 10.0]) - model.u_trim))


def test_auto_sdc_reproduces_the_drift_and_the_input_jacobian():
    model, _ = _pvtol()
    rng = np.random.default_rng(1)
    h = 1e-6
    for _ in range(5):
        x = jnp.asarray(rng.normal(size=6))
        A, B = model.continuous_sdc(x)
        np.testing.assert_allclose(A @ (x - model.x_trim), model.field(x, model.u_trim), atol=1e-12)
        fd = np.stack([(model.field(x, model.u_trim + h * e) - model.field(x, model.u_trim - h * e)) / (2 * h)
                       for e in np.eye(2)], axis=1)
        np.testing.assert_allclose(B, fd, atol=1e-8)
        Phi, Gamma = model.sdc(x)
        ref = scipy.linalg.expm(np.block([[np.asarray(A), np.asarray(B)], [np.zeros((2, 8))]]) * model.dt)
        np.testing.assert_allclose(Phi, ref[:6, :6], atol=1e-12)
        np.testing.assert_allclose(Gamma, ref[:6, 6:], atol=1e-12)


def test_trim_is_found_by_root_finding():
    model, _ = _pvtol()
    np.testing.assert_allclose(model.u_trim, [G, 0.0], atol=1e-12)   # hover: thrust = g
    assert np.abs(np.asarray(model.field(model.x_trim, model.u_trim))).max() < 1e-12

    # x0 free: x1 = 0, x0 + x0^3 = c, x2 = c - 2 = 0 -> c = 2, x0 = 1
    def f(x, c):
        return jnp.stack([x[1], -x[0] - x[0] ** 3 + c[0], -x[2] + c[0] - 2.0])

    m, _ = make_plant(f, dt=0.1, u_limits=[5.0], n_x=3, trim_free=(0,))
    np.testing.assert_allclose(m.u_trim, [2.0], atol=1e-10)
    np.testing.assert_allclose(m.x_trim, [1.0, 0.0, 0.0], atol=1e-10)


def test_lagged_truth_and_a_generic_extension_agree_with_a_reference():
    tau = np.array([0.1, 0.05])
    model, truth = _pvtol(truth=actuator_lag(tau))
    assert isinstance(truth, LaggedTruth) and truth.n_state == 8 and truth.n_x == 6
    np.testing.assert_allclose(truth.s_trim, np.r_[np.zeros(6), G, 0.0])
    np.testing.assert_array_equal(truth.u_min, model.u_min)   # inherited, not forwarded

    def lag(s, c):
        return jnp.concatenate([pvtol(s[:6], s[6:]), (c - s[6:]) / jnp.asarray(tau)])

    _, ext = _pvtol(truth=TruthExtension(lag, 8))
    assert isinstance(ext, ExtendedTruth)
    np.testing.assert_allclose(ext.s_trim, truth.s_trim, atol=1e-10)   # root-found lag states = u_trim
    s0 = jnp.asarray(np.r_[0.1, 0.2, 0.1, 0.3, 0.0, -0.2, 8.0, 1.0])
    u = jnp.array([3.0, -1.0])
    c = np.asarray(truth.commanded(u))
    sol = solve_ivp(lambda t, s: np.asarray(lag(jnp.asarray(s), jnp.asarray(c))), (0, model.dt), np.asarray(s0),
                    rtol=1e-12, atol=1e-12)
    # h / tau = 0.5 with 2 sub-steps: RK4's local error on the fast lag is ~(h / tau)^5 / 120 ~ 3e-4;
    # with 16 sub-steps 8^4 times smaller (global 4th order)
    np.testing.assert_allclose(truth.step(s0, u), sol.y[:, -1], atol=2e-3)
    _, fine = _pvtol(substeps=16, truth=actuator_lag(tau))
    np.testing.assert_allclose(fine.step(s0, u), sol.y[:, -1], atol=1e-6)
    np.testing.assert_allclose(ext.step(s0, u), truth.step(s0, u), atol=1e-14)
    np.testing.assert_array_equal(truth.measure(s0), s0[:6])


class _Const(Controller):
    u: jax.Array

    def init(self, model, task, m0, key):
        return ()

    def act(self, model, task, state, obs, k):
        return self.u, state, {}


def test_a_thrust_held_at_its_lower_limit_counts_as_saturated():
    model, truth = _pvtol(truth=actuator_lag(0.1))
    spec = FlightSpec(truth=truth, model=model, controller=_Const(u=jnp.array([-50.0, 0.0])),
                      task=SetpointTask(x_ref=jnp.zeros(6)), weights=CostWeights.create(jnp.eye(6), jnp.eye(2)),
                      monitor=CrashMonitor(), n_steps=10)
    r = fly(spec, truth.s_trim)
    m = flight_metrics(r.records, r.final, spec)
    np.testing.assert_allclose(np.asarray(r.records.c[:, 0]), 0.0)
    assert m["saturation_fraction"] == 1.0


def test_construction_errors_are_clear():
    box = dict(dt=0.05, n_x=6, u_min=[0.0, -10.0], u_max=[3 * G, 10.0])
    with pytest.raises(ValueError, match=r"must return shape \(6,\)"):
        make_plant(lambda x, c: x[:5], **box)
    with pytest.raises(ValueError, match="non-finite"):
        make_plant(pvtol, dt=0.05, x_trim=[0, 0, np.nan, 0, 0, 0], u_min=[0.0, -1.0], u_max=[30.0, 1.0])
    with pytest.raises(ValueError, match="u_min < u_max"):
        make_plant(pvtol, dt=0.05, n_x=6, u_min=[0.0, 1.0], u_max=[30.0, -1.0])
    with pytest.raises(ValueError, match="not an equilibrium"):
        make_plant(pvtol, u_trim=[5.0, 0.0], **box)
    with pytest.raises(ValueError, match="outside the box"):
        make_plant(lambda x, c: x * 0.0, u_trim=[-1.0, 0.0], **box)
    with pytest.raises(ValueError, match=r"u_min must have shape \(1,\)"):
        make_plant(pvtol, dt=0.05, n_x=6, u_min=[0.0, -10.0], u_max=[30.0])
    with pytest.raises(ValueError, match="dt must be positive"):
        make_plant(pvtol, **{**box, "dt": 0.0})
    with pytest.raises(ValueError, match="measure"):
        make_plant(pvtol, truth=TruthExtension(lambda s, c: -s, 8, measure=lambda s: s[:5], s_trim=np.zeros(8)), **box)


def test_flight_spec_rejects_a_truth_that_does_not_measure_into_the_model():
    from mpnc_jax.systems.cartpole import cartpole_plant

    _, truth = _pvtol(truth=actuator_lag(0.1))
    cp = cartpole_plant()
    with pytest.raises(ValueError, match=r"measures a state of shape \(6,\).*n_state = 4"):
        FlightSpec(truth=truth, model=cp, controller=_Const(u=jnp.zeros(1)), task=SetpointTask(x_ref=jnp.zeros(4)),
                   weights=CostWeights.create(jnp.eye(4), jnp.eye(1)), monitor=CrashMonitor(), n_steps=5)
