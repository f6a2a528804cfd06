"""The paper's test path (Figure 5) and the desired state / error Jacobian (eqs. 14, 15)."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mpnc_jax.systems.helicopter import path as ref
from mpnc_jax.systems.helicopter import design as d

TRIM = (math.radians(4.5), math.radians(-2.0))


@pytest.fixture(scope="module")
def sampled():
    """Target, acceleration and arc-length rate on a fine grid, 20 ft/s (one compile)."""
    path = ref.paper_path(20.0)
    ts = np.linspace(-1.0, float(path.duration) + 1.0, 40001)

    @jax.jit
    def run(path, ts):
        pos, vel, psi = jax.vmap(path.target)(ts)
        acc = jax.vmap(path.target_acceleration)(ts)
        return pos, vel, psi, acc

    pos, vel, psi, acc = (np.asarray(a) for a in run(path, ts))
    return path, ts, pos, vel, psi, acc


def test_waypoints_and_box(sampled):
    path, ts, pos, *_ = sampled
    wp = np.asarray(path.waypoints)
    assert wp.shape == (12, 3)
    np.testing.assert_allclose(wp[0], [0, 0, -100])
    np.testing.assert_allclose(wp[-1], [50, -30, -200])
    # 200 x 200 x 100 ft box, altitude 100..200 ft
    tol = 1e-9
    assert pos[:, 0].min() >= -tol and pos[:, 0].max() <= 200 + tol
    assert pos[:, 1].min() >= -200 - tol and pos[:, 1].max() <= tol
    assert pos[:, 2].min() >= -200 - tol and pos[:, 2].max() <= -100 + tol
    # it visits every waypoint, and starts / ends at them
    dist = np.linalg.norm(pos[None, :, :] - wp[:, None, :], axis=2).min(axis=1)
    assert dist.max() < 0.05
    np.testing.assert_allclose(pos[0], wp[0])
    np.testing.assert_allclose(pos[-1], wp[-1])
    # length: sum of straight and arc pieces equals the sampled polyline length
    seg = np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()
    assert seg == pytest.approx(float(path.length), rel=1e-6)


def test_kinematics_consistent_and_bounded(sampled):
    path, ts, pos, vel, psi, acc = sampled
    h = ts[1] - ts[0]
    # velocity = d pos/dt and acceleration = d vel/dt by central differences
    np.testing.assert_allclose((pos[2:] - pos[:-2]) / (2 * h), vel[1:-1], atol=2e-3)
    fd_acc = (vel[2:] - vel[:-2]) / (2 * h)
    jump = np.linalg.norm(acc[2:] - acc[:-2], axis=1) > 1e-6  # across acceleration steps
    np.testing.assert_allclose(fd_acc[~jump], acc[1:-1][~jump], atol=1e-3)
    # bounded acceleration (the documented bound), reached on the 50 ft arcs
    amax = np.linalg.norm(acc, axis=1).max()
    bound = float(path.accel_bound)
    assert bound == pytest.approx(math.hypot(4.0, 20.0 ** 2 / 50.0))
    assert amax <= bound + 1e-9
    assert amax >= 20.0 ** 2 / 50.0 * 0.999
    # no velocity jumps anywhere (finite-difference acceleration within the bound too)
    assert np.linalg.norm(fd_acc, axis=1).max() <= bound * 1.001


def test_speed_profile(sampled):
    path, ts, pos, vel, psi, acc = sampled
    V, a = 20.0, 4.0
    speed = np.linalg.norm(vel, axis=1)
    t_move = float(path.length) / V + V / a
    assert float(path.duration) == pytest.approx(t_move + 4.0)
    cruise = (ts > V / a + 1e-6) & (ts < t_move - V / a - 1e-6)
    np.testing.assert_allclose(speed[cruise], V, rtol=1e-12)
    ramp = (ts > 0) & (ts < V / a)
    np.testing.assert_allclose(speed[ramp], a * ts[ramp], rtol=1e-9)
    assert np.all(speed[(ts <= 0) | (ts >= t_move)] == 0.0)
    assert ref.n_samples(path) == math.ceil(float(path.duration) / ref.PAPER_DT)


def test_heading_rule_and_continuity(sampled):
    path, ts, pos, vel, psi, acc = sampled
    h = ts[1] - ts[0]
    # continuous: steps no larger than the fastest turn rate (V / R_min) allows
    assert np.abs(np.diff(psi)).max() <= 20.0 / 50.0 * h * 1.001
    assert psi[0] == pytest.approx(0.0, abs=1e-12)
    assert psi[-1] == pytest.approx(-1.5 * np.pi)  # -270 deg, unwrapped
    # along the horizontal velocity wherever it is defined (> 1 ft/s)
    vh = np.linalg.norm(vel[:, :2], axis=1)
    fwd = vh > 1.0
    err = ref.wrap_angle(jnp.asarray(psi[fwd] - np.arctan2(vel[fwd, 1], vel[fwd, 0])))
    assert np.abs(np.asarray(err)).max() < 1e-9
    # held (constant) through the vertical rise and the final hover
    wp = np.asarray(path.waypoints)
    rise = pos[:, 0] < 1e-9
    assert rise.sum() > 100 and np.all(psi[rise] == 0.0)
    hover = np.linalg.norm(pos - wp[-1], axis=1) < 1e-9
    assert hover.sum() > 100 and np.all(psi[hover] == psi[-1])


def test_jit_vmap_over_speeds():
    speeds = jnp.array([10.0, 20.0, 30.0])

    @jax.jit
    def f(v):
        p = ref.paper_path(v)
        t = jnp.linspace(0.0, 40.0, 9)
        pos, vel, psi = jax.vmap(p.target)(t)
        return p.duration, pos, jnp.linalg.norm(vel, axis=1), psi

    dur, pos, spd, psi = jax.vmap(f)(speeds)
    for i, v in enumerate([10.0, 20.0, 30.0]):
        p = ref.paper_path(v)
        assert float(dur[i]) == pytest.approx(float(p.duration), rel=1e-12)
        pe, ve, se = p.target(20.0)
        np.testing.assert_allclose(pos[i, 4], pe, rtol=1e-12)
        assert float(spd[i, 4]) == pytest.approx(v, rel=1e-12)  # t = 20 s is in the cruise
    assert float(dur[0]) > float(dur[1]) > float(dur[2])
    assert [ref.n_samples(ref.paper_path(v)) for v in (10.0, 20.0, 30.0)] == [
        math.ceil(float(dur[i]) / 0.097) for i in range(3)]


def test_bad_path_input():
    with pytest.raises(ValueError):
        ref.paper_path(0.0)
    with pytest.raises(ValueError):
        ref.paper_path(20.0, ramp_accel=-1.0)


def _random_x(seed):
    rng = np.random.default_rng(seed)
    return rng.normal(size=12) * np.array([20, 5, 0.3, 0.2, 5, 0.3, 0.3, 0.3, 3.0, 100, 100, 100])


def test_desired_state_projection():
    x = _random_x(0)
    pos = np.array([10.0, -20.0, -150.0])
    vel = np.array([12.0, -5.0, -3.0])
    xd = np.asarray(ref.desired_state(jnp.asarray(x), (pos, vel, 0.7), TRIM))
    R = Rotation.from_euler("ZYX", [x[d.IPSI], x[d.ITHETA], x[d.IPHI]]).as_matrix()
    vb = R.T @ vel
    np.testing.assert_allclose(xd[[d.IU, d.IV, d.IW]], vb, rtol=1e-12)
    np.testing.assert_allclose(xd[[d.IP, d.IQ, d.IR]], 0.0)
    assert xd[d.ITHETA] == TRIM[0] and xd[d.IPHI] == TRIM[1] and xd[d.IPSI] == 0.7
    np.testing.assert_allclose(xd[[d.IX, d.IY, d.IZ]], pos)
    with pytest.raises(ValueError):
        ref.desired_state(jnp.zeros(11), (pos, vel, 0.0), TRIM)


def test_tracking_error_wraps_yaw():
    x = jnp.zeros(12).at[d.IPSI].set(-1.5 * np.pi + 0.1)  # unwrapped, through the U-turn
    xd = jnp.zeros(12).at[d.IPSI].set(0.5 * np.pi - 0.1)  # same heading + 0.2 rad mod 2 pi
    e = ref.tracking_error(x, xd)
    assert float(e[d.IPSI]) == pytest.approx(0.2)
    assert float(ref.wrap_angle(jnp.pi)) == pytest.approx(np.pi)
    assert float(ref.wrap_angle(-jnp.pi)) == pytest.approx(np.pi)
    assert float(ref.wrap_angle(3 * jnp.pi / 2)) == pytest.approx(-np.pi / 2)
    np.testing.assert_allclose(np.asarray(e).sum(), 0.2)  # nothing else


def test_error_jacobian_fd_and_structure():
    x = _random_x(1)
    path = ref.paper_path(20.0)
    target = path.target(25.0)
    J = np.asarray(jax.jit(ref.error_jacobian)(jnp.asarray(x), target, TRIM))
    err = jax.jit(lambda y: ref.tracking_error(y, ref.desired_state(y, target, TRIM)))
    h = 1e-6
    J_fd = np.stack([(np.asarray(err(x + h * e)) - np.asarray(err(x - h * e))) / (2 * h)
                     for e in np.eye(12)], axis=1)
    np.testing.assert_allclose(J, J_fd, atol=1e-7)
    D = J - np.eye(12)
    rows, cols = [d.IU, d.IW, d.IV], [d.ITHETA, d.IPHI, d.IPSI]
    mask = np.zeros((12, 12), bool)
    mask[np.ix_(rows, cols)] = True
    assert np.all(D[~mask] == 0.0)
    # generic attitude: every coupling present except d u_body / d phi (the body x axis,
    # first column of R_nb, does not depend on roll)
    mask[d.IU, d.IPHI] = False
    assert D[d.IU, d.IPHI] == 0.0
    assert np.abs(D[mask]).min() > 1e-6


def test_path_task():
    path = ref.paper_path(20.0)
    task = ref.PathTask(path=path, trim_attitude=jnp.asarray(TRIM))
    x = jnp.asarray(_random_x(2))
    e = jax.jit(task.tracking_error)(x, 100)
    xd = ref.desired_state(x, path.target(100 * ref.PAPER_DT), TRIM)
    np.testing.assert_allclose(e, ref.tracking_error(x, xd), rtol=1e-12)
