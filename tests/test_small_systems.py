"""Scalar paper example and pendulum plants; SDRE closed loops."""
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from scipy.integrate import solve_ivp

from mpnc_jax import sdre_gain
from mpnc_jax.systems.base import Plant
from mpnc_jax.systems.pendulum import Pendulum
from mpnc_jax.systems.scalar import ScalarPlant


def test_plants_follow_the_interface():
    for p, n, m in ((ScalarPlant(), 1, 1), (Pendulum(), 2, 1)):
        assert isinstance(p, Plant)
        assert (p.n_state, p.n_x, p.n_u) == (n, n, m)
        assert p.u_trim.shape == (m,) and p.u_limits.shape == (m,)
        Phi, Gamma = p.sdc(jnp.ones(n) * 0.3)
        assert Phi.shape == (n, n) and Gamma.shape == (n, m)


def test_scalar_sdc_reproduces_step_and_is_smooth_at_zero():
    p = ScalarPlant()
    X = np.linspace(-3, 3, 41)[:, None]
    U = np.linspace(-2, 2, 41)[:, None]
    Phi, Gamma = jax.vmap(p.sdc)(X)
    lhs = Phi[:, :, 0] * X + Gamma[:, :, 0] * U
    np.testing.assert_allclose(lhs, jax.vmap(p.step)(X, U), atol=1e-14)
    # Saturation at +-10 inside step.
    np.testing.assert_allclose(p.step(jnp.ones(1), jnp.array([50.0])), np.sin(1) + np.cos(1) * 10.0)
    g = jax.grad(lambda x: p.sdc(x)[0][0, 0])(jnp.zeros(1))
    assert np.all(np.isfinite(g)) and abs(float(g[0])) < 1e-15  # d/dx sin(x)/x = 0 at 0
    g2 = jax.grad(lambda x: p.sdc(x)[0][0, 0])(jnp.array([1e-3]))
    assert abs(float(g2[0]) - (-1e-3 / 3.0)) < 1e-8  # sinc'(x) ~ -x/3


def test_pendulum_rk4_step_matches_scipy_ivp():
    p = Pendulum()
    x0 = np.array([2.0, -1.0])
    u = np.array([3.0])
    sol = solve_ivp(lambda t, x: np.asarray(p.vector_field(jnp.asarray(x), jnp.asarray(u))),
                    (0.0, p.dt), x0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(p.step(x0, u), sol.y[:, -1], atol=1e-8)  # RK4 local error ~dt^5


def _closed_loop(plant, x0, Q, R, steps, fallback_K=None):
    def body(x, _):
        g = sdre_gain(plant.sdc, x, Q, R, fallback_K=fallback_K)
        u = -g.K @ x
        return plant.step(x, u), (x, g.ok)

    return lax.scan(body, x0, None, length=steps)


def test_sdre_stabilizes_pendulum_from_large_angle():
    p = Pendulum()
    Q, R = jnp.diag(jnp.array([10.0, 1.0])), jnp.array([[0.1]])
    run = jax.jit(jax.vmap(lambda x0: _closed_loop(p, x0, Q, R, 300)))
    X0 = jnp.array([[2.5, 0.0], [-2.8, 1.0], [1.0, -3.0]])  # up to 160 deg from upright
    xT, (traj, ok) = run(X0)
    assert np.all(np.asarray(ok))
    assert np.max(np.abs(xT)) < 1e-3
    assert np.max(np.abs(traj[:, :, 0])) >= 2.8 - 1e-12


def test_sdre_regulates_scalar_example_with_fallback():
    p = ScalarPlant()
    Q, R = jnp.eye(1), jnp.eye(1) * 0.1
    xT, (traj, ok) = jax.jit(lambda x0: _closed_loop(p, x0, Q, R, 30, fallback_K=jnp.zeros((1, 1))))(
        jnp.array([1.2]))
    assert np.all(np.asarray(ok))
    # Gamma(x) = x cos x -> 0 at the origin, so the control authority vanishes
    # there: near 0, x+ ~ x - K x^2 and |x| decays like 1/k, not geometrically.
    a = np.abs(np.asarray(traj[:, 0]))
    assert np.all(np.diff(a) < 0)
    assert abs(float(xT[0])) < 0.02
