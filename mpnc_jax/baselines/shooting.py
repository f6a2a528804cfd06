"""Ablation: open-loop single-shooting MPC by gradient descent on the control sequence.

The MPNC ablation that drops both the network and the SDRE prior: the decision
variables are the control deviations ``U = (u_0 .. u_{N-1}) (N, n_u)`` of the next
horizon themselves. Per update (``plan``, every ``update_every`` samples) it runs
``epochs`` steps of an optax optimizer on

    J(U) = sum_{j<N} L(e_j, u_j) + [use_cost_to_go] e_N' P(x_N) e_N     (eqs. 3, 4, 10)
    s_{j+1} = plant.step(s_j, u_j),  e_j = task.tracking_error(observe(s_j), k + j)

the same rollout, stage cost, cost-to-go and epoch budget as MPNC, with the gradient
chosen by a small strategy object (:class:`ExactGradient`: ``jax.grad`` through the
truth step, MPNC's accurate level; :class:`SDCGradient`: the level-1 SDC surrogate
VJP ``Phi(x_j)', Gamma(x_j)'`` of :func:`mpnc_jax.mpnc.jacobians.surrogate_step`).
``P(x_N)`` is the SDRE Riccati solution at the predicted terminal state: held
constant in the gradient by :class:`SDCGradient` (as MPNC's surrogate levels do),
differentiated (implicit Riccati VJP) by :class:`ExactGradient`.

Receding horizon with warm start: the sequence found at the previous update is
shifted by the samples elapsed since (the last control repeated at the tail) and
is the starting point of the next update; the optimizer state is re-initialized at
every update (per-entry delta-bar-delta rates belong to horizon positions, which
the shift moves). ``act`` applies ``U[k - k_plan]`` open loop between updates.
A non-finite cost or gradient skips that epoch's step (as in MPNC training).
"""
from __future__ import annotations

import abc
from typing import Any

import jax
import jax.numpy as jnp
import optax
from jax import lax

from mpnc_jax import pytree
from mpnc_jax.control.controller import Controller
from mpnc_jax.control.sdre import SDRE
from mpnc_jax.mpnc.cost import CostWeights, stage_cost, terminal_cost
from mpnc_jax.mpnc.jacobians import surrogate_step
from mpnc_jax.mpnc.optim import delta_bar_delta

__all__ = ["GradientRule", "ExactGradient", "SDCGradient", "ShootingState", "ShootingMPC"]


class GradientRule(pytree.PyTreeNode, abc.ABC):
    """How a shooting rollout is differentiated.

    ``advance(plant, s, u) -> s_next`` (one truth step) and
    ``terminal_P(plant, sdre, x_N) -> P (n_x, n_x)`` (the cost-to-go matrix; by
    default the SDRE solution at ``x_N`` held constant in the gradient).
    """

    @abc.abstractmethod
    def advance(self, plant, s, u): ...

    def terminal_P(self, plant, sdre, xN):
        return lax.stop_gradient(sdre.gain(plant.sdc, lax.stop_gradient(xN)).P)


class ExactGradient(GradientRule):
    """Reverse mode through the truth step and ``P(x_N)`` (MPNC's accurate level)."""

    def advance(self, plant, s, u):
        return plant.step(s, u)

    def terminal_P(self, plant, sdre, xN):
        return sdre.gain(plant.sdc, xN).P


class SDCGradient(GradientRule):
    """Level-1 surrogate: the step's VJP uses ``Phi(x)', Gamma(x)'`` at ``x = observe(s)``."""

    def advance(self, plant, s, u):
        xs = lax.stop_gradient(plant.observe(s))
        Phi, Gamma = plant.sdc(xs)
        return surrogate_step(plant, s, u, Phi, Gamma)


class ShootingState(pytree.PyTreeNode):
    """Controller state: ``U (N, n_u)`` current plan, ``k0 ()`` int32 sample it starts at."""

    U: jax.Array
    k0: jax.Array


class ShootingMPC(Controller):
    """Open-loop shooting MPC (module docstring). Build with :meth:`create`.

    Fields: ``weights`` (eq. 3), ``sdre`` (Q, R, fallback gain: for the terminal
    ``P`` only), static ``horizon``, ``epochs``, ``use_cost_to_go``, ``gradient``
    (a :class:`GradientRule`) and ``optimizer`` (optax); ``update_every`` is the
    update interval U (``1 <= U <= horizon``).
    """

    weights: CostWeights
    sdre: SDRE
    horizon: int = pytree.field(pytree_node=False, default=25)
    epochs: int = pytree.field(pytree_node=False, default=10)
    use_cost_to_go: bool = pytree.field(pytree_node=False, default=True)
    gradient: GradientRule = pytree.field(pytree_node=False, default=SDCGradient())
    optimizer: Any = pytree.field(pytree_node=False, default=None)

    def __post_init__(self):
        for name in ("horizon", "epochs"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"ShootingMPC: {name} must be an integer >= 1, got {v!r}")
        if not 1 <= self.update_every <= self.horizon:
            raise ValueError(f"ShootingMPC: need 1 <= update_every ({self.update_every}) <= horizon ({self.horizon})")
        if not isinstance(self.gradient, GradientRule):
            raise ValueError(f"ShootingMPC: gradient must be a GradientRule object, got {self.gradient!r}")
        if not isinstance(self.optimizer, optax.GradientTransformation):
            raise ValueError("ShootingMPC: optimizer must be an optax.GradientTransformation")

    @classmethod
    def create(cls, weights: CostWeights, *, horizon: int = 25, update: int = 5, epochs: int = 10,
               use_cost_to_go: bool = True, gradient: GradientRule = SDCGradient(),
               optimizer: optax.GradientTransformation | None = None, fallback_K=None) -> "ShootingMPC":
        """Shooting MPC with MPNC's defaults (25/5, 10 epochs, cost-to-go on).

        ``optimizer`` defaults to :func:`delta_bar_delta` with its library defaults;
        pass rates matched to the cost scale (the benchmark does).
        """
        optimizer = delta_bar_delta() if optimizer is None else optimizer
        return cls(weights, SDRE(weights.Q, weights.R, fallback_K), horizon=int(horizon), epochs=int(epochs),
                   use_cost_to_go=bool(use_cost_to_go), gradient=gradient, optimizer=optimizer,
                   update_every=int(update))

    # ------------------------------------------------------------------ pieces

    def horizon_cost(self, plant, task, U, s, k):
        """``J(U)`` (scalar) from truth state ``s (n_state,)`` at sample ``k``; ``U (N, n_u)``."""
        k = jnp.asarray(k, jnp.int32)

        def body(s, inp):
            j, u = inp
            e = task.tracking_error(plant.observe(s), k + j)
            return self.gradient.advance(plant, s, u), stage_cost(plant, self.weights, e, u)

        sN, stage = lax.scan(body, s, (jnp.arange(self.horizon, dtype=jnp.int32), U))
        J = jnp.sum(stage)
        if self.use_cost_to_go:   # static switch
            xN = plant.observe(sN)
            P = self.gradient.terminal_P(plant, self.sdre, xN)
            J = J + terminal_cost(P, task.tracking_error(xN, k + self.horizon))
        return J

    def optimize(self, plant, task, U, s, k):
        """``epochs`` optimizer steps from ``U``: returns ``(U_new, costs (E,), ok (E,))``.

        ``costs[i]`` is ``J`` before step ``i``; ``ok[i]`` False where the step was skipped.
        """
        opt_state = self.optimizer.init(U)

        def epoch(carry, _):
            U, opt_state = carry
            J, g = jax.value_and_grad(self.horizon_cost, argnums=2)(plant, task, U, s, k)
            upd, new_opt = self.optimizer.update(g, opt_state, U)
            ok = jnp.isfinite(J) & jnp.all(jnp.isfinite(g))
            U = jnp.where(ok, U + upd, U)
            opt_state = jax.tree.map(lambda n, o: jnp.where(ok, n, o), new_opt, opt_state)
            return (U, opt_state), (J, ok)

        (U, _), (Js, oks) = lax.scan(epoch, (U, opt_state), None, length=self.epochs)
        return U, Js, oks

    # ------------------------------------------------------------------ protocol

    def init(self, plant, task, s0, key):
        del key
        s0 = jnp.asarray(s0)
        return ShootingState(jnp.zeros((self.horizon, plant.n_u), s0.dtype), jnp.zeros((), jnp.int32))

    def plan(self, plant, task, state, s, k):
        k = jnp.asarray(k, jnp.int32)
        N = self.horizon
        d = k - state.k0
        src = jnp.clip(jnp.arange(N, dtype=jnp.int32) + d, 0, N - 1)
        U0 = state.U[src]
        U, Js, oks = self.optimize(plant, task, U0, s, k)
        return ShootingState(U, k), {"train_cost_first": Js[0], "train_cost_last": Js[-1],
                                     "train_costs": Js, "train_ok": oks}

    def act(self, plant, task, state, s, k):
        i = jnp.clip(jnp.asarray(k, jnp.int32) - state.k0, 0, self.horizon - 1)
        return state.U[i], state, {}
