"""The MPNC controller (init / plan / act, :class:`mpnc_jax.control.controller.Controller`).

* ``init`` -> :class:`mpnc_jax.mpnc.train.TrainState` (flax weights with a small output
  layer, optimizer state, empty Jacobian cache).
* ``plan`` (every ``update_every = cfg.update`` samples) -> one training update over the
  next ``cfg.horizon`` samples from the current truth state (E epochs, one compiled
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

import jax
import optax

from mpnc_jax import pytree
from mpnc_jax.control.controller import Controller
from mpnc_jax.control.sdre import SDRE
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.mpnc.jacobians import FrozenPhiK, JacobianStrategy
from mpnc_jax.mpnc.optim import delta_bar_delta
from mpnc_jax.mpnc.policy import Policy, composite, concat_features
from mpnc_jax.mpnc.train import MPNCConfig, check_state, init_train_state, make_update


class MPNCController(Controller):
    """Model Predictive Neural Control with an SDRE inner law (Wan & Bogdanov).

    Fields: ``policy`` (:class:`Policy`), ``weights`` (:class:`CostWeights`, also the
    SDRE design weights), ``sdre`` (:class:`mpnc_jax.control.sdre.SDRE`), ``cfg``
    (:class:`MPNCConfig`), ``strategy`` (static Jacobian strategy), ``optimizer``
    (static optax transformation). Build with :meth:`create`.
    """

    policy: Policy
    weights: CostWeights
    sdre: SDRE
    cfg: MPNCConfig
    strategy: JacobianStrategy = pytree.field(pytree_node=False, default=FrozenPhiK())
    optimizer: Any = pytree.field(pytree_node=False, default=None)

    def __post_init__(self):
        if self.update_every != self.cfg.update:
            raise ValueError(f"MPNCController: update_every ({self.update_every}) must equal cfg.update ({self.cfg.update})")
        if self.policy.net.hidden != self.cfg.hidden:
            raise ValueError(f"MPNCController: policy has {self.policy.net.hidden} hidden units, cfg.hidden={self.cfg.hidden}")
        if not isinstance(self.strategy, JacobianStrategy):
            raise ValueError(f"MPNCController: strategy must be a JacobianStrategy object, got {self.strategy!r}")
        if not isinstance(self.optimizer, optax.GradientTransformation):
            raise ValueError("MPNCController: optimizer must be an optax.GradientTransformation")

    @classmethod
    def create(cls, plant, weights: CostWeights, cfg: MPNCConfig = MPNCConfig(), *,
               strategy: JacobianStrategy = FrozenPhiK(), optimizer: optax.GradientTransformation | None = None,
               features: Callable = concat_features, z_scale=1.0, u_scale=None,
               init_scale: float = 1e-3, fallback_K=None) -> "MPNCController":
        """Controller for ``plant`` (uses ``n_u``, ``u_limits``).

        ``u_scale`` defaults to ``plant.u_limits`` (network output in control units);
        ``optimizer`` defaults to :func:`delta_bar_delta`; ``fallback_K (n_u, n_x)``
        is the SDRE's gain where a Riccati certificate fails (NaN otherwise).
        """
        u_scale = plant.u_limits if u_scale is None else u_scale
        policy = Policy.create(plant.n_u, cfg.hidden, features=features, z_scale=z_scale,
                               u_scale=u_scale, init_scale=init_scale)
        optimizer = delta_bar_delta() if optimizer is None else optimizer
        return cls(policy, weights, SDRE(weights.Q, weights.R, fallback_K), cfg,
                   strategy=strategy, optimizer=optimizer, update_every=cfg.update)

    def _update(self):
        return make_update(self.policy, self.weights, self.sdre, self.cfg, self.strategy, self.optimizer)

    def init(self, plant, task, s0, key):
        check_state(s0, "s0")
        return init_train_state(self.policy, self.optimizer, plant, self.cfg, key)

    def plan(self, plant, task, state, s, k):
        state, info = self._update()(plant, task, state, s, k)
        return state, {"train_cost_first": info.costs[0], "train_cost_last": info.costs[-1],
                       "train_costs": info.costs, "train_ok": info.ok}

    def act(self, plant, task, state, s, k):
        x = plant.observe(s)
        e = task.tracking_error(x, k)
        g = self.sdre.gain(plant.sdc, x)
        u_net = self.policy(state.params, x, e)
        u = composite(self.cfg.alpha, u_net, g.K, e)
        return u, state, {"u_net": u_net, "u_sdre": -(g.K @ e), "sdre_ok": g.ok}
