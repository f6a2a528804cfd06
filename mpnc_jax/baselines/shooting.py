"""Ablation: open-loop single-shooting MPC by gradient descent on the control sequence.

The MPNC ablation that drops both the network and the SDRE prior: the decision
variables are the control deviations ``U = (u_0 .. u_{N-1}) (N, n_u)`` of the next
horizon themselves. Per update (``plan``, every ``update_every`` samples) it runs
``epochs`` steps of an optax optimizer on

    J(U) = sum_{j<N} L(e_j, u_j) + [use_cost_to_go] e_N' P(x_N) e_N     (eqs. 3, 4, 10)
    s_{j+1} = plant.step(s_j, u_j),  e_j = task.tracking_error(observe(s_j), k + j)

the same rollout, stage cost, cost-to-go and epoch budget as MPNC, with the gradient
chosen by MPNC's own Jacobian strategy objects (:mod:`mpnc_jax.mpnc.jacobians`; their
first-epoch rule): :class:`~mpnc_jax.mpnc.jacobians.Exact` (``jax.grad`` through the
truth step and the implicit Riccati VJP of ``P(x_N)``, MPNC's accurate level) or
:class:`~mpnc_jax.mpnc.jacobians.SDCJacobian` (the level-1 SDC surrogate VJP
``Phi(x_j)', Gamma(x_j)'``, ``P(x_N)`` held constant in the gradient). The later
levels' caching rules have no meaning here (nothing is cached across epochs).

Receding horizon with warm start: the sequence found at the previous update is
shifted by the samples elapsed since (the last control repeated at the tail) and
is the starting point of the next update; the optimizer state is re-initialized at
every update (per-entry delta-bar-delta rates belong to horizon positions, which
the shift moves). ``act`` applies ``U[k - k_plan]`` open loop between updates.
A non-finite cost or gradient skips that epoch's step (as in MPNC training).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jax import lax

from mpnc_jax import pytree
from mpnc_jax.control.controller import Controller, check_receding_horizon
from mpnc_jax.control.sdre import SDRE
from mpnc_jax.mpnc.cost import CostWeights, stage_cost, terminal_cost
from mpnc_jax.mpnc.jacobians import Exact, JacobianStrategy, SDCJacobian, StepMatrices
from mpnc_jax.mpnc.optim import Optimizer
from mpnc_jax.mpnc.train import as_optimizer_value

__all__ = ["ShootingState", "ShootingMPC"]


class ShootingState(pytree.PyTreeNode):
    """Controller state: ``U (N, n_u)`` current plan, ``k0 ()`` int32 sample it starts at."""

    U: jax.Array
    k0: jax.Array


class ShootingMPC(Controller):
    """Open-loop shooting MPC (module docstring). Build with :meth:`create`.

    Fields: ``weights`` (eq. 3), ``sdre`` (Q, R, fallback gain: for the terminal
    ``P`` only), ``optimizer`` (an :class:`~mpnc_jax.mpnc.optim.Optimizer` value or a
    wrapped optax transformation), static ``horizon``, ``epochs``, ``use_cost_to_go``,
    ``strategy`` (:class:`~mpnc_jax.mpnc.jacobians.Exact` or ``SDCJacobian``);
    ``update_every`` is the update interval U (``1 <= U <= horizon``).
    """

    weights: CostWeights
    sdre: SDRE
    horizon: int = pytree.field(pytree_node=False, default=25)
    epochs: int = pytree.field(pytree_node=False, default=10)
    use_cost_to_go: bool = pytree.field(pytree_node=False, default=True)
    optimizer: Any = None
    strategy: JacobianStrategy = pytree.field(pytree_node=False, default=SDCJacobian())

    plans = True

    def __post_init__(self):
        check_receding_horizon(self, "ShootingMPC", ("horizon", "epochs"))
        if not isinstance(self.strategy, (Exact, SDCJacobian)):
            raise ValueError(f"ShootingMPC: strategy must be Exact() or SDCJacobian(), got {self.strategy!r}")

    @classmethod
    def create(cls, weights: CostWeights, *, horizon: int = 25, update: int = 5, epochs: int = 10,
               use_cost_to_go: bool = True, strategy: JacobianStrategy = SDCJacobian(),
               optimizer=None, fallback_K=None) -> "ShootingMPC":
        """Shooting MPC with MPNC's defaults (25/5, 10 epochs, cost-to-go on).

        ``optimizer`` (an :class:`~mpnc_jax.mpnc.optim.Optimizer` or an optax
        transformation) defaults to delta-bar-delta with its library defaults; pass
        rates matched to the cost scale (the benchmark does).
        """
        optimizer = Optimizer("delta_bar_delta", {}) if optimizer is None else optimizer
        return cls(weights=weights, sdre=SDRE(weights.Q, weights.R, fallback_K), optimizer=as_optimizer_value(optimizer),
                   horizon=int(horizon), epochs=int(epochs), use_cost_to_go=bool(use_cost_to_go), strategy=strategy,
                   update_every=int(update))

    # ------------------------------------------------------------------ pieces

    def horizon_cost(self, plant, task, U, s, k):
        """``J(U)`` (scalar) from model state ``s (n_state,)`` at sample ``k``; ``U (N, n_u)``.

        Steps advance through ``strategy.first.advance`` (the exact truth step, or the
        SDC surrogate VJP on ``Phi, Gamma = sdc(x)`` held constant); the terminal ``P``
        is ``strategy.first.matrices(...)`` at ``x_N``.
        """
        k = jnp.asarray(k, jnp.int32)
        rule = self.strategy.first
        K0 = jnp.zeros((plant.n_u, plant.n_x))

        def body(s, inp):
            j, u = inp
            x = plant.observe(s)
            e = task.tracking_error(x, k + j)
            Phi, Gamma = plant.sdc(lax.stop_gradient(x))
            return rule.advance(plant, s, u, StepMatrices(Phi, Gamma, K0)), stage_cost(plant, self.weights, e, u)

        sN, stage = lax.scan(body, s, (jnp.arange(self.horizon, dtype=jnp.int32), U))
        J = jnp.sum(stage)
        if self.use_cost_to_go:   # static switch
            xN = plant.observe(sN)
            dummy = StepMatrices(jnp.zeros((plant.n_x, plant.n_x)), jnp.zeros((plant.n_x, plant.n_u)), K0)
            _, P = rule.matrices(plant, self.sdre, xN, dummy, jnp.zeros((), bool), jnp.zeros((plant.n_x, plant.n_x)))
            J = J + terminal_cost(P, task.tracking_error(xN, k + self.horizon))
        return J

    def optimize(self, plant, task, U, s, k):
        """``epochs`` optimizer steps from ``U``: returns ``(U_new, costs (E,), ok (E,))``.

        ``costs[i]`` is ``J`` before step ``i``; ``ok[i]`` False where the step was skipped.
        """
        tx = self.optimizer.build()
        opt_state = tx.init(U)

        def epoch(carry, _):
            U, opt_state = carry
            J, g = jax.value_and_grad(self.horizon_cost, argnums=2)(plant, task, U, s, k)
            upd, new_opt = tx.update(g, opt_state, U)
            ok = jnp.isfinite(J) & jnp.all(jnp.isfinite(g))
            U = jnp.where(ok, U + upd, U)
            opt_state = jax.tree.map(lambda n, o: jnp.where(ok, n, o), new_opt, opt_state)
            return (U, opt_state), (J, ok)

        (U, _), (Js, oks) = lax.scan(epoch, (U, opt_state), None, length=self.epochs)
        return U, Js, oks

    # ------------------------------------------------------------------ protocol

    def init(self, plant, task, m0, key):
        del key
        m0 = jnp.asarray(m0)
        return ShootingState(jnp.zeros((self.horizon, plant.n_u), m0.dtype), jnp.zeros((), jnp.int32))

    def plan(self, plant, task, state, obs, k):
        s = obs.m
        k = jnp.asarray(k, jnp.int32)
        N = self.horizon
        d = k - state.k0
        src = jnp.clip(jnp.arange(N, dtype=jnp.int32) + d, 0, N - 1)
        U0 = state.U[src]
        U, Js, oks = self.optimize(plant, task, U0, s, k)
        return ShootingState(U, k), {"train_cost_first": Js[0], "train_cost_last": Js[-1],
                                     "train_costs": Js, "train_ok": oks}

    def act(self, plant, task, state, obs, k):
        i = jnp.clip(jnp.asarray(k, jnp.int32) - state.k0, 0, self.horizon - 1)
        return state.U[i], state, {}
