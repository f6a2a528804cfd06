"""Peers and ablations: CasADi design model, python-control SDRE loop, shooting MPC.

References: ``design.drift6`` / ``design.sdc_A`` (the library's own 6DOF model,
itself tested against the 6DOF equations) for the CasADi symbolics; a plain RK4 of
``drift6 + B_r u`` for the CasADi discretization; mpnc_jax's SDREController flight
for the python-control loop (same DARE, independent solver); central finite
differences for the shooting gradient. The helicopter scenario (trim) is too slow
for this file's budget, so the loop and shooting tests fly a pendulum scenario
(:class:`mpnc_jax.scenario.Scenario`); the benchmark (``python -m benchmarks peers``)
runs the helicopter check.
"""
from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnc_jax.baselines.shooting import ShootingMPC
from mpnc_jax.control.feedback import SDREController, design_lq_gain
from mpnc_jax.control.sdre import SDRE
from mpnc_jax.flight import FlightSpec, fly
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.mpnc.jacobians import Exact, SDCJacobian
from mpnc_jax.mpnc.optim import Optimizer
from mpnc_jax.scenario import Scenario
from mpnc_jax.systems.base import SetpointTask
from mpnc_jax.systems.envelope import CrashMonitor
from mpnc_jax.systems.helicopter import design
from mpnc_jax.systems.helicopter.params import HelicopterParams
from mpnc_jax.systems.pendulum import Pendulum

# state scales for random helicopter states (controller order u w q theta v p phi r psi x y z)
X_SCALE = np.array([30.0, 8.0, 0.4, 0.5, 10.0, 0.4, 0.6, 0.4, 4.0, 200.0, 200.0, 200.0])


def _random_states(n, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 12)) * X_SCALE


# --------------------------------------------------------------------------- CasADi model


@pytest.fixture(scope="module")
def casadi_model():
    pytest.importorskip("casadi")
    from mpnc_jax.systems.helicopter import nmpc_casadi

    params = HelicopterParams()
    B_r = np.random.default_rng(3).normal(size=(12, 4)) * 2.0
    return params, B_r, nmpc_casadi


def test_casadi_drift_matches_drift6_and_sdc(casadi_model):
    params, _, nc = casadi_model
    f = nc.casadi_drift(params)
    for x in _random_states(20):
        got = np.asarray(f(x)).ravel()
        ref = np.asarray(design.drift6(params, jnp.asarray(x)))
        sdc = np.asarray(design.sdc_A(params, jnp.asarray(x)) @ jnp.asarray(x))
        scale = 1.0 + np.abs(ref)
        np.testing.assert_array_less(np.abs(got - ref) / scale, 1e-12)
        np.testing.assert_array_less(np.abs(got - sdc) / scale, 1e-12)


def test_casadi_dynamics_and_rk4(casadi_model):
    params, B_r, nc = casadi_model
    f = nc.casadi_dynamics(params, B_r)
    dt = 0.097
    F = nc.rk4_map(f, dt, substeps=2)
    rng = np.random.default_rng(4)

    def fj(x, u):
        return design.drift6(params, x) + jnp.asarray(B_r) @ u

    for x in _random_states(5, seed=1):
        u = rng.normal(size=4) * 0.05
        ref = np.asarray(fj(jnp.asarray(x), jnp.asarray(u)))
        np.testing.assert_allclose(np.asarray(f(x, u)).ravel(), ref, rtol=1e-12, atol=1e-10)
        # independent RK4 (2 substeps) of the JAX model
        y, h = jnp.asarray(x), dt / 2
        for _ in range(2):
            k1 = fj(y, u)
            k2 = fj(y + 0.5 * h * k1, u)
            k3 = fj(y + 0.5 * h * k2, u)
            k4 = fj(y + h * k3, u)
            y = y + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        np.testing.assert_allclose(np.asarray(F(x, u)).ravel(), np.asarray(y), rtol=1e-11, atol=1e-9)


def test_casadi_desired_state_matches_reference(casadi_model):
    """The NLP's symbolic eq. 14 equals mpnc_jax.systems.helicopter.path.desired_state."""
    import casadi as ca

    from mpnc_jax.systems.helicopter.path import desired_state

    _, _, nc = casadi_model
    X = ca.SX.sym("X", 12)
    T = ca.SX.sym("T", nc.TARGET_WIDTH)
    fn = ca.Function("xd", [X, T], [nc._desired(ca, X, T, 0.08, -0.035)])
    rng = np.random.default_rng(5)
    for x in _random_states(5, seed=2):
        tgt = np.concatenate([rng.normal(size=3) * 100, rng.normal(size=3) * 20, rng.normal(size=1)])
        ref = desired_state(jnp.asarray(x), (jnp.asarray(tgt[:3]), jnp.asarray(tgt[3:6]), jnp.asarray(tgt[6])),
                            (0.08, -0.035))
        np.testing.assert_allclose(np.asarray(fn(x, tgt)).ravel(), np.asarray(ref), rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- pendulum set-up


@pytest.fixture(scope="module")
def pendulum_sc():
    """A pendulum :class:`Scenario` (its own truth; LQ gain designed upright)."""
    p = Pendulum()
    w = CostWeights.create(jnp.diag(jnp.array([10.0, 1.0])), jnp.eye(1) * 0.1, jnp.eye(1) * 10.0)
    K = design_lq_gain(p, jnp.zeros(2), w.Q, w.R)
    return Scenario(name="pendulum", model=p, truth=p, task=SetpointTask(x_ref=jnp.zeros(2)), weights=w,
                    monitor=CrashMonitor(), s0=jnp.array([0.9, 0.0]), n_steps=100, lq_gain=K)


def test_python_control_loop_matches_sdre_controller(pendulum_sc):
    pytest.importorskip("control")
    from benchmarks.peers import python_control_sdre_flight

    sc = pendulum_sc
    spec = FlightSpec(truth=sc.truth, model=sc.model, controller=SDREController(sdre=SDRE(sc.weights.Q, sc.weights.R,
                      sc.lq_gain)), task=sc.task, weights=sc.weights, monitor=sc.monitor, n_steps=sc.n_steps)
    ref = fly(spec, sc.s0)
    out = python_control_sdre_flight(sc, reference=ref, n_compare=40, tol=1e-9)
    assert out["scored_steps"] == sc.n_steps and not out["crashed"]
    assert out["match_samples"] == 40
    # same DARE from the same states: agreement to rounding (unscaled rad, rad/s)
    assert out["match_ok"], out["match_max_scaled_dx"]
    np.testing.assert_allclose(out["u"], np.asarray(ref.records.u)[: sc.n_steps], atol=1e-8)
    np.testing.assert_allclose(out["cost"], float(np.sum(np.asarray(ref.records.cost))), rtol=1e-9)
    # and the regulated pendulum came close to upright (the flight did something)
    assert abs(out["x"][-1, 0]) < 0.05 < abs(out["x"][0, 0])


# --------------------------------------------------------------------------- shooting MPC


def _shooting(sc, strategy, epochs=12, horizon=20, update=4, lr=0.05):
    opt = Optimizer("delta_bar_delta", dict(learning_rate=lr, kappa=lr / 10, max_rate=10 * lr))
    return ShootingMPC.create(sc.weights, horizon=horizon, update=update, epochs=epochs, strategy=strategy,
                              optimizer=opt, fallback_K=sc.lq_gain)


def test_shooting_exact_gradient_matches_finite_differences(pendulum_sc):
    sc = pendulum_sc
    ctrl = _shooting(sc, Exact(), horizon=8)
    U = jnp.asarray(np.random.default_rng(0).normal(size=(8, 1)))
    J = lambda U: ctrl.horizon_cost(sc.plant, sc.task, U, sc.s0, 0)  # noqa: E731
    g = np.asarray(jax.jit(jax.grad(J))(U))
    Jj = jax.jit(J)
    h = 1e-6
    fd = np.zeros_like(g)
    for i in range(8):
        dU = jnp.zeros_like(U).at[i, 0].set(h)
        fd[i, 0] = (float(Jj(U + dU)) - float(Jj(U - dU))) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("strategy", [Exact(), SDCJacobian()], ids=["exact", "sdc"])
def test_shooting_reduces_horizon_cost(pendulum_sc, strategy):
    sc = pendulum_sc
    ctrl = _shooting(sc, strategy)
    U0 = jnp.zeros((ctrl.horizon, 1))
    U, Js, ok = jax.jit(ctrl.optimize)(sc.plant, sc.task, U0, sc.s0, 0)
    Js = np.asarray(Js)
    J_end = float(ctrl.horizon_cost(sc.plant, sc.task, U, sc.s0, 0))
    assert bool(np.all(np.asarray(ok)))
    assert J_end < 0.5 * Js[0], (Js, J_end)


def test_shooting_flies_through_fly_and_beats_doing_nothing(pendulum_sc):
    sc = pendulum_sc
    ctrl = _shooting(sc, SDCJacobian())
    spec = FlightSpec(truth=sc.truth, model=sc.model, controller=ctrl, task=sc.task, weights=sc.weights,
                      monitor=sc.monitor, n_steps=sc.n_steps)
    res = fly(spec, sc.s0, progress=False, jit_whole=False)
    assert res.update_seconds.shape == (spec.n_chunks,)
    cost = float(np.sum(np.asarray(res.records.cost)))
    # zero control from 0.9 rad: the inverted pendulum falls; accumulate its cost
    s, zero_cost = sc.s0, 0.0
    for _ in range(sc.n_steps):
        zero_cost += float(s @ sc.weights.Q @ s)
        s = sc.plant.step(s, jnp.zeros(1))
    assert cost < 0.2 * zero_cost, (cost, zero_cost)
    # warm start: updates after the first start from the shifted plan and end lower
    first = np.asarray(res.plan_info["train_cost_first"])
    last = np.asarray(res.plan_info["train_cost_last"])
    assert np.all(last[1:] <= first[1:] + 1e-9)
    assert abs(float(res.records.x[-1, 0])) < abs(float(sc.s0[0]))


def test_casadi_nmpc_solution_is_consistent(casadi_model):
    """NLP wiring: the returned plan obeys the RK4 model, its cost re-evaluated with
    mpnc_jax.systems.helicopter.path equals IPOPT's, bounds hold, and it beats zero control."""
    from mpnc_jax.systems.helicopter.path import desired_state, tracking_error

    params, B_r, nc = casadi_model
    N, dt = 10, 0.097
    lim = np.deg2rad([20.0, 20.0, 20.0, 45.0])
    plant = types.SimpleNamespace(params=params, B_r=B_r, dt=dt, u_trim=np.deg2rad([15.0, 0.0, 0.0, 40.0]),
                                  u_min=-lim, u_max=lim, trim_attitude=np.array([0.05, -0.03]))
    w = CostWeights.create(jnp.diag(jnp.asarray(1.0 / X_SCALE ** 2)), jnp.eye(4) * 10.0)
    P = np.diag(2.0 / X_SCALE ** 2)
    nmpc = nc.CasadiNMPC(plant, w, horizon=N, max_iter=200, max_cpu_time=30.0, tol=1e-10)
    x0 = np.zeros(12)
    x0[3], x0[6] = 0.05, -0.03
    T = np.zeros((N + 1, 7))
    T[:, 0] = 20.0 + np.arange(N + 1)  # target 20 ft ahead, moving north at ~10 ft/s
    T[:, 3] = 1.0 / dt
    T[:, 6] = 2 * np.pi + 0.1   # yaw 0.1 rad, one turn away: the solve unwraps it
    u0, info = nmpc.solve(x0, T, P)
    assert info["success"], info["status"]
    X, U = info["X"], info["U"]
    assert nmpc.model == "trim"   # the default: rotor force frozen at the trim force of trim_attitude
    F = nc.rk4_map(nc.casadi_dynamics(params, B_r, plant.trim_attitude), dt)
    for j in range(N):
        np.testing.assert_allclose(np.asarray(F(X[j], U[j])).ravel(), X[j + 1], atol=1e-7)
    assert np.all(np.abs(U + plant.u_trim) <= lim + 1e-8)
    np.testing.assert_allclose(u0, U[0])

    def cost(X, U):
        J = 0.0
        for j in range(N + 1):
            tgt = (jnp.asarray(T[j, :3]), jnp.asarray(T[j, 3:6]), jnp.asarray(T[j, 6]))
            e = np.asarray(tracking_error(jnp.asarray(X[j]), desired_state(jnp.asarray(X[j]), tgt, (0.05, -0.03))))
            J += e @ (P if j == N else np.asarray(w.Q)) @ e + (U[j] @ np.asarray(w.R) @ U[j] if j < N else 0.0)
        return J

    np.testing.assert_allclose(cost(X, U), info["cost"], rtol=1e-6)
    Xz = [x0]
    for j in range(N):
        Xz.append(np.asarray(F(Xz[-1], np.zeros(4))).ravel())
    # the optimum beats the feasible zero-control plan (most of the 20 ft error cannot
    # be removed within 1 s, so the margin is small but well above the tolerance)
    assert info["cost"] < 0.99 * cost(np.stack(Xz), np.zeros((N, 4)))
    assert np.abs(U).max() > 1e-3   # it actually moved the controls


def test_casadi_nmpc_check_scenario_refuses_other_plants(pendulum_sc):
    """The NMPC models the helicopter only: any other scenario is refused by name, before casadi."""
    from mpnc_jax.systems.helicopter import nmpc_casadi

    with pytest.raises(ValueError, match="helicopter"):
        nmpc_casadi.check_scenario(pendulum_sc)


# --------------------------------------------------------------------------- consistent NMPC model (issue 13)

THETA_T, PHI_T = np.deg2rad(4.49), np.deg2rad(-2.18)   # the helicopter's hover-trim attitude


def _nmpc_plant(params, B_r, trim_attitude=(THETA_T, PHI_T)):
    lim = np.deg2rad([20.0, 20.0, 20.0, 45.0])
    return types.SimpleNamespace(params=params, B_r=B_r, dt=0.097, u_trim=np.deg2rad([15.0, 0.0, 0.0, 40.0]),
                                 u_min=-lim, u_max=lim, trim_attitude=np.asarray(trim_attitude))


def test_trim_model_is_drift6_plus_the_trim_force(casadi_model):
    """Independent reference: drift6 (level balance) plus the constant specific-force difference
    g (sin th_t, -cos th_t sin ph_t, 1 - cos th_t cos ph_t) on the u, v, w rows, written here."""
    params, _, nc = casadi_model
    f = nc.casadi_drift(params, (THETA_T, PHI_T))
    g = float(params.g)
    delta = np.zeros(12)
    delta[design.IU] = g * np.sin(THETA_T)
    delta[design.IV] = -g * np.cos(THETA_T) * np.sin(PHI_T)
    delta[design.IW] = g * (1.0 - np.cos(THETA_T) * np.cos(PHI_T))
    for x in _random_states(10, seed=7):
        ref = np.asarray(design.drift6(params, jnp.asarray(x))) + delta
        np.testing.assert_allclose(np.asarray(f(x)).ravel(), ref, rtol=1e-12, atol=1e-10)


def test_nmpc_model_has_the_trim_as_equilibrium(casadi_model):
    """At x_trim, u = 0 the consistent model predicts no acceleration; the level model predicts
    -g sin th_t forward and g cos th_t sin ph_t lateral (about -2.5 and -1.2 ft/s^2: issue 13)."""
    params, B_r, nc = casadi_model
    plant = _nmpc_plant(params, B_r)
    trim_m = nc.CasadiNMPC(plant, CostWeights.create(jnp.eye(12), jnp.eye(4)), horizon=3)
    xt = trim_m.x_trim
    assert xt[design.ITHETA] == THETA_T and xt[design.IPHI] == PHI_T
    assert np.max(np.abs(trim_m.derivative(xt))) < 1e-9
    assert np.max(np.abs(trim_m.predict(xt, np.zeros(4)) - xt)) < 1e-9
    level = nc.CasadiNMPC(plant, CostWeights.create(jnp.eye(12), jnp.eye(4)), horizon=3, model="level")
    xd = level.derivative(xt)
    g = float(params.g)
    np.testing.assert_allclose(xd[design.IU], -g * np.sin(THETA_T), rtol=1e-12)
    np.testing.assert_allclose(xd[design.IV], g * np.cos(THETA_T) * np.sin(PHI_T), rtol=1e-12)
    assert xd[design.IU] < -2.4 and xd[design.IV] < -1.1


def _hover_solve(nmpc, x0, N):
    """Solve holding hover at the origin, heading 0, from ``x0``; terminal weight 10 Q."""
    return nmpc.solve(x0, np.zeros((N + 1, 7)), np.diag(10.0 / X_SCALE ** 2))


def test_nmpc_at_exact_trim_commands_no_deviation(casadi_model):
    """Zero error at the trim: the consistent NMPC commands ~0; the level model does not
    (so this test can fail: the former model commands degrees of cyclic)."""
    params, B_r, nc = casadi_model
    plant = _nmpc_plant(params, B_r)
    w = CostWeights.create(jnp.diag(jnp.asarray(1.0 / X_SCALE ** 2)), jnp.eye(4) * 10.0)
    N = 8
    for model, expect_zero in (("trim", True), ("level", False)):
        nmpc = nc.CasadiNMPC(plant, w, horizon=N, model=model, max_iter=200, max_cpu_time=30.0, tol=1e-10)
        u0, info = _hover_solve(nmpc, nmpc.x_trim, N)
        assert info["success"], info["status"]
        if expect_zero:
            assert np.max(np.abs(info["U"])) < 1e-7, info["U"]
            assert np.max(np.abs(info["X"] - nmpc.x_trim)) < 1e-7
            assert info["cost"] < 1e-12
        else:
            assert np.max(np.abs(u0)) > np.deg2rad(0.1), np.rad2deg(u0)


def test_nmpc_correction_enters_the_model(casadi_model):
    """The affine correction c + Dx (x - x_lin) + Du (u - u_lin): the NLP's one-step map equals an
    independent JAX RK4 of drift + B_r u + correction."""
    params, B_r, nc = casadi_model
    plant = _nmpc_plant(params, B_r)
    nmpc = nc.CasadiNMPC(plant, CostWeights.create(jnp.eye(12), jnp.eye(4)), horizon=3)
    rng = np.random.default_rng(11)
    c, Dx, Du = rng.normal(size=12), rng.normal(size=(12, 12)) * 0.1, rng.normal(size=(12, 4))
    xl, ul = _random_states(1, seed=9)[0] * 0.1, rng.normal(size=4) * 0.01
    a_r = jnp.asarray(nc.trim_specific_force(params, (THETA_T, PHI_T)) - nc.trim_specific_force(params, (0, 0)))
    delta = jnp.zeros(12).at[design.IU].set(a_r[0]).at[design.IV].set(a_r[1]).at[design.IW].set(a_r[2])

    def fj(x, u):
        return (design.drift6(params, x) + delta + jnp.asarray(B_r) @ u + c + Dx @ (x - xl) + Du @ (u - ul))

    x, u = jnp.asarray(xl + 0.05 * rng.normal(size=12)), jnp.asarray(ul + 0.01 * rng.normal(size=4))
    h = 0.097
    k1 = fj(x, u)
    k2 = fj(x + 0.5 * h * k1, u)
    k3 = fj(x + 0.5 * h * k2, u)
    k4 = fj(x + h * k3, u)
    ref = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    got = nmpc.predict(np.asarray(x), np.asarray(u), (c, Dx, Du, xl, ul))
    np.testing.assert_allclose(got, np.asarray(ref), rtol=1e-11, atol=1e-9)
    # the Jacobians the truth-linearization variant uses: central differences of the model
    f0, A, B = nmpc.jacobians(np.asarray(x), np.asarray(u))
    np.testing.assert_allclose(B, B_r, rtol=1e-12, atol=1e-12)
    e = 1e-6
    fd = np.stack([(nmpc.derivative(np.asarray(x) + e * d, np.asarray(u)) - nmpc.derivative(np.asarray(x) - e * d,
                    np.asarray(u))) / (2 * e) for d in np.eye(12)], axis=1)
    np.testing.assert_allclose(A, fd, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="correction shapes"):
        nmpc.predict(np.asarray(x), np.asarray(u), (c, Dx, Du[:, :3], xl, ul))
    with pytest.raises(ValueError, match="model must be one of"):
        nc.CasadiNMPC(plant, CostWeights.create(jnp.eye(12), jnp.eye(4)), horizon=3, model="trimmed")


def test_nmpc_dual_warm_start_shifts_the_multipliers_and_saves_iterations(casadi_model):
    """Receding horizon on a time-invariant hover problem: after one solve, the next from the
    plan's second node with the shifted primal + dual warm start needs no more IPOPT iterations
    than the primal-only warm start, and both reach the same optimum."""
    params, B_r, nc = casadi_model
    plant = _nmpc_plant(params, B_r)
    w = CostWeights.create(jnp.diag(jnp.asarray(1.0 / X_SCALE ** 2)), jnp.eye(4) * 10.0)
    N = 10
    x0 = np.zeros(12)
    x0[design.ITHETA], x0[design.IPHI] = THETA_T, PHI_T
    x0[design.IX], x0[design.IU] = 6.0, 2.0
    out = {}
    for dual in (True, False):
        nmpc = nc.CasadiNMPC(plant, w, horizon=N, max_iter=200, max_cpu_time=30.0, tol=1e-8, warm_start_dual=dual)
        _, info1 = _hover_solve(nmpc, x0, N)
        assert info1["success"]
        assert nmpc._lam_g.shape == (12 * (N + 1),) and nmpc._lam_x.shape == (12 * (N + 1) + 4 * N,)
        _, info2 = _hover_solve(nmpc, info1["X"][1], N)
        assert info2["success"], info2["status"]
        out[dual] = info2
    assert out[True]["iterations"] <= out[False]["iterations"], (out[True]["iterations"], out[False]["iterations"])
    np.testing.assert_allclose(out[True]["cost"], out[False]["cost"], rtol=1e-5)
    np.testing.assert_allclose(out[True]["U"], out[False]["U"], atol=1e-5)


def test_truth_quasi_steady_matches_settled_fast_states(params, hover):
    """The truth-linearization variant's ``f``: at a truth state whose rotor/inflow/servo states are
    off their equilibrium, ``f_s - A_sf A_ff^-1 f_f`` equals (to second order in the offset) the
    slow derivative after the fast states are settled by Newton with the slow ones held
    (independent reference); at the hover trim it is ~0, and the trim attitude matches the
    NMPC's trim force (the model's equilibrium is the truth plant's)."""
    from benchmarks.peers import truth_quasi_steady
    from mpnc_jax.systems.helicopter import truth
    from mpnc_jax.systems.helicopter.linearize import deriv_and_jacobians, fast_indices

    tq = truth_quasi_steady(params)
    f0, A0, B0 = (np.asarray(a) for a in tq(hover.s, hover.c))
    assert np.max(np.abs(f0)) < 1e-6
    fast = np.asarray(fast_indices(params))
    deriv = jax.jit(lambda s: truth.deriv(params, s, hover.c))
    rng = np.random.default_rng(12)
    d_slow = rng.normal(size=6) * np.array([1.0, 0.5, 0.5, 0.02, 0.02, 0.02])
    d_fast = rng.normal(size=fast.size) * 1e-3

    def errors(scale):
        s = np.asarray(hover.s).copy()
        s[:6] += scale * d_slow
        s[fast] += scale * d_fast
        f = np.asarray(tq(jnp.asarray(s), hover.c)[0])
        settled = s.copy()
        for _ in range(8):   # Newton on the fast rows, slow states held
            _, J, _ = deriv_and_jacobians(params, jnp.asarray(settled), hover.c)
            settled[fast] -= np.linalg.solve(np.asarray(J)[np.ix_(fast, fast)], np.asarray(deriv(settled))[fast])
        assert np.max(np.abs(np.asarray(deriv(settled))[fast])) < 1e-9
        ref = np.asarray(deriv(settled))[design.TRUTH_TO_CONTROLLER]
        raw = np.asarray(deriv(s))[design.TRUTH_TO_CONTROLLER]
        return np.max(np.abs(f - ref)), np.max(np.abs(raw - ref))

    e1, raw1 = errors(1.0)
    e4, raw4 = errors(0.25)
    # the residualized estimate is exact to first order: its error falls as the square of the offset
    assert e4 < e1 / 8.0, (e1, e4)
    # and it beats the raw (un-residualized) slow derivative by far (so the test can fail)
    assert e4 < 0.05 * raw4, (e4, raw4)
    # the trim attitude of the truth is the one the NMPC's trim force balances
    pytest.importorskip("casadi")
    from mpnc_jax.systems.helicopter import nmpc_casadi as nc

    drift = nc.casadi_drift(params, (float(hover.s[7]), float(hover.s[6])))
    x_trim = np.asarray(hover.s)[design.TRUTH_TO_CONTROLLER]
    assert np.max(np.abs(np.asarray(drift(x_trim)).ravel())) < 1e-9
