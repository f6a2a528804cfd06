"""The MPNC controller (init / plan / act, :class:`mpnc_jax.control.controller.Controller`).

* ``init`` -> :class:`mpnc_jax.mpnc.train.TrainState` (flax weights with a small output
  layer, optimizer state, empty Jacobian cache).
* ``plan`` (every ``update_every = cfg.update`` samples) -> one training update over the
  next ``cfg.horizon`` samples from the current model state ``obs.m`` (E epochs, one compiled
  program); weights, optimizer state and cache carry over to the next update. ``info``:
  ``train_cost_first``, ``train_cost_last`` (J at the first and last epoch),
  ``train_costs (E,)`` and ``train_ok (E,)`` (False where a non-finite cost or gradient
  made that epoch skip its step; the weights then stay finite).
* ``act`` -> eq. 5 with the current weights and the SDRE gain re-solved at the current
  state: ``u = alpha * Nnet(x, e) - (1 - alpha) K(x) e``; ``info``: ``u_net``, ``u_sdre``
  (``-K e``), ``sdre_ok``.
"""
from __future__ import annotations

from typing import Any, Callable

import jax.numpy as jnp

from mpnc_jax import pytree
from mpnc_jax.control.controller import Controller
from mpnc_jax.control.sdre import SDRE
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.mpnc.jacobians import FrozenPhiK, JacobianStrategy
from mpnc_jax.mpnc.optim import Optimizer
from mpnc_jax.mpnc.policy import Policy, composite, concat_features
from mpnc_jax.mpnc.train import (MPNCConfig, StaticTransformation, as_optimizer_value, check_state,
                                 init_train_state, make_update)


class MPNCController(Controller):
    """Model Predictive Neural Control with an SDRE inner law (Wan & Bogdanov).

    Fields: ``policy`` (:class:`Policy`), ``weights`` (:class:`CostWeights`, also the
    SDRE design weights), ``sdre`` (:class:`mpnc_jax.control.sdre.SDRE`), ``cfg``
    (:class:`MPNCConfig`), ``optimizer`` (:class:`~mpnc_jax.mpnc.optim.Optimizer`: a value,
    so equal settings share compiled programs), ``strategy`` (static Jacobian
    strategy). Build with :meth:`create`.
    """

    policy: Policy
    weights: CostWeights
    sdre: SDRE
    cfg: MPNCConfig
    optimizer: Any = None
    strategy: JacobianStrategy = pytree.field(pytree_node=False, default=FrozenPhiK())

    plans = True

    def __post_init__(self):
        if self.update_every != self.cfg.update:
            raise ValueError(f"MPNCController: update_every ({self.update_every}) must equal cfg.update ({self.cfg.update})")
        if self.policy.net.hidden != self.cfg.hidden:
            raise ValueError(f"MPNCController: policy has {self.policy.net.hidden} hidden units, cfg.hidden={self.cfg.hidden}")
        if not isinstance(self.strategy, JacobianStrategy):
            raise ValueError(f"MPNCController: strategy must be a JacobianStrategy object, got {self.strategy!r}")
        if not isinstance(self.optimizer, (Optimizer, StaticTransformation)):
            raise ValueError("MPNCController: optimizer must be an Optimizer or a StaticTransformation "
                             "(use MPNCController.create, which wraps an optax transformation)")

    @classmethod
    def create(cls, plant, weights: CostWeights, cfg: MPNCConfig = MPNCConfig(), *,
               strategy: JacobianStrategy = FrozenPhiK(), optimizer=None,
               features: Callable = concat_features, z_scale=1.0, u_scale=None,
               init_scale: float = 1e-3, fallback_K=None, sdre: SDRE | None = None) -> "MPNCController":
        """Controller for ``plant`` (uses ``n_u`` and the control box).

        ``u_scale`` defaults to half the span of the control box, ``(u_max - u_min) / 2``
        (the network's output in control units; for symmetric limits ``u_limits``);
        ``optimizer``: an :class:`~mpnc_jax.mpnc.optim.Optimizer` (default: delta-bar-delta
        at its default rates; :func:`mpnc_jax.scenario.make_controller` passes rates scaled
        to the scenario's cost) or an optax transformation; ``sdre``: the SDRE design object (default: on
        ``weights`` with ``fallback_K (n_u, n_x)``, used where a Riccati certificate fails).
        """
        if u_scale is None:
            u_scale = 0.5 * (jnp.asarray(plant.u_max) - jnp.asarray(plant.u_min))
        policy = Policy.create(plant.n_u, cfg.hidden, features=features, z_scale=z_scale,
                               u_scale=u_scale, init_scale=init_scale)
        optimizer = Optimizer("delta_bar_delta", {}) if optimizer is None else optimizer
        sdre = SDRE(weights.Q, weights.R, fallback_K) if sdre is None else sdre
        return cls(policy=policy, weights=weights, sdre=sdre, cfg=cfg, optimizer=as_optimizer_value(optimizer),
                   strategy=strategy, update_every=cfg.update)

    def _update(self):
        return make_update(self.policy, self.weights, self.sdre, self.cfg, self.strategy, self.optimizer)

    def init(self, model, task, m0, key):
        check_state(m0, "m0")
        return init_train_state(self.policy, self.optimizer, model, self.cfg, key)

    def plan(self, model, task, state, obs, k):
        state, info = self._update()(model, task, state, obs.m, k)
        return state, {"train_cost_first": info.costs[0], "train_cost_last": info.costs[-1],
                       "train_costs": info.costs, "train_ok": info.ok}

    def act(self, model, task, state, obs, k):
        g = self.sdre.gain(model.sdc, obs.x)
        u_net = self.policy(state.params, obs.x, obs.e)
        u = composite(self.cfg.alpha, u_net, g.K, obs.e)
        return u, state, {"u_net": u_net, "u_sdre": -(g.K @ obs.e), "sdre_ok": g.ok}
