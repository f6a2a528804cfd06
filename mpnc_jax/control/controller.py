"""The controller interface that closed-loop flights drive.

A controller is a frozen pytree with three pure functions, in the init/update
style of optax:

* ``init(model, task, m0, key) -> state``: controller state (weights, caches, ...)
  from the initial *model* state ``m0`` (``model.n_state``).
* ``plan(model, task, state, obs, k) -> (state, info)``: called every
  ``update_every`` samples before acting (MPNC trains over its horizon here;
  feedback laws return the state unchanged). Only controllers with
  ``plans = True`` do anything here; drivers use that to choose how to run them.
* ``act(model, task, state, obs, k) -> (u, state, info)``: the control deviation
  ``u (n_u,)`` from ``model.u_trim`` at sample ``k``.

``obs`` is an :class:`Observation`, computed once per sample by the flight driver:
the model state the truth plant lets a controller know (``truth.measure(s)``),
the controller-space state ``x = model.observe(m)``, the desired state and the
tracking error. A controller never sees the truth state, nor wind or filter
states. ``model`` is the controller's *model* of the world (what it may simulate
and linearize); the flight's truth plant can differ (disturbances, uncertainty).
``info`` values are pytrees of arrays with fixed shapes so that they stack under
``lax.scan``.
"""
from __future__ import annotations

import abc
from typing import NamedTuple

import jax

from mpnc_jax import pytree


class Observation(NamedTuple):
    """What a controller knows at one sample (see the module docstring).

    m: (model.n_state,) model state; x: (n_x,) controller-space state;
    x_des: (n_x,) desired state; e: (n_x,) tracking error ``task.error(x, x_des)``.
    """

    m: jax.Array
    x: jax.Array
    x_des: jax.Array
    e: jax.Array


def observe(model, task, m: jax.Array, k) -> Observation:
    """The :class:`Observation` of model state ``m`` at sample ``k`` (pure; jit/vmap it)."""
    x = model.observe(m)
    x_des = task.desired(x, k)
    return Observation(m, x, x_des, task.error(x, x_des))


def check_receding_horizon(ctrl, owner: str, counts=("horizon",)) -> None:
    """``ValueError`` unless every attribute of ``ctrl`` named in ``counts`` is an ``int >= 1``
    (a bool is refused) and ``1 <= ctrl.update_every <= ctrl.horizon``; messages start with
    ``owner`` (for the ``__post_init__`` of receding-horizon controllers)."""
    for name in counts:
        v = getattr(ctrl, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{owner}: {name} must be an integer >= 1, got {v!r}")
    if not 1 <= ctrl.update_every <= ctrl.horizon:
        raise ValueError(f"{owner}: need 1 <= update_every ({ctrl.update_every}) <= horizon ({ctrl.horizon})")


class Controller(pytree.PyTreeNode, abc.ABC, kw_only=True):
    """Abstract controller; see the module docstring for the protocol."""

    update_every: int = pytree.field(pytree_node=False, default=1)

    #: True for controllers whose ``plan`` does work (drivers then run plan and act as
    #: separate programs, to measure each update's latency).
    plans = False

    @abc.abstractmethod
    def init(self, model, task, m0, key): ...

    def plan(self, model, task, state, obs: Observation, k):
        return state, {}

    @abc.abstractmethod
    def act(self, model, task, state, obs: Observation, k): ...
