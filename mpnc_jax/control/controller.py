"""The controller interface that closed-loop flights drive.

A controller is a frozen pytree with three pure functions, in the init/update
style of optax:

* ``init(plant, task, s0, key) -> state``: controller state (weights, caches, ...).
* ``plan(plant, task, state, s, k) -> (state, info)``: called every
  ``update_every`` samples before acting (MPNC trains over its horizon here;
  feedback laws return the state unchanged).
* ``act(plant, task, state, s, k) -> (u, state, info)``: the control deviation
  ``u (n_u,)`` from ``plant.u_trim`` at sample ``k`` for truth state ``s``.

``plant`` is the controller's *model* of the world (what it may simulate and
linearize); the flight's truth plant can differ (disturbances, uncertainty).
``info`` values are pytrees of arrays with fixed shapes so that they stack under
``lax.scan``.
"""
from __future__ import annotations

import abc

from mpnc_jax import pytree


class Controller(pytree.PyTreeNode, abc.ABC, kw_only=True):
    """Abstract controller; see the module docstring for the protocol."""

    update_every: int = pytree.field(pytree_node=False, default=1)

    @abc.abstractmethod
    def init(self, plant, task, s0, key): ...

    def plan(self, plant, task, state, s, k):
        return state, {}

    @abc.abstractmethod
    def act(self, plant, task, state, s, k): ...
