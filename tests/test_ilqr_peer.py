"""The iLQR peer (issue 13): diffilqrax's iLQR inside a receding-horizon controller.

* On a linear plant with a quadratic tracking cost, one solve equals the finite-horizon
  LQ tracking solution computed independently (numpy least squares over the stacked
  horizon, terminal weight from scipy's DARE).
* A short cart-pole flight with it does not crash and costs less than the SDRE's; the
  benchmark (``python -m benchmarks ilqr``) reports the same flight's cost.
"""
import numpy as np
import pytest
import scipy.linalg

pytest.importorskip("diffilqrax", reason="diffilqrax (the [peers] extra) is not installed")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from mpnc_jax import pytree, registry  # noqa: E402
from mpnc_jax.baselines.ilqr import ILQRController  # noqa: E402
from mpnc_jax.flight import fly  # noqa: E402
from mpnc_jax.mpnc.cost import CostWeights  # noqa: E402
from mpnc_jax.scenario import flight_spec, make_controller  # noqa: E402
from mpnc_jax.systems.base import Plant, TrajectoryTask  # noqa: E402


class LinearPlant(Plant):
    """``s+ = A s + B u``, controller state = plant state, a box far away."""

    A: jax.Array
    B: jax.Array
    u_trim: jax.Array
    u_limits: jax.Array
    n_state: int = pytree.field(pytree_node=False, default=3)
    n_x: int = pytree.field(pytree_node=False, default=3)
    n_u: int = pytree.field(pytree_node=False, default=2)
    dt: float = pytree.field(pytree_node=False, default=0.1)

    def step(self, s, u):
        return self.A @ s + self.B @ u

    def observe(self, s):
        return s

    def sdc(self, x):
        return self.A, self.B


def _lq_problem(N=8):
    rng = np.random.default_rng(3)
    A = np.array([[1.05, 0.1, 0.0], [0.0, 0.98, 0.2], [0.1, 0.0, 1.02]])   # unstable open loop
    B = rng.normal(size=(3, 2))
    Q = np.diag([2.0, 1.0, 0.5])
    R = np.array([[0.3, 0.05], [0.05, 0.2]])
    refs = rng.normal(size=(N + 6, 3))
    plant = LinearPlant(A=jnp.asarray(A), B=jnp.asarray(B), u_trim=jnp.zeros(2), u_limits=jnp.full(2, 1e6))
    task = TrajectoryTask(xs=jnp.asarray(refs))
    weights = CostWeights.create(Q, R)   # R_sat = 0
    return plant, task, weights, (A, B, Q, R, refs)


def _lq_reference(A, B, Q, R, refs, s0, k, N):
    """argmin_U sum_{j<N} (x_j - r_{k+j})'Q(.) + u_j'R u_j + (x_N - r_{k+N})'P(.), by least squares."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    n, m = B.shape
    # x_j = A^j s0 + sum_{i<j} A^{j-1-i} B u_i  ->  X = F s0 + G U  (rows j = 0..N)
    F = np.vstack([np.linalg.matrix_power(A, j) for j in range(N + 1)])
    G = np.zeros(((N + 1) * n, N * m))
    for j in range(1, N + 1):
        for i in range(j):
            G[j * n:(j + 1) * n, i * m:(i + 1) * m] = np.linalg.matrix_power(A, j - 1 - i) @ B
    W = scipy.linalg.block_diag(*([Q] * N + [P]))
    Rb = scipy.linalg.block_diag(*([R] * N))
    r = refs[k:k + N + 1].reshape(-1)
    H = G.T @ W @ G + Rb
    g = G.T @ W @ (F @ s0 - r)
    U = np.linalg.solve(H, -g).reshape(N, m)
    X = (F @ s0 + G @ U.reshape(-1)).reshape(N + 1, n)
    J = sum((X[j] - refs[k + j]) @ Q @ (X[j] - refs[k + j]) + U[j] @ R @ U[j] for j in range(N)) \
        + (X[N] - refs[k + N]) @ P @ (X[N] - refs[k + N])
    return U, X, J


@pytest.mark.parametrize("hessian", ["gauss-newton", "exact"])
def test_lq_solve_equals_finite_horizon_lq_tracking(hessian):
    N, k = 8, 3
    plant, task, weights, (A, B, Q, R, refs) = _lq_problem(N)
    ctrl = ILQRController.create(weights, horizon=N, max_iter=5, kkt_tol=1e-9, hessian=hessian)
    s0 = jnp.array([0.5, -1.0, 2.0])
    U0 = jnp.ones((N, 2))   # far from the optimum: one Newton step must land on it
    U, X, info = jax.jit(ctrl.solve)(plant, task, U0, s0, k)
    U_ref, X_ref, J_ref = _lq_reference(A, B, Q, R, refs, np.asarray(s0), k, N)
    np.testing.assert_allclose(np.asarray(U), U_ref, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(np.asarray(X), X_ref, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(float(info["cost_last"]), J_ref, rtol=1e-9)
    assert bool(info["converged"]) and bool(info["ok"])
    assert float(info["cost_first"]) > J_ref * 1.5   # the warm start was not already the answer


def test_bad_options_raise():
    _, _, weights, _ = _lq_problem()
    with pytest.raises(ValueError, match="horizon"):
        ILQRController.create(weights, horizon=0)
    with pytest.raises(ValueError, match="update_every"):
        ILQRController.create(weights, horizon=5, update=6)
    with pytest.raises(ValueError, match="hessian"):
        ILQRController.create(weights, hessian="newton")
    with pytest.raises(ValueError, match="terminal"):
        ILQRController.create(weights, terminal="lq")


def test_cartpole_flight_beats_sdre():
    sc = registry.get("cartpole").build()
    n = 60
    ctrl = ILQRController.for_scenario(sc, max_iter=5)
    assert ctrl.horizon == 25   # the MPNC horizon of the scenario
    res = fly(flight_spec(sc, ctrl, n), sc.s0, jit_whole=False)
    ref = fly(flight_spec(sc, make_controller("sdre", sc), n), sc.s0)
    cost = float(jnp.sum(res.records.cost))
    cost_sdre = float(jnp.sum(ref.records.cost))
    assert int(res.final.code) == 0 and int(ref.final.code) == 0
    assert np.isfinite(cost) and cost < 0.8 * cost_sdre, (cost, cost_sdre)
    assert res.update_seconds.shape == (n,)   # re-solved at every sample
    assert np.all(np.asarray(res.plan_info["iters"]) >= 1)
    # the benchmark's row of the same flight (same settings: fly's compiled programs are reused)
    from benchmarks import ilqr as bench

    rep = bench.run(quick=True, argv=["--system", "cartpole", "--steps", str(n), "--iters", "5", "--no-sdre"])
    (row,) = rep["rows"]
    assert row["status"] == "ok", row
    np.testing.assert_allclose(row["cost"], cost, rtol=1e-12)
    assert row["horizon"] == 25 and row["update"] == 1 and row["crashed"] is False
    assert row["solve_median_ms"] > 0 and row["solve_p95_ms"] >= row["solve_median_ms"]
    assert 1 <= row["iters_mean"] <= 5 and row["sees"].startswith("truth plant, full truth state")
