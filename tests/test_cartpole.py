"""The cart-pole package (mpnc_jax.systems.cartpole), registered as the third system."""
import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_ivp

from mpnc_jax import registry
from mpnc_jax.flight import flight_metrics, fly
from mpnc_jax.scenario import flight_spec, make_controller
from mpnc_jax.systems.cartpole import CartPoleParams, cartpole_field, cartpole_plant


def _hand_sdc(x, p=CartPoleParams()):
    """The hand factorization notebook 05 used: A(x) x + B(x) F = f(x, F) for this model."""
    _, ph, _, phd = x
    s, c = jnp.sin(ph), jnp.cos(ph)
    sinc = jnp.sinc(ph / jnp.pi)
    D = p.m_c + p.m_p * s ** 2
    A = jnp.zeros((4, 4)).at[0, 2].set(1.0).at[1, 3].set(1.0)
    A = A.at[2, 1].set(p.m_p * p.g * c * sinc / D).at[2, 3].set(-p.m_p * p.l * s * phd / D)
    A = A.at[3, 1].set((p.m_c + p.m_p) * p.g * sinc / (p.l * D)).at[3, 3].set(-p.m_p * c * s * phd / D)
    return A, jnp.stack([0.0, 0.0, 1.0 / D, c / (p.l * D)])[:, None]


def test_auto_sdc_reproduces_the_drift_like_the_hand_factorization():
    plant = cartpole_plant()
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = jnp.asarray(rng.normal(size=4) * np.array([1.0, 1.0, 2.0, 2.0]))
        A, B = plant.continuous_sdc(x)
        Ah, Bh = _hand_sdc(x)
        f0 = cartpole_field(x, jnp.zeros(1), CartPoleParams())
        np.testing.assert_allclose(Ah @ x, f0, atol=1e-12)     # the reference is a valid SDC ...
        np.testing.assert_allclose(A @ x, f0, atol=1e-12)      # ... and so is the automatic one
        np.testing.assert_allclose(B, Bh, atol=1e-12)          # B(x) = f_u(x) is unique
    # at the origin every SDC equals the Jacobian
    np.testing.assert_allclose(plant.continuous_sdc(jnp.zeros(4))[0], _hand_sdc(jnp.zeros(4))[0], atol=1e-12)


def test_step_matches_scipy():
    plant = cartpole_plant()
    x0, F = np.array([0.1, 0.4, -0.3, 0.8]), np.array([5.0])
    sol = solve_ivp(lambda t, x: np.asarray(cartpole_field(jnp.asarray(x), jnp.asarray(F), CartPoleParams())),
                    (0.0, plant.dt), x0, rtol=1e-12, atol=1e-12)
    # RK4, 2 sub-steps of 0.025 s: local error ~ h^5 |x^(5)| / 2880 (here ~2e-6)
    np.testing.assert_allclose(plant.step(jnp.asarray(x0), jnp.asarray(F)), sol.y[:, -1], atol=1e-5)


def test_registered_and_flies_sdre_and_mpnc_without_a_crash():
    assert "cartpole" in registry.names()
    system = registry.get("cartpole")
    assert system.name == "cartpole" and "lq-heading" not in system.controllers
    sc = system.build()
    n = 60   # 3 s: the pole recovers from 20 deg
    out = {}
    for name, opts in (("lq", {}), ("sdre", {}), ("mpnc", dict(hidden=8, horizon=10, epochs=2))):
        spec = flight_spec(sc, make_controller(name, sc, **opts), n)
        r = fly(spec, sc.s0, jax.random.PRNGKey(0))
        out[name] = m = flight_metrics(r.records, r.final, spec)
        assert not m["crashed"], (name, m)
        assert np.isfinite(m["cost"]) and m["position_units"] == "m"
        assert np.abs(np.asarray(r.records.x[-20:, 1])).max() < 0.2, name   # the last second: pole within 11 deg
    # everything starts from the same 20 deg error: the first stage cost is e0' Q e0
    e0 = np.asarray(sc.x0 - sc.task.desired(sc.x0, 0))
    assert out["sdre"]["cost"] > e0 @ np.asarray(sc.weights.Q) @ e0
