"""The plant interface shared by every system, controller and trainer.

A plant is a frozen pytree. Shapes and counts are static fields; arrays
(trim, limits, parameters) are leaves, so a plant can be vmapped over (e.g. a
batch of perturbed masses) and passed through ``jit`` as an argument.

Conventions (see ARCHITECTURE.md):

* ``s``: truth state, shape ``(n_state,)``.
* ``x = observe(s)``: controller-space state, shape ``(n_x,)``.
* ``u``: control *deviation* from ``u_trim``, shape ``(n_u,)``. The commanded
  control is ``u_trim + u``, saturated at ``+-u_limits`` inside ``step``.
* ``sdc(x) -> (Phi, Gamma)``: discrete-time state-dependent-coefficient design
  model in controller space, ``Phi (n_x, n_x)``, ``Gamma (n_x, n_u)``, such that
  the design model reads ``x+ ~= Phi(x) x + Gamma(x) u``.
"""
from __future__ import annotations

import abc

import jax
import jax.numpy as jnp

from mpnc_jax import pytree


class Plant(pytree.PyTreeNode, abc.ABC):
    """Abstract discrete-time plant with an SDC design model in controller space."""

    # Required attributes of a concrete plant (static fields or properties):
    #   n_state, n_x, n_u: int; dt: float (s);
    #   u_trim, u_limits: arrays (n_u,) in the control's units.

    @abc.abstractmethod
    def step(self, s: jax.Array, u: jax.Array) -> jax.Array:
        """Truth step over one sample ``dt`` with zero-order-hold control deviation ``u``."""

    @abc.abstractmethod
    def observe(self, s: jax.Array) -> jax.Array:
        """Controller-space state ``x`` (n_x,) read off the truth state ``s``."""

    @abc.abstractmethod
    def sdc(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Discrete SDC pair ``(Phi(x), Gamma(x))`` of the design model."""

    def commanded(self, u: jax.Array) -> jax.Array:
        """Absolute commanded control ``u_trim + u`` after saturation at ``+-u_limits``."""
        return jnp.clip(self.u_trim + u, -self.u_limits, self.u_limits)

    def u_over(self, u: jax.Array) -> jax.Array:
        """Eq. 3 overshoot: amount by which ``u_trim + u`` exceeds the limits (0 inside)."""
        c = self.u_trim + u
        return c - jnp.clip(c, -self.u_limits, self.u_limits)


class Task(pytree.PyTreeNode, abc.ABC):
    """What the plant must track: desired state and tracking error, in controller space.

    ``desired(x, k)`` returns ``x_des (n_x,)`` at sample ``k`` (an int or traced int),
    possibly depending on the current state (the helicopter projects the target
    into the body frame, eq. 14). ``error(x, x_des)`` returns ``e (n_x,)``, by
    default ``x - x_des``; tasks with angles override it to wrap them.
    """

    @abc.abstractmethod
    def desired(self, x: jax.Array, k: jax.Array) -> jax.Array: ...

    def error(self, x: jax.Array, x_des: jax.Array) -> jax.Array:
        return x - x_des

    def tracking_error(self, x: jax.Array, k: jax.Array) -> jax.Array:
        """``error(x, desired(x, k))``: the e of eq. 3, differentiable in x (eq. 15)."""
        return self.error(x, self.desired(x, k))


class SetpointTask(Task):
    """Regulate to a constant set point ``x_ref (n_x,)`` (zero by default)."""

    x_ref: jax.Array

    def desired(self, x, k):
        return jnp.broadcast_to(self.x_ref, x.shape)
