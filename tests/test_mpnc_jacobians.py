"""Jacobian strategies of the MPNC rollout (Section 3.3), on a small nonlinear plant.

References: central finite differences of the full rollout cost (accurate level);
an explicit hand-written backward recursion of the surrogate adjoint (level 1,
eq. 11-13 with K de/dx), with scipy's DARE for the gains; the level-1 gradient
itself for levels 2-4 when their caches hold unchanged matrices; and the traced
program (Riccati solve counter and jaxpr) for "no Riccati after the first epoch".

The plant (also used by test_mpnc_train.py): controller state x = (theta, omega, z),
two controls, and two hidden first-order actuator-lag states that ``observe`` drops;
the truth state is stored in a permuted order so the observe map is a non-trivial
selection. Its hand SDC design model ignores the actuator lag.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from fd import check_directional
import pytest
import scipy.linalg
from jax.flatten_util import ravel_pytree

from mpnc_jax import pytree
from mpnc_jax.control.sdre import SDRE
from mpnc_jax.mpnc import jacobians as jac
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.mpnc.jacobians import (
    Exact, FrozenPhi, FrozenPhiK, ReuseOverlap, SDCJacobian, init_cache, record_cache, strategy_for_level,
)
from mpnc_jax.mpnc.policy import Policy
from mpnc_jax.mpnc.rollout import rollout
from mpnc_jax.mpnc.train import MPNCConfig
from mpnc_jax.systems.base import Plant, Task

# truth state layout: (theta, a1, omega, z, a2); controller x = (theta, omega, z)
OBS = (0, 2, 3)


def _sinc(t):
    return jnp.sinc(t / jnp.pi)     # sin(t)/t


class LagPlant(Plant):
    """Nonlinear 3-state plant with two hidden actuator-lag states (truth n_state = 5)."""

    u_trim: jax.Array
    u_limits: jax.Array
    g: float = 2.0
    c: float = 0.3
    d: float = 0.5
    b1: float = 1.0
    b2: float = 0.8
    tau: float = 0.15
    n_state: int = pytree.field(pytree_node=False, default=5)
    n_x: int = pytree.field(pytree_node=False, default=3)
    n_u: int = pytree.field(pytree_node=False, default=2)
    dt: float = pytree.field(pytree_node=False, default=0.1)
    substeps: int = pytree.field(pytree_node=False, default=2)

    def _f(self, s, a_cmd):
        th, a1, om, z, a2 = s
        dth = om
        dom = -self.g * jnp.sin(th) - self.c * om + self.b1 * a1 + 0.2 * z * a2
        dz = -self.d * z + 0.5 * jnp.sin(th) + self.b2 * a2
        da = (a_cmd - jnp.stack([a1, a2])) / self.tau
        return jnp.stack([dth, da[0], dom, dz, da[1]])

    def step(self, s, u):
        a_cmd = self.commanded(u) - self.u_trim
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            k1 = self._f(s, a_cmd)
            k2 = self._f(s + 0.5 * h * k1, a_cmd)
            k3 = self._f(s + 0.5 * h * k2, a_cmd)
            k4 = self._f(s + h * k3, a_cmd)
            s = s + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return s

    def observe(self, s):
        return s[jnp.asarray(OBS)]

    def continuous_sdc(self, x):
        th, om, z = x
        A = jnp.array([[0.0, 1.0, 0.0],
                       [-self.g * _sinc(th), -self.c, 0.0],
                       [0.5 * _sinc(th), 0.0, -self.d]])
        B = jnp.array([[0.0, 0.0], [self.b1, 0.2 * z], [0.0, self.b2]])
        return A, B

    def sdc(self, x):
        A, B = self.continuous_sdc(x)
        Ah = A * self.dt
        Phi = jnp.eye(3)
        term = jnp.eye(3)
        S = jnp.eye(3) * self.dt
        termS = jnp.eye(3) * self.dt
        for j in range(1, 6):                       # truncated exp(A dt) and its integral
            term = term @ Ah / j
            Phi = Phi + term
            termS = termS @ Ah / (j + 1)
            S = S + termS
        return Phi, S @ B


def make_plant(u_limits=(1.5, 1.5)):
    return LagPlant(u_trim=jnp.zeros(2), u_limits=jnp.asarray(u_limits, float))


class WavyTask(Task):
    """Time-varying target whose z component depends on the state (so de/dx != I)."""

    amp: float = 0.4

    def desired(self, x, k):
        kk = jnp.asarray(k, float)
        return jnp.stack([self.amp * jnp.sin(0.15 * kk), 0.06 * jnp.cos(0.15 * kk), 0.2 * jnp.cos(x[0])])


WEIGHTS = CostWeights.create(np.diag([4.0, 1.0, 2.0]), np.diag([0.5, 0.3]), np.diag([20.0, 20.0]))
SDRE_DESIGN = SDRE(WEIGHTS.Q, WEIGHTS.R)
S0 = jnp.array([0.6, 0.0, -0.4, 0.3, 0.0])
N = 6


@pytest.fixture(scope="module")
def setup():
    plant = make_plant(u_limits=(0.35, 1.5))        # tight limit: saturation is exercised
    task = WavyTask()
    policy = Policy.create(2, 8, init_scale=1.0, u_scale=jnp.array([0.8, 0.8]))
    params = policy.init(jax.random.PRNGKey(3), 3)
    cfg = MPNCConfig(hidden=8, horizon=N, update=2, epochs=3, alpha=0.7)
    return plant, task, policy, params, cfg


@jax.jit
def _value_and_grad(plant, task, policy, params, s0, k0, cfg, rule, cache):
    """One compiled program per (rule, horizon); everything else is an argument."""
    f = lambda p: rollout(plant, task, policy, p, s0, k0, WEIGHTS, SDRE_DESIGN, cfg, rule, cache)
    return jax.value_and_grad(f, has_aux=True)(params)


def _cost_and_grad(setup, rule, cache, s0=S0, k0=5, cfg=None):
    plant, task, policy, params, cfg0 = setup
    cfg = cfg0 if cfg is None else cfg
    (J, aux), g = _value_and_grad(plant, task, policy, params, s0, k0, cfg, rule, cache)
    return J, aux, ravel_pytree(g)[0]


def _empty(cfg=None):
    return init_cache(3, 2, N if cfg is None else cfg.horizon)


# --------------------------------------------------------------------------- plant sanity


def test_test_plant_sdc_matches_design_model():
    """A(x) x + B(x) u equals the lag-free design dynamics (the SDC is exact, not a linearization)."""
    plant = make_plant()
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.normal(size=3)
        u = rng.normal(size=2)
        A, B = plant.continuous_sdc(jnp.asarray(x))
        th, om, z = x
        f = np.array([om, -2.0 * np.sin(th) - 0.3 * om + u[0] + 0.2 * z * u[1],
                      -0.5 * z + 0.5 * np.sin(th) + 0.8 * u[1]])
        np.testing.assert_allclose(np.asarray(A @ x + B @ u), f, rtol=1e-12, atol=1e-12)
        Phi, Gamma = plant.sdc(jnp.asarray(x))
        M = scipy.linalg.expm(np.block([[np.asarray(A), np.asarray(B)], [np.zeros((2, 5))]]) * plant.dt)
        np.testing.assert_allclose(np.asarray(Phi), M[:3, :3], atol=1e-7)
        np.testing.assert_allclose(np.asarray(Gamma), M[:3, 3:], atol=1e-7)


# --------------------------------------------------------------------------- accurate level


def test_exact_gradient_matches_central_differences(setup):
    plant, task, policy, params, cfg = setup
    J, aux, g = _cost_and_grad(setup, Exact().first, _empty())
    assert np.any(np.abs(np.asarray(jax.vmap(plant.u_over)(aux.u))) > 0), "saturation not exercised"
    flat, unravel = ravel_pytree(params)

    def f(w):   # the same compiled program; only its cost output is used
        return _value_and_grad(plant, task, policy, unravel(w), S0, 5, cfg, Exact().first, _empty())[0][0]

    # FD truncation ~h^2 * J''' and round-off ~1e-16 J / h: both far below 1e-6 relative.
    check_directional(f, flat, g, n_dirs=4, rtol=1e-6, atol=1e-8)
    assert np.isfinite(float(J)) and float(aux.terminal) > 0


def test_exact_differs_from_surrogate(setup):
    """The surrogate is an approximation here (hidden lag, frozen K): the gradients differ, but
    the surrogate's is still a descent direction of the exact cost (positive inner product with
    the exact gradient), which is what training through it relies on."""
    _, _, g_exact = _cost_and_grad(setup, Exact().first, _empty())
    _, _, g_sdc = _cost_and_grad(setup, SDCJacobian().first, _empty())
    rel = np.linalg.norm(g_exact - g_sdc) / np.linalg.norm(g_exact)
    assert rel > 1e-3, rel
    assert float(np.dot(g_exact, g_sdc)) > 0.0


# --------------------------------------------------------------------------- level 1


def _reference_level1_gradient(setup, s0=S0, k0=5):
    """Explicit backward recursion of the surrogate adjoint (eq. 11-13), controller space.

    lambda_N = 2 E_N' P_N e_N;   mu_k = dL/du_k + Gamma_k' lambda_{k+1};
    lambda_k = 2 E_k' Q e_k + (du_k/dx_k)' mu_k + Phi_k' lambda_{k+1};
    dJ/dw = sum_k alpha (dNnet/dw)_k' mu_k,
    with E = de/dx and du/dx = alpha (N_x + N_e E) - (1 - alpha) K E.
    Forward states from a plain Python loop; K and P from scipy's DARE.
    """
    plant, task, policy, params, cfg = setup
    alpha = float(cfg.alpha)
    Q, R, Rs = (np.asarray(M) for M in (WEIGHTS.Q, WEIGHTS.R, WEIGHTS.R_sat))
    flat, unravel = ravel_pytree(params)

    def dare(x):
        Phi, Gamma = (np.asarray(M) for M in plant.sdc(jnp.asarray(x)))
        P = scipy.linalg.solve_discrete_are(Phi, Gamma, Q, R)
        K = np.linalg.solve(R + Gamma.T @ P @ Gamma, Gamma.T @ P @ Phi)
        return Phi, Gamma, K, P

    net = lambda w, xx, ee: policy(unravel(w), xx, ee)
    jac_net = jax.jit(jax.jacfwd(net, argnums=(0, 1, 2)))
    s = np.asarray(s0)
    rec = []
    for j in range(cfg.horizon):
        k = k0 + j
        x = np.asarray(plant.observe(jnp.asarray(s)))
        e = np.asarray(task.tracking_error(jnp.asarray(x), k))
        E = np.asarray(jax.jacfwd(lambda xx: task.tracking_error(xx, k))(jnp.asarray(x)))
        Phi, Gamma, K, _ = dare(x)
        Nw, Nx, Ne = (np.asarray(M) for M in jac_net(flat, jnp.asarray(x), jnp.asarray(e)))
        u = alpha * np.asarray(net(flat, jnp.asarray(x), jnp.asarray(e))) - (1 - alpha) * K @ e
        c = np.asarray(plant.u_trim) + u
        lim = np.asarray(plant.u_limits)
        uo = c - np.clip(c, -lim, lim)
        dLdu = 2 * R @ u + 2 * (np.abs(c) > lim) * (Rs @ uo)
        rec.append((e, E, Phi, Gamma, K, Nx, Ne, Nw, dLdu))
        s = np.asarray(plant.step(jnp.asarray(s), jnp.asarray(u)))
    kN = k0 + cfg.horizon
    xN = np.asarray(plant.observe(jnp.asarray(s)))
    eN = np.asarray(task.tracking_error(jnp.asarray(xN), kN))
    EN = np.asarray(jax.jacfwd(lambda xx: task.tracking_error(xx, kN))(jnp.asarray(xN)))
    PN = dare(xN)[3]
    lam = 2 * EN.T @ PN @ eN
    grad = np.zeros_like(np.asarray(flat))
    for e, E, Phi, Gamma, K, Nx, Ne, Nw, dLdu in reversed(rec):
        mu = dLdu + Gamma.T @ lam
        dudx = alpha * (Nx + Ne @ E) - (1 - alpha) * K @ E
        lam = 2 * E.T @ Q @ e + dudx.T @ mu + Phi.T @ lam
        grad += alpha * Nw.T @ mu
    return grad


def test_level1_gradient_equals_hand_written_adjoint_recursion(setup):
    _, aux, g = _cost_and_grad(setup, SDCJacobian().first, _empty())
    plant = setup[0]
    assert np.any(np.abs(np.asarray(jax.vmap(plant.u_over)(aux.u))) > 0), "saturation not exercised"
    g_ref = _reference_level1_gradient(setup)
    np.testing.assert_allclose(np.asarray(g), g_ref, rtol=1e-9, atol=1e-11 * np.abs(g_ref).max())


# --------------------------------------------------------------------------- levels 2-4


@pytest.fixture(scope="module")
def level1(setup):
    J, aux, g = _cost_and_grad(setup, SDCJacobian().first, _empty())
    return J, aux, g


@pytest.mark.parametrize("strategy", [FrozenPhi(), FrozenPhiK(), ReuseOverlap()], ids=["L2", "L3", "L4"])
def test_levels_equal_level1_with_unchanged_cache(setup, level1, strategy):
    J1, aux1, g1 = level1
    # first epoch (empty cache for level 4: nothing to reuse)
    cache0 = strategy.begin_horizon(_empty(), 5)
    Jf, _, gf = _cost_and_grad(setup, strategy.first, cache0)
    np.testing.assert_allclose(float(Jf), float(J1), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(gf), np.asarray(g1), rtol=1e-10, atol=1e-12)
    # later epoch with the cache of that first epoch and the same weights
    cache = record_cache(aux1.mats, aux1.P, 5)
    Jl, _, gl = _cost_and_grad(setup, strategy.later, cache)
    np.testing.assert_allclose(float(Jl), float(J1), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(gl), np.asarray(g1), rtol=1e-10, atol=1e-12)


def test_later_epochs_read_the_cache(setup, level1):
    """A perturbed cache changes the level-2/3 later-epoch gradient (the cache is really used)."""
    J1, aux1, g1 = level1
    cache = record_cache(aux1.mats, aux1.P, 5)
    bad = cache.replace(Phi=cache.Phi * 1.1, K=cache.K * 0.5)
    for strategy, j_changes in ((FrozenPhi(), False), (FrozenPhiK(), True)):
        J, _, g = _cost_and_grad(setup, strategy.later, bad)
        assert np.linalg.norm(np.asarray(g - g1)) > 1e-3 * np.linalg.norm(np.asarray(g1))
        assert (abs(float(J - J1)) > 1e-6) == j_changes


def test_level4_reuses_overlap_of_previous_horizon(setup, level1):
    """Horizon at k=5 after one at k=3 (U=2): steps 0..N-3 come from the shifted cache.

    With the same weights the previous horizon's predicted state at step 2 is the new
    start state, so the reused matrices are exactly the fresh ones: level 4 == level 1.
    """
    plant, task, policy, params, cfg = setup
    U = 2
    # the previous horizon starts at s_m (sample 3); its step-U state is the new start (sample 5)
    s_m = jnp.array([0.3, 0.1, 0.5, -0.2, 0.0])
    cfgU = MPNCConfig(hidden=8, horizon=U, update=U, epochs=1, alpha=cfg.alpha)
    _, auxU, _ = _cost_and_grad(setup, SDCJacobian().first, _empty(cfgU), s0=s_m, k0=3, cfg=cfgU)
    s_new = auxU.s_final
    _, aux_prev, _ = _cost_and_grad(setup, SDCJacobian().first, _empty(), s0=s_m, k0=3)
    prev_cache = record_cache(aux_prev.mats, aux_prev.P, 3)
    strat = ReuseOverlap()
    cache = strat.begin_horizon(prev_cache, 5)
    np.testing.assert_array_equal(np.asarray(cache.valid), np.arange(N) < N - U)
    J4, aux4, g4 = _cost_and_grad(setup, strat.first, cache, s0=s_new, k0=5)
    J1, aux1, g1 = _cost_and_grad(setup, SDCJacobian().first, _empty(), s0=s_new, k0=5)
    np.testing.assert_allclose(np.asarray(aux4.mats.K), np.asarray(aux1.mats.K), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(float(J4), float(J1), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(g4), np.asarray(g1), rtol=1e-8, atol=1e-10)
    # a cache that does not describe this trajectory is visibly reused (not recomputed)
    stale = strat.begin_horizon(prev_cache.replace(K=prev_cache.K * 0.0), 5)
    J4s, aux4s, _ = _cost_and_grad(setup, strat.first, stale, s0=s_new, k0=5)
    np.testing.assert_array_equal(np.asarray(aux4s.mats.K[: N - U]), 0.0)
    assert np.all(np.abs(np.asarray(aux4s.mats.K[N - U:])) > 0)
    # a cache from a later horizon (negative shift) or a jump beyond N is never reused
    assert not np.any(np.asarray(strat.begin_horizon(prev_cache, 1).valid))
    assert not np.any(np.asarray(strat.begin_horizon(prev_cache, 3 + N).valid))


def test_level3_later_epochs_solve_no_riccati(setup, level1, monkeypatch):
    """Trace-time count of Riccati solves and the SDA while_loop in the traced programs."""
    plant, task, policy, params, cfg = setup
    calls = []
    orig = jac._sdre_solve

    def counting(*a, **kw):
        calls.append(1)
        return orig(*a, **kw)

    monkeypatch.setattr(jac, "_sdre_solve", counting)
    cache = record_cache(level1[1].mats, level1[1].P, 5)

    def traced(rule):
        calls.clear()
        f = lambda p: rollout(plant, task, policy, p, S0, 5, WEIGHTS, SDRE_DESIGN, cfg, rule, cache)
        text = str(jax.make_jaxpr(jax.value_and_grad(f, has_aux=True))(params))
        return len(calls), ("while" in text)

    # one solve call site: the step body (the cost-to-go's P(x_N) is its (N+1)-th evaluation)
    assert traced(FrozenPhiK().first) == (1, True)
    assert traced(FrozenPhiK().later) == (0, False)
    assert traced(FrozenPhi().later) == (1, True)      # level 2 still re-solves K(x_k)
    assert traced(ReuseOverlap().later) == (0, False)


def test_strategy_for_level():
    assert strategy_for_level("accurate") == Exact()
    assert strategy_for_level(3) == FrozenPhiK()
    assert isinstance(strategy_for_level("4"), ReuseOverlap)
    with pytest.raises(ValueError, match="unknown simplification level"):
        strategy_for_level("5")
