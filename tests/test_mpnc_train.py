"""MPNC training update and controller: validation, compile-once, closed-loop benefit.

The closed-loop reference is SDRE alone written out here with scipy's DARE
(``u = -K(x) e`` re-solved every sample); the plant is the hidden-actuator-lag
plant of test_mpnc_jacobians.py, whose SDC design model ignores the lag.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import scipy.linalg

from mpnc_jax.mpnc import (
    FrozenPhiK, MPNCConfig, MPNCController, ReuseOverlap, SDCJacobian, delta_bar_delta,
    init_train_state, make_update, stage_cost,
)
from mpnc_jax.control.controller import observe
from mpnc_jax.control.sdre import SDRE
from test_mpnc_jacobians import WEIGHTS, WavyTask, make_plant

S0 = jnp.array([0.8, 0.0, -0.5, 0.4, 0.0])
T = 50
TRACES = []


class CountingTask(WavyTask):
    """WavyTask that records every time JAX traces ``desired`` (eager calls are not counted)."""

    def desired(self, x, k):
        if isinstance(x, jax.core.Tracer):
            TRACES.append(1)
        return super().desired(x, k)


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize("kw, msg", [
    (dict(horizon=4, update=5), "horizon"),
    (dict(alpha=1.5), "alpha"),
    (dict(alpha=-0.1), "alpha"),
    (dict(alpha=float("nan")), "alpha"),
    (dict(epochs=0), "epochs"),
    (dict(hidden=0), "hidden"),
    (dict(horizon=2.5), "horizon"),
])
def test_config_rejects_bad_values(kw, msg):
    with pytest.raises(ValueError, match=msg):
        MPNCConfig(**kw)


def test_config_alpha_is_a_leaf_and_counts_static():
    cfg = MPNCConfig(alpha=0.3)
    leaves, treedef = jax.tree.flatten(cfg)
    assert leaves == [0.3]
    assert jax.tree.unflatten(treedef, [jnp.asarray(0.6)]).horizon == 25
    jax.jit(lambda c: c.alpha * 2)(cfg)         # tracing alpha does not trip validation


def test_nonfinite_state_and_bad_objects_rejected():
    plant, task = make_plant(), WavyTask()
    cfg = MPNCConfig(hidden=4, horizon=4, update=2, epochs=2)
    ctrl = MPNCController.create(plant, WEIGHTS, cfg)
    with pytest.raises(ValueError, match="non-finite"):
        ctrl.init(plant, task, S0.at[2].set(jnp.nan), jax.random.PRNGKey(0))
    state = ctrl.init(plant, task, S0, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="non-finite"):
        ctrl.plan(plant, task, state, observe(plant, task, S0.at[0].set(jnp.inf), 0), 0)
    with pytest.raises(ValueError, match="JacobianStrategy"):
        make_update(ctrl.policy, WEIGHTS, ctrl.sdre, cfg, "3", optax.sgd(0.1))
    with pytest.raises(ValueError, match="JacobianStrategy"):
        MPNCController.create(plant, WEIGHTS, cfg, strategy=3)
    with pytest.raises(ValueError, match="update_every"):
        ctrl.replace(update_every=3)


# --------------------------------------------------------------------------- the update


@jax.jit
def _cost_and_step(plant, task, s, u, k):
    """Closed-loop bookkeeping: eq. 3 stage cost at sample k, then the truth step."""
    e = task.tracking_error(plant.observe(s), k)
    return stage_cost(plant, WEIGHTS, e, u), plant.step(s, u)


@pytest.fixture(scope="module")
def l3_flight():
    """A closed-loop MPNC flight at level 3 (hidden 16, N=10, U=2, E=5, delta-bar-delta)."""
    plant, task = make_plant(), CountingTask()
    cfg = MPNCConfig(hidden=16, horizon=10, update=2, epochs=5, alpha=0.7)
    ctrl = MPNCController.create(plant, WEIGHTS, cfg, strategy=FrozenPhiK(), optimizer=delta_bar_delta(1e-2))
    state = ctrl.init(plant, task, S0, jax.random.PRNGKey(0))
    act = jax.jit(lambda st, s, k: ctrl.act(plant, task, st, observe(plant, task, s, k), k))
    TRACES.clear()
    s, total, infos, traces_after_first = S0, 0.0, [], None
    for k in range(T):
        if k % ctrl.update_every == 0:
            state, info = ctrl.plan(plant, task, state, observe(plant, task, s, k), k)
            infos.append(jax.tree.map(np.asarray, info))
        u, state, _ = act(state, s, k)
        c, s = _cost_and_step(plant, task, s, u, k)
        total += float(c)
        if traces_after_first is None:
            traces_after_first = len(TRACES)
    return dict(total=total, infos=infos, traces_first=traces_after_first, traces_end=len(TRACES),
                state=state, s_end=s)


def _sdre_alone_cost():
    """Reference closed loop: SDRE alone, K(x) from scipy's DARE on the plant's SDC pair."""
    plant, task = make_plant(), WavyTask()
    Q, R = np.asarray(WEIGHTS.Q), np.asarray(WEIGHTS.R)
    s, total = S0, 0.0
    for k in range(T):
        x = plant.observe(s)
        e = task.tracking_error(x, k)
        Phi, Gamma = (np.asarray(M) for M in plant.sdc(x))
        P = scipy.linalg.solve_discrete_are(Phi, Gamma, Q, R)
        K = np.linalg.solve(R + Gamma.T @ P @ Gamma, Gamma.T @ P @ Phi)
        c, s = _cost_and_step(plant, task, s, jnp.asarray(-K @ np.asarray(e)), k)
        total += float(c)
    return total


def test_update_compiles_once(l3_flight):
    """After the first plan+act, 24 more updates with new s, k, weights trace nothing."""
    assert l3_flight["traces_first"] > 0
    assert l3_flight["traces_end"] == l3_flight["traces_first"]
    assert len(l3_flight["infos"]) == T // 2


def test_training_lowers_cost_within_updates(l3_flight):
    first = np.array([i["train_cost_first"] for i in l3_flight["infos"]])
    last = np.array([i["train_cost_last"] for i in l3_flight["infos"]])
    assert np.all(np.isfinite(first)) and np.all(np.isfinite(last))
    assert all(bool(np.all(i["train_ok"])) for i in l3_flight["infos"])
    assert l3_flight["infos"][0]["train_costs"].shape == (5,)
    # the first update starts from the (weakened, alpha = 0.7) SDRE: training must cut its cost
    assert last[0] < 0.8 * first[0], (first[0], last[0])
    assert np.median(last / first) < 1.0


def _mpnc_flight_cost(seed: int) -> float:
    """Closed-loop cost of the l3_flight configuration with network seed ``seed``."""
    plant, task = make_plant(), WavyTask()
    cfg = MPNCConfig(hidden=16, horizon=10, update=2, epochs=5, alpha=0.7)
    ctrl = MPNCController.create(plant, WEIGHTS, cfg, strategy=FrozenPhiK(), optimizer=delta_bar_delta(1e-2))
    state = ctrl.init(plant, task, S0, jax.random.PRNGKey(seed))
    act = jax.jit(lambda st, s, k: ctrl.act(plant, task, st, observe(plant, task, s, k), k))
    s, total = S0, 0.0
    for k in range(T):
        if k % ctrl.update_every == 0:
            state, _ = ctrl.plan(plant, task, state, observe(plant, task, s, k), k)
        u, state, _ = act(state, s, k)
        c, s = _cost_and_step(plant, task, s, u, k)
        total += float(c)
    return total


def test_mpnc_beats_sdre_alone_in_closed_loop(l3_flight):
    # The claim is that MPNC improves on SDRE alone. Its bar is that claim (ratio < 1), not a
    # margin read off an observed run; it must hold for every one of three network seeds.
    sdre = _sdre_alone_cost()
    costs = [l3_flight["total"]] + [_mpnc_flight_cost(seed) for seed in (1, 2)]
    assert all(c < sdre for c in costs), (costs, sdre)


def test_weights_carry_over_and_alpha_zero_is_sdre(l3_flight):
    """alpha = 0 makes the composite law the SDRE law whatever the weights (eq. 5 limit)."""
    plant, task = make_plant(), WavyTask()
    cfg0 = MPNCConfig(hidden=16, horizon=10, update=2, epochs=5, alpha=0.0)
    ctrl0 = MPNCController.create(plant, WEIGHTS, cfg0)
    s, k = l3_flight["s_end"], T
    u0, _, info = ctrl0.act(plant, task, l3_flight["state"], observe(plant, task, s, k), k)
    x = plant.observe(s)
    Phi, Gamma = (np.asarray(M) for M in plant.sdc(x))
    Q, R = np.asarray(WEIGHTS.Q), np.asarray(WEIGHTS.R)
    P = scipy.linalg.solve_discrete_are(Phi, Gamma, Q, R)
    K = np.linalg.solve(R + Gamma.T @ P @ Gamma, Gamma.T @ P @ Phi)
    np.testing.assert_allclose(np.asarray(u0), -K @ np.asarray(task.tracking_error(x, k)), rtol=1e-9)
    assert np.linalg.norm(np.asarray(info["u_net"])) > 0     # trained weights are non-trivial


# The accurate level shares the single-scan training path with level 1 (first rule ==
# later rule); its gradient is checked against finite differences in test_mpnc_jacobians.py,
# so it is left out here to save its ~10 s compile.
@pytest.mark.parametrize("strategy, opt", [(SDCJacobian(), optax.adam(1e-2)), (ReuseOverlap(), delta_bar_delta(1e-2))],
                         ids=["L1-adam", "L4-dbd"])
def test_other_levels_train(strategy, opt):
    """One update at levels 1 and 4 (any optax optimizer): finite, epochs lower the horizon cost."""
    plant, task = make_plant(), WavyTask()
    cfg = MPNCConfig(hidden=8, horizon=6, update=2, epochs=4, alpha=0.7)
    policy = MPNCController.create(plant, WEIGHTS, cfg).policy
    update = make_update(policy, WEIGHTS, SDRE(WEIGHTS.Q, WEIGHTS.R), cfg, strategy, opt)
    state = init_train_state(policy, opt, plant, cfg, jax.random.PRNGKey(1))
    state, info = update(plant, task, state, S0, 0)
    state, info2 = update(plant, task, state, S0, 2)
    costs = np.asarray(info.costs)
    assert np.all(np.isfinite(costs)) and np.all(np.isfinite(np.asarray(info2.costs)))
    assert costs[-1] < costs[0], costs
    assert bool(jnp.all(state.cache.valid)) and int(state.cache.k0) == 2


class NanTask(WavyTask):
    """A target that becomes NaN from sample ``nan_from`` on (a leaf: one program for all values)."""

    nan_from: float = 3.0

    def desired(self, x, k):
        return jnp.where(k >= self.nan_from, jnp.nan, super().desired(x, k))


def test_nonfinite_cost_skips_steps_and_keeps_weights_finite():
    plant = make_plant()
    cfg = MPNCConfig(hidden=4, horizon=4, update=2, epochs=3)
    opt = optax.sgd(0.1)
    policy = MPNCController.create(plant, WEIGHTS, cfg).policy
    update = make_update(policy, WEIGHTS, SDRE(WEIGHTS.Q, WEIGHTS.R), cfg, SDCJacobian(), opt)
    state0 = init_train_state(policy, opt, plant, cfg, jax.random.PRNGKey(2))
    state, info = update(plant, NanTask(), state0, S0, 0)
    assert not np.any(np.isfinite(np.asarray(info.costs))) and not np.any(np.asarray(info.ok))
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), state.params, state0.params)
    state, info = update(plant, NanTask(nan_from=1e9), state0, S0, 0)   # same program, finite target
    assert np.all(np.asarray(info.ok)) and np.all(np.isfinite(np.asarray(info.costs)))
