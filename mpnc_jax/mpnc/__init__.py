"""Model Predictive Neural Control (Wan & Bogdanov): network, cost, Jacobian strategies, training.

Public API:

* :class:`Policy`, :class:`MLP`, :func:`composite`, :func:`concat_features`,
* :class:`CostWeights`, :func:`stage_cost`, :func:`terminal_cost` (``cost``)
* :class:`Exact`, :class:`SDCJacobian`, :class:`FrozenPhi`, :class:`FrozenPhiK`,
  :class:`ReuseOverlap`, :func:`strategy_for_level`, :class:`JacobianCache` (``jacobians``)
* :func:`rollout` (``rollout``)
* :class:`MPNCConfig`, :class:`TrainState`, :func:`train_horizon`, :func:`make_update` (``train``)
* :func:`delta_bar_delta`, :func:`scale_by_delta_bar_delta` (``optim``)
* :class:`MPNCController` (``controller``)
"""
from mpnc_jax.mpnc.controller import MPNCController
from mpnc_jax.mpnc.cost import CostWeights, stage_cost, terminal_cost
from mpnc_jax.mpnc.jacobians import (
    Exact, FrozenPhi, FrozenPhiK, JacobianCache, JacobianStrategy, ReuseOverlap, SDCJacobian,
    init_cache, strategy_for_level,
)
from mpnc_jax.mpnc.optim import DeltaBarDeltaState, delta_bar_delta, scale_by_delta_bar_delta
from mpnc_jax.mpnc.policy import MLP, Policy, composite, concat_features
from mpnc_jax.mpnc.rollout import RolloutAux, rollout
from mpnc_jax.mpnc.train import MPNCConfig, TrainState, UpdateInfo, init_train_state, make_update, train_horizon

__all__ = [
    "MPNCController", "CostWeights", "stage_cost", "terminal_cost",
    "Exact", "SDCJacobian", "FrozenPhi", "FrozenPhiK", "ReuseOverlap", "JacobianStrategy",
    "JacobianCache", "init_cache", "strategy_for_level",
    "DeltaBarDeltaState", "delta_bar_delta", "scale_by_delta_bar_delta",
    "MLP", "Policy", "composite", "concat_features",
    "RolloutAux", "rollout", "MPNCConfig", "TrainState", "UpdateInfo", "init_train_state",
    "make_update", "train_horizon",
]
