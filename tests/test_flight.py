"""Closed-loop flight machinery on small plants: one code path, crash handling, metrics."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from mpnc_jax import pytree
from mpnc_jax.control.feedback import LQController, SDREController, design_lq_gain
from mpnc_jax.control.sdre import SDRE
from mpnc_jax.flight import FlightSpec, flight_metrics, fly, fly_scan
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.systems.base import Plant, SetpointTask
from mpnc_jax.systems.envelope import CRASH_NONFINITE, CRASH_TRACKING, CrashMonitor


class DoubleIntegrator(Plant):
    """x+ = A x + B u, exact ZOH of a double integrator (dt = 0.1), with an optional unstable twist."""

    a: jax.Array  # scalar added to A[1, 1] (0: double integrator; > 0: more unstable)
    n_state: int = pytree.field(pytree_node=False, default=2)
    n_x: int = pytree.field(pytree_node=False, default=2)
    n_u: int = pytree.field(pytree_node=False, default=1)
    dt: float = pytree.field(pytree_node=False, default=0.1)

    @property
    def u_trim(self):
        return jnp.zeros(1)

    @property
    def u_limits(self):
        return jnp.full(1, 5.0)

    def _AB(self):
        A = jnp.array([[1.0, 0.1], [0.0, 1.0]]) + self.a * jnp.array([[0.0, 0.0], [0.0, 1.0]])
        B = jnp.array([[0.005], [0.1]])
        return A, B

    def step(self, s, u):
        A, B = self._AB()
        return A @ s + B @ self.commanded(u)

    def observe(self, s):
        return s

    def sdc(self, x):
        return self._AB()


def _spec(plant, ctrl, n=60, monitor=None):
    w = CostWeights.create(jnp.eye(2), jnp.eye(1) * 0.1, jnp.eye(1) * 10.0)
    return FlightSpec(truth=plant, model=plant, controller=ctrl, task=SetpointTask(jnp.zeros(2)),
                      weights=w, monitor=monitor or CrashMonitor(max_error=1e3), n_steps=n)


def test_lq_regulates_and_cost_matches_manual_rollout():
    plant = DoubleIntegrator(a=jnp.asarray(0.0))
    Q, R = jnp.eye(2), jnp.eye(1) * 0.1
    K = design_lq_gain(plant, jnp.zeros(2), Q, R)
    A, B = (np.asarray(m) for m in plant.sdc(None))
    P = scipy.linalg.solve_discrete_are(A, B, np.eye(2), 0.1 * np.eye(1))
    K_ref = np.linalg.solve(0.1 * np.eye(1) + B.T @ P @ B, B.T @ P @ A)
    np.testing.assert_allclose(np.asarray(K), K_ref, rtol=1e-9)
    spec = _spec(plant, LQController(K=K))
    s0 = jnp.array([1.0, -0.5])
    res = fly(spec, s0)
    # independent numpy closed loop
    s, cost = np.asarray(s0), 0.0
    for _ in range(spec.n_steps):
        u = np.clip(-K_ref @ s, -5, 5)
        cost += s @ s + 0.1 * u @ u
        s = A @ s + B @ u
    np.testing.assert_allclose(float(np.sum(res.records.cost)), cost, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(res.final.s), s, atol=1e-10)
    assert int(res.final.code) == 0
    assert np.linalg.norm(np.asarray(res.final.s)) < 0.05 * np.linalg.norm(np.asarray(s0))


def test_chunked_driver_equals_scan_driver():
    plant = DoubleIntegrator(a=jnp.asarray(0.0))
    K = design_lq_gain(plant, jnp.zeros(2), jnp.eye(2), jnp.eye(1) * 0.1)
    ctrl = LQController(K=K, update_every=7)  # 60 is not a multiple of 7: the last chunk is cut
    spec = _spec(plant, ctrl)
    s0 = jnp.array([0.3, 0.2])
    a = fly(spec, s0, progress=False, jit_whole=False)
    recs, _, final = jax.jit(fly_scan)(spec, s0, jax.random.PRNGKey(0))
    assert a.records.cost.shape == (60,)
    np.testing.assert_array_equal(np.asarray(a.records.s), np.asarray(recs.s))
    np.testing.assert_array_equal(np.asarray(a.final.s), np.asarray(final.s))
    assert a.update_seconds.shape == (spec.n_chunks,)
    # the records come back as JAX arrays of the scan driver's types (put back from the host)
    for x, y in zip(jax.tree.leaves(a.records), jax.tree.leaves(recs)):
        assert isinstance(x, jax.Array) and (x.shape, x.dtype, x.weak_type) == (y.shape, y.dtype, y.weak_type)


def test_crash_freezes_state_masks_cost_and_reports_time():
    plant = DoubleIntegrator(a=jnp.asarray(0.5))  # open-loop unstable
    ctrl = LQController(K=jnp.zeros((1, 2)))  # no feedback
    spec = _spec(plant, ctrl, n=80, monitor=CrashMonitor(max_error=10.0))
    res = fly(spec, jnp.array([0.0, 1.0]))
    assert int(res.final.code) == CRASH_TRACKING
    k = int(res.final.crash_step)
    # independent: first sample whose state norm exceeds 10
    A, _ = (np.asarray(m) for m in plant.sdc(None))
    s, k_ref = np.array([0.0, 1.0]), None
    for i in range(80):
        s = A @ s
        if np.linalg.norm(s) > 10.0:
            k_ref = i + 1
            break
    assert k == k_ref
    scored = np.asarray(res.records.scored)
    assert scored[:k].all() and not scored[k:].any()
    assert np.all(np.asarray(res.records.cost)[k:] == 0)
    frozen = np.asarray(res.records.s)[k:]
    assert np.all(frozen == frozen[0])
    m = flight_metrics(res.records, res.final, spec)
    assert m["crashed"] and m["crash_time_s"] == pytest.approx(k * plant.dt)
    assert m["scored_steps"] == k


def test_nonfinite_state_is_a_crash_not_a_silent_nan():
    class Blowup(DoubleIntegrator):
        def step(self, s, u):
            return jnp.where(s[0] > 0.5, jnp.nan, 1.0) * super().step(s, u) + jnp.array([0.2, 0.0])

    plant = Blowup(a=jnp.asarray(0.0))
    spec = _spec(plant, LQController(K=jnp.zeros((1, 2))), n=20)
    res = fly(spec, jnp.zeros(2))
    assert int(res.final.code) == CRASH_NONFINITE
    assert np.isfinite(float(np.sum(res.records.cost)))


def test_sdre_on_linear_plant_equals_lq_flight():
    plant = DoubleIntegrator(a=jnp.asarray(0.02))
    Q, R = jnp.eye(2), jnp.eye(1) * 0.1
    K = design_lq_gain(plant, jnp.zeros(2), Q, R)
    s0 = jnp.array([1.0, 0.0])
    lq = fly(_spec(plant, LQController(K=K)), s0)
    sd = fly(_spec(plant, SDREController(sdre=SDRE(Q, R, K))), s0)
    np.testing.assert_allclose(np.asarray(sd.records.u), np.asarray(lq.records.u), atol=1e-9)


def test_fly_rejects_bad_initial_state():
    plant = DoubleIntegrator(a=jnp.asarray(0.0))
    spec = _spec(plant, LQController(K=jnp.zeros((1, 2))))
    with pytest.raises(ValueError, match="shape"):
        fly(spec, jnp.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        fly(spec, jnp.array([0.0, jnp.inf]))
