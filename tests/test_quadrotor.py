"""Quadrotor (Crazyflie 2.0): parameters, truth and design models, task, SDRE = LQR at hover,
MPNC Jacobian levels, short closed-loop flights.

References: the published coefficients and hover physics (``Omega_h = sqrt(m g / 4 k_F)``),
numpy cross products for the mixer, the truth model's own derivative for the design model,
scipy's ``expm`` / ``solve_discrete_are`` for the discrete pair and the hover LQR, central
finite differences for the exact MPNC gradient and for the path's velocity/acceleration.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from fd import check_directional
import pytest
import scipy.linalg as sl
from jax.flatten_util import ravel_pytree

from mpnc_jax.control.feedback import design_lq_gain
from mpnc_jax.control.lqr import dlqr
from mpnc_jax.control.sdre import SDRE, sdre_gain
from mpnc_jax.mpnc.jacobians import Exact, FrozenPhi, FrozenPhiK, ReuseOverlap, SDCJacobian, init_cache, record_cache
from mpnc_jax.mpnc.policy import Policy
from mpnc_jax.mpnc.rollout import rollout
from mpnc_jax.mpnc.train import MPNCConfig
from mpnc_jax.systems.envelope import CRASH_ATTITUDE, CRASH_ENVELOPE, CRASH_GROUND, CRASH_NONFINITE, CRASH_TRACKING
from mpnc_jax.systems.quadrotor import design, truth
from mpnc_jax.systems.quadrotor.params import RPM_TO_RADS, QuadrotorParams
from mpnc_jax.systems.quadrotor.path import flat_attitude
from mpnc_jax import registry
from mpnc_jax.scenario import flight_spec, make_controller
from mpnc_jax.systems.quadrotor.path import DEFAULT_SPEED, figure_eight, n_samples
from mpnc_jax.systems.quadrotor.plant import QuadrotorTruth, hover_plant
from mpnc_jax.systems.quadrotor.scenario import (
    U_MAX, Z_SCALE, quadrotor_features, quadrotor_optimizer, quadrotor_scenario,
)


@pytest.fixture(scope="module")
def sc():
    return quadrotor_scenario()


def _random_states(n, seed=0, v=1.0):
    """Controller states: positions, velocities (scale v), angles up to ~50 deg, rates."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 12)) * np.r_[1, 1, 1, v, v, v, 0.4, 0.4, 2.0, 3, 3, 3]
    return np.clip(X, -np.r_[9, 9, 9, 9, 9, 9, 0.9, 0.9, 9, 9, 9, 9], np.r_[9, 9, 9, 9, 9, 9, 0.9, 0.9, 9, 9, 9, 9])


@jax.jit
def _sim_jit(pl, s, u, n):
    return jax.lax.fori_loop(0, n, lambda i, s: pl.step(s, u), s)


def _simulate(pl, s, u, n):
    """``n`` truth steps with the control deviation ``u`` held (one compiled program)."""
    return _sim_jit(pl, s, jnp.asarray(u, s.dtype), jnp.int32(n))


# --------------------------------------------------------------------------- parameters, mixer


def test_published_coefficients_and_hover_rotor_speed():
    p = QuadrotorParams()
    # Förster's rpm fits converted to rad/s: C_T = 3.1582e-10 N/rpm^2, C_D = 7.9379e-12 N m/rpm^2
    np.testing.assert_allclose(float(p.k_f), 3.1582e-10 * (60 / (2 * math.pi)) ** 2, rtol=1e-12)
    np.testing.assert_allclose(float(p.k_m), 7.9379e-12 * (60 / (2 * math.pi)) ** 2, rtol=1e-12)
    om_h = math.sqrt(0.027 * 9.81 / (4 * float(p.k_f)))
    np.testing.assert_allclose(float(p.omega_hover), om_h, rtol=1e-12)
    # hover at ~14.5k rpm, max thrust 0.1597 N per rotor (PWM fit at full scale), thrust/weight 2.4
    assert 14000 < om_h / RPM_TO_RADS < 15000
    np.testing.assert_allclose(float(p.f_max), 0.15971, rtol=1e-4)
    assert 2.0 < 4 * float(p.f_max) / float(p.weight) < 3.0
    J = np.asarray(p.inertia)
    np.testing.assert_allclose(J, J.T)
    assert np.all(np.linalg.eigvalsh(J) > 0)


def test_mixer_matches_cross_products_and_inverts():
    p = QuadrotorParams()
    a = 0.046 / math.sqrt(2)
    pos = np.array([[a, a, 0], [-a, a, 0], [-a, -a, 0], [a, -a, 0]])    # FR, RR, RL, FL (FRD)
    spin = np.array([1, -1, 1, -1])                                      # +1 CCW from above
    rng = np.random.default_rng(0)
    for _ in range(3):
        f = rng.uniform(0.0, 0.15, 4)
        tau = sum(np.cross(pos[i], [0, 0, -f[i]]) for i in range(4))
        tau = tau + np.array([0, 0, float(p.yaw_arm) * np.sum(spin * f)])
        ref = np.concatenate([[f.sum()], tau])
        w = np.asarray(truth.wrench_from_thrusts(p, jnp.asarray(f)))
        np.testing.assert_allclose(w, ref, rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(np.asarray(truth.thrusts_from_wrench(p, jnp.asarray(w))), f, rtol=1e-12, atol=1e-18)


def test_rotation_and_euler_rates_against_independent_references():
    """R_nb against scipy's intrinsic z-y'-x'' rotation; W from R' = R [w]x by central differences."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(5)
    h = 1e-6
    for _ in range(4):
        phi, theta, psi = rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2), rng.uniform(-3, 3)
        R = np.asarray(truth.rotation_body_to_ned(phi, theta, psi))
        np.testing.assert_allclose(R, Rotation.from_euler("ZYX", [psi, theta, phi]).as_matrix(), atol=1e-14)
        w = rng.normal(size=3)
        deta = np.asarray(truth.euler_rate_matrix(phi, theta)) @ w
        Rp = np.asarray(truth.rotation_body_to_ned(*(np.array([phi, theta, psi]) + h * deta)))
        Rm = np.asarray(truth.rotation_body_to_ned(*(np.array([phi, theta, psi]) - h * deta)))
        skew = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        np.testing.assert_allclose((Rp - Rm) / (2 * h), R @ skew, atol=1e-8)


def test_rotor_command_clips_with_finite_derivatives():
    p = QuadrotorParams()
    c_low = jnp.array([-1.0, 0.0, 0.0, 0.0])
    c_high = jnp.array([5.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(truth.rotor_command(p, c_low)), 0.0)
    np.testing.assert_allclose(np.asarray(truth.rotor_command(p, c_high)), float(p.omega_max), rtol=1e-15)
    for c in (c_low, c_high, jnp.array([0.3, 0.02, 0.0, 0.0])):   # the last: two rotors at 0
        Jc = np.asarray(jax.jacfwd(lambda c: truth.rotor_command(p, c))(c))
        assert np.all(np.isfinite(Jc))


def test_limits_box(sc):
    pl = sc.plant
    p = pl.params
    np.testing.assert_allclose(np.asarray(pl.u_trim), [float(p.weight), 0, 0, 0])
    assert float(pl.u_min[0]) == 0.0
    np.testing.assert_allclose(float(pl.u_max[0]), 4 * float(p.f_max))
    np.testing.assert_allclose(np.asarray(pl.u_min[1:]), -np.asarray(pl.u_max[1:]))
    # at the torque limits about each axis (hover thrust) some rotor reaches 0 and none exceeds f_max
    for i in range(1, 4):
        c = pl.u_trim.at[i].set(pl.u_max[i])
        f = np.asarray(truth.thrusts_from_wrench(p, c))
        np.testing.assert_allclose(f.min(), 0.0, atol=1e-15)
        assert f.max() <= float(p.f_max)


# --------------------------------------------------------------------------- equilibria, SDC


@pytest.mark.parametrize("pos,psi", [((0.0, 0.0, -1.0), 0.0), ((3.0, -2.0, -5.0), 2.5)])
def test_hover_is_an_equilibrium_of_truth_and_design(sc, pos, psi):
    pl = sc.plant
    s = pl.initial_state(pos, psi)
    np.testing.assert_allclose(np.asarray(s[12:]), float(pl.params.omega_hover))
    d = np.asarray(truth.deriv(pl.params, s, truth.rotor_command(pl.params, pl.u_trim)))
    assert np.max(np.abs(d)) < 1e-12
    s1 = _simulate(pl, s, jnp.zeros(4), 25)
    np.testing.assert_allclose(np.asarray(s1), np.asarray(s), atol=1e-12)
    x = pl.observe(s)
    np.testing.assert_allclose(np.asarray(design.drift(pl.params, x)), 0.0, atol=1e-15)
    A, B = pl.continuous_sdc(x)
    np.testing.assert_allclose(np.asarray(A @ x), 0.0, atol=1e-15)


def test_params_vmap_over_perturbed_masses(sc):
    """Parameters are leaves: a batch of masses, each hovering at its own sqrt(m g / 4 k_F)."""
    p = sc.plant.params
    masses = jnp.array([0.022, 0.027, 0.033])
    batch = jax.vmap(lambda m: p.replace(mass=m))(masses)

    def hover_residual(q):
        s = truth.hover_state(q, (0.0, 0.0, -1.0))
        c = jnp.stack([q.weight, 0.0, 0.0, 0.0])
        return q.omega_hover, jnp.max(jnp.abs(truth.deriv(q, s, truth.rotor_command(q, c))))

    om, res = jax.vmap(hover_residual)(batch)
    np.testing.assert_allclose(np.asarray(om), np.sqrt(np.asarray(masses) * 9.81 / (4 * float(p.k_f))), rtol=1e-12)
    assert np.all(np.asarray(res) < 1e-12)


def test_sdc_factorization_is_exact_at_random_states(sc):
    p = sc.plant.params
    for x in _random_states(8):
        A, B = design.continuous_sdc(p, jnp.asarray(x))
        f = np.asarray(design.drift(p, jnp.asarray(x)))
        np.testing.assert_allclose(np.asarray(A @ jnp.asarray(x)), f, rtol=1e-12, atol=1e-12 * np.abs(f).max())


def test_design_drift_equals_truth_with_rotors_at_hover(sc):
    """Independent form of the same physics: the truth derivative with all rotors at hover speed."""
    pl = sc.plant
    om_h = pl.params.omega_hover
    for x in _random_states(6, seed=1):
        s = jnp.concatenate([jnp.asarray(x), jnp.full((4,), om_h)])
        d = np.asarray(truth.deriv(pl.params, s, jnp.full((4,), om_h)))
        f = np.asarray(design.drift(pl.params, jnp.asarray(x)))
        np.testing.assert_allclose(d[:12], f, rtol=1e-11, atol=1e-12 * np.abs(f).max())
        np.testing.assert_allclose(d[12:], 0.0, atol=1e-9)


def test_design_input_matrix_is_truth_quasi_steady_response_at_rest(sc):
    """B(x) = d(rigid-body derivative)/dc with the rotors at the speeds c commands (no lag), v = 0."""
    pl = sc.plant
    p = pl.params
    for x in _random_states(4, seed=2, v=0.0):
        x = jnp.asarray(x)

        def rigid(c):
            om = truth.rotor_command(p, c)
            return truth.deriv(p, jnp.concatenate([x, om]), om)[:12]

        Jc = np.asarray(jax.jacfwd(rigid)(pl.u_trim))
        _, B = design.continuous_sdc(p, x)
        np.testing.assert_allclose(Jc, np.asarray(B), rtol=1e-10, atol=1e-12 * np.abs(Jc).max())


def test_discrete_pair_matches_scipy_zoh(sc):
    pl = sc.plant
    x = jnp.asarray(_random_states(1, seed=3)[0])
    A, B = (np.asarray(M) for M in pl.continuous_sdc(x))
    M = sl.expm(np.block([[A, B], [np.zeros((4, 16))]]) * pl.dt)
    Phi, Gamma = pl.sdc(x)
    np.testing.assert_allclose(np.asarray(Phi), M[:12, :12], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.asarray(Gamma), M[:12, 12:], rtol=1e-12, atol=1e-14)


def test_sdre_equals_lqr_on_the_hover_linearization(sc):
    """At hover the SDC pair is the Jacobian: SDRE gain == dlqr == scipy's DARE gain."""
    pl, W = sc.plant, sc.weights
    Q, R = np.asarray(W.Q), np.asarray(W.R)
    x0 = jnp.zeros(12)
    Jx = np.asarray(jax.jacfwd(lambda x: design.vector_field(pl.params, x, jnp.zeros(4)))(x0))
    Ju = np.asarray(jax.jacfwd(lambda u: design.vector_field(pl.params, x0, u))(jnp.zeros(4)))
    M = sl.expm(np.block([[Jx, Ju], [np.zeros((4, 16))]]) * pl.dt)
    Phi, Gamma = M[:12, :12], M[:12, 12:]
    P = sl.solve_discrete_are(Phi, Gamma, Q, R)
    K_ref = np.linalg.solve(R + Gamma.T @ P @ Gamma, Gamma.T @ P @ Phi)
    K_lq, _, _ = dlqr(Phi, Gamma, Q, R)
    gain = jax.jit(lambda x: sdre_gain(pl.sdc, x, Q, R))
    g0 = gain(x0)
    assert bool(g0.ok)
    scale = np.abs(K_ref).max(axis=1, keepdims=True)        # per control row (N vs N m)
    np.testing.assert_allclose(np.asarray(K_lq) / scale, K_ref / scale, atol=1e-9)
    np.testing.assert_allclose(np.asarray(g0.K) / scale, K_ref / scale, atol=1e-9)
    np.testing.assert_allclose(np.asarray(g0.P), P, rtol=1e-8, atol=1e-8 * np.abs(P).max())
    # translation invariance: hovering elsewhere is the same design point
    g1 = gain(jnp.zeros(12).at[0:3].set(jnp.array([2.0, -1.0, -3.0])))
    np.testing.assert_allclose(np.asarray(g1.K) / scale, K_ref / scale, atol=1e-9)
    # continuity: a state 1e-6 off hover changes the gain by O(1e-6)
    dx = jnp.asarray(_random_states(1, seed=4)[0]) * 1e-6
    g2 = gain(dx)
    assert np.max(np.abs(np.asarray(g2.K) - K_ref) / scale) < 1e-4
    # the scenario's hover LQ gain is this gain (designed at x0 = hover, heading 0 at the start)
    np.testing.assert_allclose(np.asarray(sc.lq_gain) / scale, K_ref / scale, atol=1e-9)
    # heading equivariance (x/y weights and drag equal): hovering at heading psi the SDRE gain is
    # the heading-0 gain seen through the rotated inertial frame, K(psi) = K(0) T(psi)'
    for psi in (0.7, 1.5, -2.8):
        c, s_ = math.cos(psi), math.sin(psi)
        Rz = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
        T = sl.block_diag(Rz, Rz, np.eye(6))
        gp = gain(jnp.zeros(12).at[8].set(psi))
        assert bool(gp.ok)
        np.testing.assert_allclose(np.asarray(gp.K) / scale, K_ref @ T.T / scale, atol=1e-9)


# --------------------------------------------------------------------------- signs


def _respond(pl, u, n=10):
    return np.asarray(_simulate(pl, pl.initial_state((0.0, 0.0, -1.0)), u, n))


def test_sign_conventions(sc):
    pl = sc.plant
    m = float(pl.params.mass)
    t = 10 * pl.dt
    dT = 0.02
    s = _respond(pl, jnp.array([dT, 0, 0, 0]))
    # up is -z; the lagged rotors deliver at most the commanded thrust
    assert s[5] < 0 and -s[5] <= dT / m * t
    assert s[2] < -1.0
    s = _respond(pl, jnp.array([0, 1e-4, 0, 0]))
    assert s[9] > 0 and s[6] > 0          # +tau_x: roll rate and roll right (right side down)
    s = _respond(pl, jnp.array([0, 1e-4, 0, 0]), n=30)
    assert s[4] > 0                       # rolled right, it accelerates to the right (east at psi = 0)
    s = _respond(pl, jnp.array([0, 0, 1e-4, 0]), n=30)
    assert s[10] > 0 and s[7] > 0 and s[3] < 0   # +tau_y: nose up, then backwards (south)
    s = _respond(pl, jnp.array([0, 0, 0, 1e-4]))
    assert s[11] > 0 and s[8] > 0         # +tau_z: yaw rate and heading to the right


# --------------------------------------------------------------------------- task, monitor


def test_path_derivatives_flatness_and_yaw_wrap(sc):
    task = sc.task
    path = task.path
    x0 = task.desired_at(0.0)
    np.testing.assert_allclose(np.asarray(x0[0:3]), np.asarray(path.start))
    np.testing.assert_allclose(np.asarray(x0[3:6]), 0.0, atol=1e-15)
    h = 1e-5
    for t in (0.7, 2.5, 4.1, 6.3, 6.9):
        pos_p, vel_p, _, psi_p, _ = path.target(t + h)
        pos_m, vel_m, _, psi_m, _ = path.target(t - h)
        _, vel, acc, psi, dpsi = path.target(t)
        np.testing.assert_allclose(np.asarray(vel), np.asarray((pos_p - pos_m) / (2 * h)), rtol=1e-7, atol=1e-8)
        np.testing.assert_allclose(np.asarray(acc), np.asarray((vel_p - vel_m) / (2 * h)), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(float(dpsi), float((psi_p - psi_m) / (2 * h)), rtol=1e-7, atol=1e-8)
        # flat attitude: thrust along -z_b of magnitude m|g e3 - a| produces acc
        phi, theta = flat_attitude(acc, psi, path.g)
        Rm = np.asarray(truth.rotation_body_to_ned(phi, theta, psi))
        thrust_acc = np.linalg.norm(np.array([0, 0, 9.81]) - np.asarray(acc))
        np.testing.assert_allclose(-thrust_acc * Rm[:, 2] + np.array([0, 0, 9.81]), np.asarray(acc), atol=1e-12)
    # end: back at the start, 1 m higher (z down), at rest
    xe = task.desired_at(float(path.duration))
    np.testing.assert_allclose(np.asarray(xe[0:3]), np.asarray(path.start) + np.array([0, 0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(np.asarray(xe[3:6]), 0.0, atol=1e-12)
    # yaw error wraps
    x = jnp.zeros(12).at[8].set(math.pi - 0.1)
    e = task.error(x, jnp.zeros(12).at[8].set(-math.pi + 0.1))
    np.testing.assert_allclose(float(e[8]), -0.2, atol=1e-12)
    assert task.position_index == (0, 1, 2) and task.heading_index == 8


@pytest.mark.parametrize("case,code", [
    ("ground", CRASH_GROUND), ("attitude", CRASH_ATTITUDE), ("tracking", CRASH_TRACKING),
    ("speed", CRASH_ENVELOPE), ("rotor", CRASH_ENVELOPE), ("nan", CRASH_NONFINITE), ("fine", 0)])
def test_crash_monitor_codes(sc, case, code):
    s = sc.s0
    e = jnp.zeros(12)
    if case == "ground":
        s = s.at[2].set(0.05)                    # z down: 5 cm below ground
    elif case == "attitude":
        s = s.at[7].set(math.radians(70))
    elif case == "tracking":
        e = e.at[1].set(1.5)
    elif case == "speed":
        s = s.at[3].set(5.0)
    elif case == "rotor":
        s = s.at[13].set(1.01 * float(sc.plant.params.omega_max))
    elif case == "nan":
        s = s.at[14].set(jnp.nan)
    assert int(sc.monitor.check(s, sc.plant.observe(s), e)) == code


def test_features_shape_and_scale(sc):
    x = sc.plant.observe(sc.s0)
    z = quadrotor_features(x, jnp.zeros(12))
    assert z.shape == Z_SCALE.shape == (24,)
    np.testing.assert_allclose(np.asarray(z[12:]), 0.0)
    np.testing.assert_allclose(np.asarray(z[6:12]), [0, 0, 0, 1, 1, 1], atol=1e-15)
    with pytest.raises(ValueError):
        quadrotor_features(jnp.zeros(16), jnp.zeros(12))


# --------------------------------------------------------------------------- MPNC Jacobian levels

N = 5


@pytest.fixture(scope="module")
def lv(sc):
    """A horizon that starts 1.7 m off the path, banked and yawing, on a plant whose rotors top
    out at 1.15 x hover speed: commands exceed the limits and rotors clip (both exercised)."""
    task = sc.task
    pl = hover_plant(sc.plant.params.replace(omega_max=1.15 * sc.plant.params.omega_hover))
    s0 = sc.s0.at[0:3].add(jnp.array([1.2, -1.2, 0.2])).at[3:6].set(jnp.array([0.5, 0.3, -0.2]))
    s0 = s0.at[6:9].set(jnp.array([0.2, -0.15, 0.3])).at[9:12].set(jnp.array([0.5, -0.4, 0.3]))
    policy = Policy.create(4, 6, features=quadrotor_features, z_scale=jnp.asarray(Z_SCALE),
                           u_scale=jnp.asarray(U_MAX), init_scale=1.0)
    params = policy.init(jax.random.PRNGKey(3), 12)
    cfg = MPNCConfig(hidden=6, horizon=N, update=2, epochs=2, alpha=0.7)
    sdre = SDRE(sc.weights.Q, sc.weights.R, sc.lq_gain)
    return pl, task, policy, params, cfg, sdre, s0


@jax.jit
def _vg(pl, task, policy, params, s0, k0, weights, sdre, cfg, rule, cache):
    f = lambda p: rollout(pl, task, policy, p, s0, k0, weights, sdre, cfg, rule, cache)   # noqa: E731
    return jax.value_and_grad(f, has_aux=True)(params)


def _cg(sc, lv, rule, cache):
    pl, task, policy, params, cfg, sdre, s0 = lv
    (J, aux), g = _vg(pl, task, policy, params, s0, 40, sc.weights, sdre, cfg, rule, cache)
    return J, aux, ravel_pytree(g)[0]


def test_mpnc_exact_gradient_matches_central_differences(sc, lv):
    pl, task, policy, params, cfg, sdre, s0 = lv
    empty = init_cache(12, 4, N)
    J, aux, g = _cg(sc, lv, Exact().first, empty)
    assert np.any(np.abs(np.asarray(jax.vmap(pl.u_over)(aux.u))) > 0), "saturation not exercised"
    om_cmd = np.asarray(jax.vmap(lambda u: truth.rotor_command(pl.params, pl.commanded(u)))(aux.u))
    assert np.any(om_cmd >= float(pl.params.omega_max)), "rotor clipping not exercised"
    flat, unravel = ravel_pytree(params)

    def f(w):
        return float(_vg(pl, task, policy, unravel(w), s0, 40, sc.weights, sdre, cfg, Exact().first, empty)[0][0])

    check_directional(f, flat, g, n_dirs=3, rtol=1e-6, atol=1e-9 * np.linalg.norm(np.asarray(g)))


@pytest.mark.parametrize("strategy", [FrozenPhi(), FrozenPhiK(), ReuseOverlap()], ids=["L2", "L3", "L4"])
def test_mpnc_levels_equal_level1_with_unchanged_cache(sc, lv, strategy):
    empty = init_cache(12, 4, N)
    J1, aux1, g1 = _cg(sc, lv, SDCJacobian().first, empty)
    Jf, _, gf = _cg(sc, lv, strategy.first, strategy.begin_horizon(empty, 40))
    np.testing.assert_allclose(float(Jf), float(J1), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(gf), np.asarray(g1), rtol=1e-10, atol=1e-12 * np.abs(g1).max())
    cache = record_cache(aux1.mats, aux1.P, 40)
    Jl, _, gl = _cg(sc, lv, strategy.later, cache)
    np.testing.assert_allclose(float(Jl), float(J1), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(gl), np.asarray(g1), rtol=1e-10, atol=1e-12 * np.abs(g1).max())


def test_mpnc_later_epochs_read_the_cache(sc, lv):
    """A perturbed cache changes the level-2/3 later-epoch gradient (so the equality above is not vacuous)."""
    empty = init_cache(12, 4, N)
    J1, aux1, g1 = _cg(sc, lv, SDCJacobian().first, empty)
    cache = record_cache(aux1.mats, aux1.P, 40)
    bad = cache.replace(Phi=cache.Phi * 1.05, K=cache.K * 0.5)
    for strategy, j_changes in ((FrozenPhi(), False), (FrozenPhiK(), True)):
        J, _, g = _cg(sc, lv, strategy.later, bad)
        assert np.linalg.norm(np.asarray(g - g1)) > 1e-3 * np.linalg.norm(np.asarray(g1))
        assert (abs(float(J - J1)) > 1e-6 * abs(float(J1))) == j_changes


# --------------------------------------------------------------------------- flights


def test_lq_and_sdre_fly_the_start_of_the_path(sc):
    from mpnc_jax.flight import flight_metrics, fly

    n = 150
    for name in ("lq", "lq-heading", "sdre"):
        spec = flight_spec(sc, make_controller(name, sc), n_steps=n)
        res = fly(spec, sc.s0)
        m = flight_metrics(res.records, res.final, spec)
        assert not m["crashed"], (name, m)
        assert m["scored_steps"] == n
        assert m["position_units"] == "m" and np.isfinite(m["rms_position_error"])
        c = np.asarray(res.records.c)
        assert np.all(c <= np.asarray(sc.plant.u_max) + 1e-15) and np.all(c[:, 1:] >= np.asarray(sc.plant.u_min)[1:] - 1e-15)
        assert np.all(c[:, 0] >= 0.0)     # the box's thrust side: commanded thrust never negative
        if name == "sdre":
            assert bool(np.all(np.asarray(res.records.info["sdre_ok"])))


def test_short_mpnc_flight_level3(sc):
    from mpnc_jax.flight import flight_metrics, fly

    ctrl = make_controller("mpnc", sc, level="3", hidden=8, horizon=10, update=5, epochs=3)
    spec = flight_spec(sc, ctrl, n_steps=60)
    res = fly(spec, sc.s0, jax.random.PRNGKey(0))
    m = flight_metrics(res.records, res.final, spec)
    assert not m["crashed"], m
    assert bool(np.all(np.asarray(res.plan_info["train_ok"])))
    # the network acts (its share of the control is not zero) and the flight stays finite
    assert np.max(np.abs(np.asarray(res.records.info["u_net"]))) > 0
    assert np.isfinite(m["cost"])


# --------------------------------------------------------------------------- new-API integration


def test_registered_system_builds_the_default_scenario(sc):
    """``--system quadrotor`` and ``--system mpnc_jax.systems.quadrotor.app:SYSTEM``."""
    system = registry.get("mpnc_jax.systems.quadrotor.app:SYSTEM")
    assert system.name == "quadrotor"
    assert set(system.controllers) == {"lq", "lq-heading", "sdre", "mpnc"}
    np.testing.assert_allclose(system.speed.default, DEFAULT_SPEED)
    np.testing.assert_allclose(DEFAULT_SPEED, float(sc.task.path.speed), rtol=1e-12)
    built = system.build()                      # the default speed is the default path
    assert built.name == "quadrotor" and built.n_steps == sc.n_steps == 450
    for a, b in zip(jax.tree.leaves(built.task), jax.tree.leaves(sc.task)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(built.s0), np.asarray(sc.s0))
    with pytest.raises(ValueError, match="speed must lie"):
        system.build(system.speed.max * 1.01)
    assert registry.get("quadrotor") is system and "quadrotor" in registry.names()   # built in


def test_speed_parameter_scales_time_not_geometry():
    base = figure_eight()
    fast = figure_eight(speed=2.0 * DEFAULT_SPEED)
    np.testing.assert_allclose(float(fast.speed), 2.0 * DEFAULT_SPEED, rtol=1e-12)
    np.testing.assert_allclose([float(fast.period), float(fast.ramp)], [2.5, 1.0], rtol=1e-12)
    same = figure_eight(speed=DEFAULT_SPEED)
    np.testing.assert_allclose([float(same.period), float(same.ramp)], [5.0, 2.0], rtol=1e-14)
    assert n_samples(same, 0.02) == n_samples(base, 0.02) == 450
    for t in (0.3, 1.1, 2.0, 3.2):
        p_f, v_f, a_f, psi_f, dpsi_f = fast.target(t)
        p_b, v_b, a_b, psi_b, dpsi_b = base.target(2.0 * t)
        np.testing.assert_allclose(np.asarray(p_f), np.asarray(p_b), atol=1e-12)
        np.testing.assert_allclose(np.asarray(v_f), 2.0 * np.asarray(v_b), atol=1e-12)
        np.testing.assert_allclose(np.asarray(a_f), 4.0 * np.asarray(a_b), atol=1e-11)
        np.testing.assert_allclose(float(dpsi_f), 2.0 * float(dpsi_b), atol=1e-12)
    # crossing-point speed is the cruise speed at sigma = pi (the climb's slope adds 0.6 %)
    vmax = max(float(jnp.linalg.norm(base.target(t)[1])) for t in np.linspace(0, float(base.duration), 901))
    assert DEFAULT_SPEED < vmax < 1.01 * DEFAULT_SPEED
    wp = np.asarray(base.waypoints)
    np.testing.assert_allclose(wp[0], np.asarray(base.start), atol=1e-15)
    np.testing.assert_allclose(wp[-1], np.asarray(base.start) + [0, 0, -1.0], atol=1e-12)


def test_truth_plant_keeps_the_model_trim_and_box(sc):
    """A heavier truth vehicle (TruthOf) is flown with the model's hover thrust: it sinks."""
    model = sc.plant
    same = QuadrotorTruth(model=model, params=model.params)
    s = sc.s0
    u = jnp.array([0.01, 1e-4, -1e-4, 5e-5])
    np.testing.assert_array_equal(np.asarray(same.step(s, u)), np.asarray(model.step(s, u)))
    heavy = QuadrotorTruth(model=model, params=model.params.replace(mass=1.2 * model.params.mass))
    np.testing.assert_array_equal(np.asarray(heavy.u_trim), np.asarray(model.u_trim))
    np.testing.assert_array_equal(np.asarray(heavy.u_max), np.asarray(model.u_max))
    assert float(heavy.params.omega_hover) > float(model.params.omega_hover)
    s_h = _simulate(heavy, s, jnp.zeros(4), 25)
    assert float(s_h[5]) > 0.05 and float(s_h[2]) > float(s[2])      # z down: it descends
    np.testing.assert_allclose(np.asarray(heavy.observe(s_h)), np.asarray(s_h[:12]))
    # a scenario flying it: starts hovering at the truth's own rotor speed, measured into the model
    sc_h = quadrotor_scenario(truth=heavy)
    np.testing.assert_allclose(np.asarray(sc_h.s0[12:]), float(heavy.params.omega_hover), rtol=1e-14)
    assert sc_h.truth is heavy and sc_h.model is model


def test_mpnc_from_the_generic_factory_uses_the_box_and_the_carried_over_rates(sc):
    ctrl = make_controller("mpnc", sc)
    assert ctrl.cfg.hidden == 200 and ctrl.cfg.alpha == 0.7 and ctrl.cfg.horizon == 25   # the generic defaults
    assert make_controller("mpnc", sc, hidden=12).cfg.hidden == 12   # explicit options win
    half_span = 0.5 * (np.asarray(sc.plant.u_max) - np.asarray(sc.plant.u_min))
    np.testing.assert_allclose(np.asarray(ctrl.policy.u_scale), half_span, rtol=1e-14)
    np.testing.assert_allclose(half_span[0], 0.5 * 4 * float(sc.plant.params.f_max), rtol=1e-14)
    R = np.diag(np.asarray(sc.weights.R))
    factor = np.mean(R * U_MAX ** 2) / np.mean(R * half_span ** 2)
    assert 10 < 1 / factor < 25
    hp = ctrl.optimizer.hyperparams
    np.testing.assert_allclose(float(hp["learning_rate"]), 1e-4 * factor, rtol=1e-12)
    np.testing.assert_allclose(float(hp["max_rate"]), 3e-4 * factor, rtol=1e-12)
    assert ctrl.optimizer == quadrotor_optimizer(sc.plant, sc.weights)
    np.testing.assert_array_equal(np.asarray(ctrl.sdre.fallback_K), np.asarray(sc.lq_gain))
