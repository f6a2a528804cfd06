"""The plant and task interfaces shared by every system, controller and trainer.

A plant is a frozen pytree. Shapes and counts are static fields; arrays
(trim, limits, parameters) are leaves, so a plant can be vmapped over (e.g. a
batch of perturbed masses) and passed through ``jit`` as an argument.

Three states, from the world to the controller (ARCHITECTURE.md, "How the
pieces meet at one sample"):

* ``s``: the *truth* state of the plant that is flown, shape ``(truth.n_state,)``.
  It may hold states no controller can know (wind filters, a sample counter,
  actuator lags the model ignores).
* ``m = truth.measure(s)``: the *model* state, shape ``(model.n_state,)``: what the
  controller's model plant integrates (MPNC rolls its horizon out from it). A
  plant that is its own truth measures the identity.
* ``x = model.observe(m)``: the controller-space state, shape ``(n_x,)``, in
  which tasks, errors, weights and SDC design models live.

Controls: ``u`` is a *deviation* from ``u_trim``, shape ``(n_u,)``. The
commanded control is ``c = u_trim + u``, saturated to the box ``[u_min, u_max]``
(absolute command, per component; symmetric limits ``+-u_limits`` are the special
case a plant may declare instead). ``commanded`` is the one place saturation is
defined; ``u_over`` is the eq. 3 overshoot beyond the box.

``sdc(x) -> (Phi, Gamma)``: discrete-time state-dependent-coefficient design
model in controller space, ``Phi (n_x, n_x)``, ``Gamma (n_x, n_u)``, such that
``x+ ~= Phi(x) x + Gamma(x) u``.
"""
from __future__ import annotations

import abc

import jax
import jax.numpy as jnp

from mpnc_jax import pytree


class Plant(pytree.PyTreeNode, abc.ABC):
    """Abstract discrete-time plant with an SDC design model in controller space.

    A concrete plant provides (static fields or properties): ``n_state``, ``n_x``,
    ``n_u`` (int), ``dt`` (s), ``u_trim (n_u,)``, and either ``u_limits (n_u,)``
    (symmetric box ``[-u_limits, u_limits]`` on the absolute command) or
    ``u_min``/``u_max`` (n_u,) (a general box); plus ``step``, ``observe``, ``sdc``.
    """

    @abc.abstractmethod
    def step(self, s: jax.Array, u: jax.Array) -> jax.Array:
        """Truth step over one sample ``dt`` with zero-order-hold control deviation ``u``."""

    @abc.abstractmethod
    def observe(self, s: jax.Array) -> jax.Array:
        """Controller-space state ``x`` (n_x,) read off this plant's state ``s``."""

    @abc.abstractmethod
    def sdc(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Discrete SDC pair ``(Phi(x), Gamma(x))`` of the design model."""

    def measure(self, s: jax.Array) -> jax.Array:
        """Model state ``m`` that a controller may know, read off this plant's state ``s``.

        The identity for a plant that is its own model; truth plants with extra
        states (disturbance filters, counters, lags) override it.
        """
        return s

    @property
    def u_min(self) -> jax.Array:
        """Lower bound (n_u,) of the absolute command (default ``-u_limits``)."""
        return -self.u_limits

    @property
    def u_max(self) -> jax.Array:
        """Upper bound (n_u,) of the absolute command (default ``u_limits``)."""
        return self.u_limits

    def commanded(self, u: jax.Array) -> jax.Array:
        """Absolute commanded control ``u_trim + u`` saturated to ``[u_min, u_max]``."""
        return jnp.clip(self.u_trim + u, self.u_min, self.u_max)

    def u_over(self, u: jax.Array) -> jax.Array:
        """Eq. 3 overshoot: amount by which ``u_trim + u`` lies outside the box (0 inside)."""
        c = self.u_trim + u
        return c - jnp.clip(c, self.u_min, self.u_max)


class TruthOf(Plant):
    """Base of a truth plant built around a controller's ``model`` plant.

    Everything a controller designs with (``n_x``, ``n_u``, ``dt``, ``u_trim``, the
    control box, ``sdc``) is inherited from ``model``, never forwarded by hand;
    ``observe`` is ``model.observe(measure(s))``. A subclass declares the field
    ``model``, its own ``n_state``, ``step`` and ``measure``.
    """

    @property
    def n_x(self) -> int:
        return self.model.n_x

    @property
    def n_u(self) -> int:
        return self.model.n_u

    @property
    def dt(self) -> float:
        return self.model.dt

    @property
    def u_trim(self) -> jax.Array:
        return self.model.u_trim

    @property
    def u_min(self) -> jax.Array:
        return self.model.u_min

    @property
    def u_max(self) -> jax.Array:
        return self.model.u_max

    def sdc(self, x):
        return self.model.sdc(x)

    def observe(self, s):
        return self.model.observe(self.measure(s))

    @abc.abstractmethod
    def measure(self, s: jax.Array) -> jax.Array: ...


class Task(pytree.PyTreeNode, abc.ABC):
    """What the plant must track: desired state and tracking error, in controller space.

    ``desired(x, k)`` returns ``x_des (n_x,)`` at sample ``k`` (an int or traced int),
    possibly depending on the current state (the helicopter projects the target
    into the body frame, eq. 14). ``error(x, x_des)`` returns ``e (n_x,)``, by
    default ``x - x_des``; tasks with angles override it to wrap them.

    What metrics and heading-aware controllers need, as class attributes or
    properties (``None``: the task has none, and those metrics are omitted):
    ``position_index`` (indices of the inertial position in ``x`` and ``e``),
    ``heading_index`` (index of the heading angle), ``position_units`` (e.g. "ft").
    """

    position_index = None
    heading_index = None
    position_units = ""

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


class TrajectoryTask(Task):
    """Track ``x_ref(t)`` given as a table ``xs (K, n_x)`` sampled every ``dt`` (held after the end).

    Build from a function of time with :meth:`from_function`. ``position_index``
    and ``heading_index`` (static) say which components are inertial position and
    heading (for metrics and heading-scheduled LQ); ``wrap_index`` lists angle
    components whose error is wrapped to (-pi, pi].
    """

    xs: jax.Array
    position_index: tuple | None = pytree.field(pytree_node=False, default=None)
    heading_index: int | None = pytree.field(pytree_node=False, default=None)
    wrap_index: tuple = pytree.field(pytree_node=False, default=())
    position_units: str = pytree.field(pytree_node=False, default="")

    @classmethod
    def from_function(cls, fn, n_steps: int, dt: float, **kwargs) -> "TrajectoryTask":
        """``fn(t) -> x_ref (n_x,)`` sampled at ``t = k dt`` for ``k = 0 .. n_steps`` (vmapped)."""
        t = jnp.arange(int(n_steps) + 1) * float(dt)
        return cls(xs=jax.vmap(fn)(t), **kwargs)

    def desired(self, x, k):
        return self.xs[jnp.clip(k, 0, self.xs.shape[0] - 1)]

    def error(self, x, x_des):
        e = x - x_des
        if self.wrap_index:
            idx = jnp.asarray(self.wrap_index)
            e = e.at[idx].set(jnp.pi - jnp.mod(jnp.pi - e[idx], 2.0 * jnp.pi))
        return e
