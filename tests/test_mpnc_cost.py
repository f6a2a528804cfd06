"""Eq. 3 stage cost with the saturation penalty and eq. 10 cost-to-go, against hand formulas and scipy."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from mpnc_jax import pytree
from mpnc_jax.mpnc.cost import CostWeights, stage_cost, terminal_cost
from mpnc_jax.systems.base import Plant


class LimitsOnly(Plant):
    """Only ``u_trim`` and ``u_limits`` matter for the cost."""

    u_trim: jax.Array
    u_limits: jax.Array
    n_u: int = pytree.field(pytree_node=False, default=3)

    def step(self, s, u):
        raise NotImplementedError

    def observe(self, s):
        raise NotImplementedError

    def sdc(self, x):
        raise NotImplementedError


PLANT = LimitsOnly(jnp.array([0.2, -0.1, 0.0]), jnp.array([0.5, 0.5, 1.0]))
Q = np.array([[2.0, 0.3], [0.3, 1.0]])
R = np.diag([0.5, 1.0, 2.0])
RS = np.diag([10.0, 20.0, 30.0])
W = CostWeights.create(Q, R, RS)


def _u_over(u):
    c = np.asarray(PLANT.u_trim) + u
    lim = np.asarray(PLANT.u_limits)
    return np.where(np.abs(c) <= lim, 0.0, c - lim * np.sign(c))


@pytest.mark.parametrize("u", [[0.1, 0.2, -0.3], [0.6, -0.7, 1.5], [-0.9, 0.55, 0.0]])
def test_stage_cost_eq3(u):
    e = np.array([0.4, -1.2])
    u = np.array(u)
    uo = _u_over(u)
    expect = e @ Q @ e + u @ R @ u + uo @ RS @ uo
    np.testing.assert_allclose(float(stage_cost(PLANT, W, jnp.asarray(e), jnp.asarray(u))), expect, rtol=1e-14)
    # eq. 12: where |u| > u_sat the penalty adds 2 R_sat u_over to dL/du
    g = jax.grad(lambda uu: stage_cost(PLANT, W, jnp.asarray(e), uu))(jnp.asarray(u))
    np.testing.assert_allclose(np.asarray(g), 2 * R @ u + 2 * RS @ uo, rtol=1e-13, atol=1e-14)


def test_terminal_cost_is_the_lq_cost_to_go():
    # independent meaning of e'Pe (eq. 10): the infinite-horizon cost sum_k e'Qe + u'Ru of the
    # optimal LQ closed loop u = -K e from e, summed here by simulation (scipy's DARE for P, K)
    A, B, Rr = np.array([[1.1, 0.2], [0.0, 0.9]]), np.array([[0.0], [1.0]]), np.eye(1)
    P = scipy.linalg.solve_discrete_are(A, B, Q, Rr)
    K = np.linalg.solve(Rr + B.T @ P @ B, B.T @ P @ A)
    e0 = np.array([0.3, -0.8])
    e, total = e0.copy(), 0.0
    for _ in range(400):
        u = -K @ e
        total += e @ Q @ e + u @ Rr @ u
        e = (A - B @ K) @ e
    np.testing.assert_allclose(float(terminal_cost(jnp.asarray(P), jnp.asarray(e0))), total, rtol=1e-10)


@pytest.mark.parametrize("args, msg", [
    ((np.ones((2, 3)), R), "square"),
    ((np.array([[1.0, 0.2], [0.0, 1.0]]), R), "symmetric"),
    ((Q, -R), "positive definite"),
    ((-Q, R), "semi-definite"),
    ((Q, R, np.eye(2)), "R_sat shape"),
    ((Q * np.nan, R), "non-finite"),
])
def test_weights_validation(args, msg):
    with pytest.raises(ValueError, match=msg):
        CostWeights.create(*args)


def test_cost_to_go_switch_adds_sdre_terminal_cost():
    """Rollout J(with phi) - J(without) = e_N' P(x_N) e_N with P from scipy's DARE at x_N."""
    from test_mpnc_jacobians import SDRE_DESIGN, WEIGHTS, WavyTask, make_plant
    from mpnc_jax.mpnc.jacobians import SDCJacobian, init_cache
    from mpnc_jax.mpnc.policy import Policy
    from mpnc_jax.mpnc.rollout import rollout
    from mpnc_jax.mpnc.train import MPNCConfig

    plant, task = make_plant(), WavyTask()
    policy = Policy.create(2, 4, init_scale=1.0)
    params = policy.init(jax.random.PRNGKey(0), 3)
    s0 = jnp.array([0.5, 0.0, 0.2, -0.3, 0.0])
    out = {}
    for on in (True, False):
        cfg = MPNCConfig(hidden=4, horizon=5, update=1, epochs=1, use_cost_to_go=on)
        f = jax.jit(lambda p: rollout(plant, task, policy, p, s0, 0, WEIGHTS, SDRE_DESIGN, cfg,
                                      SDCJacobian().first, init_cache(3, 2, 5)))
        out[on] = f(params)
    (J1, a1), (J0, a0) = out[True], out[False]
    np.testing.assert_allclose(float(jnp.sum(a0.stage)), float(J0), rtol=1e-14)
    assert float(a0.terminal) == 0.0
    xN, eN = np.asarray(a1.x[-1]), np.asarray(a1.e[-1])
    Phi, Gamma = (np.asarray(M) for M in plant.sdc(jnp.asarray(xN)))
    P = scipy.linalg.solve_discrete_are(Phi, Gamma, np.asarray(WEIGHTS.Q), np.asarray(WEIGHTS.R))
    np.testing.assert_allclose(float(J1 - J0), eN @ P @ eN, rtol=1e-9)
