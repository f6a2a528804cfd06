"""A plant from a continuous vector field: the shortest path from physics to every controller.

The user writes ``f(x, c) -> x_dot`` (or ``f(x, c, params)``): the continuous
dynamics of the *model* state ``x (n_x,)`` under the *absolute* command ``c (n_u,)``,
unsaturated, in the user's own units (per second). :func:`make_plant` turns it into

* the model plant :class:`VectorFieldPlant` (model state = controller state,
  ``observe`` the identity): the discrete step is the shared RK4
  (:func:`mpnc_jax.systems.integrate.rk4`, ``substeps`` per sample ``dt``) on the
  command ``c = commanded(u)`` saturated to the box ``[u_min, u_max]``, held over the
  sample;
* its SDC design model, in deviations from the trim ``(x*, u*)``: with
  ``g(dx, du) = f(x* + dx, u* + du)`` (``g(0, 0) = 0`` by trim),
  ``(A(x), B(x)) = auto_sdc(g)(x - x*)`` (:func:`mpnc_jax.control.sdc.auto_sdc`, exact on
  the drift: ``A(x) (x - x*) = f(x, u*)``) and ``(Phi, Gamma)`` its zero-order hold over
  ``dt`` (:func:`mpnc_jax.linalg.discretize.discretize`), so
  ``x+ - x* ~= Phi(x) (x - x*) + Gamma(x) u``;
* optionally a truth plant (a :class:`~mpnc_jax.systems.base.TruthOf` the model): either
  first-order actuator lag (:func:`actuator_lag`, truth state ``(x, a)`` with the
  actuator outputs ``a (n_u,)`` appended, ``a' = (c - a) / tau``), or any truth-only
  extension (:class:`TruthExtension`: a truth vector field on a larger state and its
  measurement map to the model state).

Trim (keep it simple): give ``u_trim`` and ``x_trim`` (then ``|f(x*, u*)|`` is checked),
or leave ``u_trim`` out and it is found by Gauss-Newton on ``f(x*, u*) = 0`` over the
unknowns ``u*`` (all components) plus the components of ``x*`` listed in ``trim_free``
(starting from ``x_trim``, default zeros, and the middle of the box). A trim that does
not reach ``trim_tol`` raises ``ValueError``.

Every construction checks shapes and finiteness (``ValueError`` naming the piece).
Parameters (``params``, the lag time constants) are pytree leaves: a batch of
perturbed plants can be vmapped (Monte Carlo), sizes and ``f`` are static.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax import pytree
from mpnc_jax.compile import SETUP_COMPILER_OPTIONS, jit
from mpnc_jax.control.sdc import auto_sdc
from mpnc_jax.linalg.discretize import discretize
from mpnc_jax.systems.base import Plant, TruthOf
from mpnc_jax.systems.integrate import rk4

__all__ = ["VectorFieldPlant", "LaggedTruth", "ExtendedTruth", "TruthExtension", "ActuatorLag", "PlantPair",
           "actuator_lag", "find_trim", "make_plant"]


def _call(f, params, x, c):
    return f(x, c) if params is None else f(x, c, params)


class VectorFieldPlant(Plant):
    """Model plant of ``x' = f(x, c)`` (module docstring). Build with :func:`make_plant`.

    Leaves: ``x_trim (n_x,)``, ``u_trim (n_u,)`` (absolute trim command), ``u_min``/``u_max``
    ``(n_u,)`` (absolute command box), ``params`` (any pytree or None, passed to ``f`` as a
    third argument when not None). Static: ``f``, ``n_x``, ``n_u``, ``dt`` (s), ``substeps``,
    ``sdc_nodes`` (Gauss-Legendre nodes of the SDC line integral).
    """

    x_trim: jax.Array = pytree.field(default=None)
    u_trim: jax.Array = pytree.field(default=None)
    u_min: jax.Array = pytree.field(default=None)
    u_max: jax.Array = pytree.field(default=None)
    params: Any = None
    f: Callable = pytree.field(pytree_node=False, default=None)
    n_x: int = pytree.field(pytree_node=False, default=0)
    n_u: int = pytree.field(pytree_node=False, default=0)
    dt: float = pytree.field(pytree_node=False, default=0.0)
    substeps: int = pytree.field(pytree_node=False, default=1)
    sdc_nodes: int = pytree.field(pytree_node=False, default=8)

    @property
    def n_state(self) -> int:
        return self.n_x

    @property
    def s_trim(self) -> jax.Array:
        """The trim as a plant state (the default initial state of a scenario)."""
        return self.x_trim

    def field(self, x: jax.Array, c: jax.Array) -> jax.Array:
        """``f(x, c)`` (n_x,) for the absolute command ``c (n_u,)`` (no saturation)."""
        return _call(self.f, self.params, x, c)

    def vector_field(self, x: jax.Array, u: jax.Array) -> jax.Array:
        """``f(x, u_trim + u)``: the dynamics for a control *deviation* ``u`` (no saturation)."""
        return self.field(x, self.u_trim + u)

    def step(self, s: jax.Array, u: jax.Array) -> jax.Array:
        return rk4(self.field, self.dt, self.substeps)(s, self.commanded(u))

    def observe(self, s: jax.Array) -> jax.Array:
        return s

    def continuous_sdc(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(A (n_x, n_x), B (n_x, n_u))`` with ``A (x - x*) + B u = f(x, u* + u)`` (control-affine f)."""
        x_t, u_t = self.x_trim, self.u_trim
        g = lambda dx, du: self.field(x_t + dx, u_t + du)  # noqa: E731
        return auto_sdc(g, self.n_u, self.sdc_nodes)(x - x_t)

    def sdc(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Zero-order hold of :meth:`continuous_sdc` over ``dt``: ``(Phi (n_x, n_x), Gamma (n_x, n_u))``."""
        A, B = self.continuous_sdc(x)
        return discretize(A, B, self.dt)


class LaggedTruth(TruthOf):
    """The model with first-order actuator lag: truth state ``s = (x (n_x,), a (n_u,))``.

    ``x' = f(x, a)``, ``a' = (c - a) / tau`` with ``c`` the saturated absolute command and
    ``tau (n_u,)`` the time constants (s, leaves); ``measure(s) = x``. Same RK4 and
    ``dt``/``substeps`` as the model (pick ``substeps`` with ``dt / substeps < 2.78 tau``
    for a stable RK4 on the lag).
    """

    model: VectorFieldPlant
    tau: jax.Array

    @property
    def n_state(self) -> int:
        return self.model.n_x + self.model.n_u

    @property
    def s_trim(self) -> jax.Array:
        return jnp.concatenate([self.model.x_trim, self.model.u_trim])

    def field(self, s, c):
        n = self.model.n_x
        x, a = s[:n], s[n:]
        return jnp.concatenate([self.model.field(x, a), (c - a) / self.tau])

    def step(self, s, u):
        return rk4(self.field, self.dt, self.model.substeps)(s, self.commanded(u))

    def measure(self, s):
        return s[: self.model.n_x]


class ExtendedTruth(TruthOf):
    """A truth vector field ``f(s, c) -> s_dot`` on ``s (n_state,)`` measured into the model.

    ``measure_fn(s) -> x (n_x,)`` (default: the first ``n_x`` components). ``params``: leaves
    passed to ``f`` as a third argument when not None. ``s_trim (n_state,)``: its trim.
    """

    model: VectorFieldPlant
    s_trim: jax.Array
    params: Any = None
    f: Callable = pytree.field(pytree_node=False, default=None)
    measure_fn: Callable | None = pytree.field(pytree_node=False, default=None)
    n_state: int = pytree.field(pytree_node=False, default=0)

    def field(self, s, c):
        return _call(self.f, self.params, s, c)

    def step(self, s, u):
        return rk4(self.field, self.dt, self.model.substeps)(s, self.commanded(u))

    def measure(self, s):
        return s[: self.model.n_x] if self.measure_fn is None else self.measure_fn(s)


class ActuatorLag(NamedTuple):
    """Spec of a first-order actuator lag (:func:`actuator_lag`)."""

    tau: Any


class TruthExtension(NamedTuple):
    """Spec of a truth-only extension: ``f(s, c[, params]) -> s_dot`` on ``n_state`` states,
    ``measure(s) -> x`` (None: the first ``n_x``), ``s_trim`` (None: the model's trim in the
    measured components, the rest found by Gauss-Newton on ``f(s, u*) = 0``; that default
    needs the default ``measure``), ``params`` (leaves or None)."""

    f: Callable
    n_state: int
    measure: Callable | None = None
    s_trim: Any = None
    params: Any = None


def actuator_lag(tau) -> ActuatorLag:
    """First-order lag of time constants ``tau`` (s; scalar or ``(n_u,)``) on every actuator."""
    return ActuatorLag(tau)


class PlantPair(NamedTuple):
    """What :func:`make_plant` returns: the controller's ``model`` and the ``truth`` flown
    (``model`` itself when no truth extension was given)."""

    model: VectorFieldPlant
    truth: Plant


def _vec(name, v, n=None):
    a = np.asarray(v, dtype=float)
    if a.ndim == 0 and n is not None:
        a = np.full(n, float(a))
    if a.ndim != 1 or (n is not None and a.shape != (n,)):
        raise ValueError(f"make_plant: {name} must have shape ({n if n is not None else 'n'},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"make_plant: {name} has non-finite entries: {a}")
    return a


def find_trim(residual: Callable, z0, *, tol: float = 1e-10, max_iter: int = 50) -> np.ndarray:
    """Gauss-Newton (least-squares steps) on ``residual(z) = 0`` from ``z0`` (eager, float64
    where enabled). Returns ``z``; ``ValueError`` when ``|residual|_inf > tol`` at the end."""
    z = jnp.asarray(z0, dtype=jnp.result_type(float))
    r_fn = jit(residual, compiler_options=SETUP_COMPILER_OPTIONS)   # run a few times: cheap compiles
    J_fn = jit(jax.jacfwd(residual), compiler_options=SETUP_COMPILER_OPTIONS)
    r = np.asarray(r_fn(z))
    for _ in range(max_iter):
        if np.max(np.abs(r)) <= tol:
            break
        dz = np.linalg.lstsq(np.asarray(J_fn(z)), -r, rcond=None)[0]
        z = z + dz
        r = np.asarray(r_fn(z))
    err = float(np.max(np.abs(r))) if r.size else 0.0
    if not (err <= tol):
        raise ValueError(f"trim: Gauss-Newton did not reach |f| <= {tol:g} (got {err:.3g} after {max_iter} "
                         "iterations); give u_trim/x_trim or a better starting point")
    return np.asarray(z)


def make_plant(f: Callable, *, dt: float, u_min=None, u_max=None, u_limits=None, x_trim=None, u_trim=None,
               n_x: int | None = None, trim_free: tuple = (), substeps: int = 1, params=None,
               truth: ActuatorLag | TruthExtension | None = None, sdc_nodes: int = 8,
               trim_tol: float = 1e-8) -> PlantPair:
    """Model plant (and truth plant) of ``x' = f(x, c)``; see the module docstring.

    Args:
      f: ``f(x (n_x,), c (n_u,)) -> (n_x,)`` (``f(x, c, params)`` when ``params`` is given);
        ``c`` the absolute command, unsaturated. Must be jax-traceable.
      dt: sample time (s). substeps: RK4 steps per sample.
      u_min, u_max: absolute command box ``(n_u,)``; or ``u_limits`` for ``[-u_limits, u_limits]``.
      x_trim: ``(n_x,)`` trim state (default zeros; then ``n_x`` is required).
      u_trim: ``(n_u,)`` trim command (default: found by Gauss-Newton, with ``x_trim[trim_free]``).
      trim_free: indices of ``x_trim`` solved for together with ``u_trim`` (only when ``u_trim`` is None).
      truth: None, :func:`actuator_lag` or a :class:`TruthExtension`.
      trim_tol: bound on ``|f(x*, u*)|_inf`` (checked whether given or found).

    Returns:
      :class:`PlantPair` ``(model, truth)``. ``ValueError`` on wrong shapes, non-finite values,
      an empty or inverted box, a trim outside the box or with a residual above ``trim_tol``.
    """
    if not callable(f):
        raise ValueError(f"make_plant: f must be callable, got {type(f).__name__}")
    if u_limits is not None:
        if u_min is not None or u_max is not None:
            raise ValueError("make_plant: give either u_limits or u_min/u_max, not both")
        lim = _vec("u_limits", u_limits)
        u_min, u_max = -lim, lim
    if u_min is None or u_max is None:
        raise ValueError("make_plant: give the command box (u_min and u_max, or u_limits)")
    u_max = _vec("u_max", u_max)
    n_u = u_max.size
    u_min = _vec("u_min", u_min, n_u)
    if not np.all(u_min < u_max):
        raise ValueError(f"make_plant: need u_min < u_max componentwise, got {u_min} and {u_max}")
    if x_trim is None:
        if n_x is None:
            raise ValueError("make_plant: give x_trim or n_x")
        x_trim = np.zeros(int(n_x))
    x_trim = _vec("x_trim", x_trim, n_x)
    n_x = x_trim.size
    dtype = jnp.result_type(float)
    fp = (lambda x, c: _call(f, params, x, c))
    try:
        out = jax.eval_shape(fp, jax.ShapeDtypeStruct((n_x,), dtype), jax.ShapeDtypeStruct((n_u,), dtype))
    except Exception as err:  # noqa: BLE001 - report what f was called with
        raise ValueError(f"make_plant: f(x ({n_x},), c ({n_u},)) failed: {type(err).__name__}: {err}") from err
    if getattr(out, "shape", None) != (n_x,):
        raise ValueError(f"make_plant: f(x, c) must return shape ({n_x},) for x ({n_x},), c ({n_u},); "
                         f"got {getattr(out, 'shape', out)}")
    free = tuple(int(i) for i in trim_free)
    if any(not 0 <= i < n_x for i in free):
        raise ValueError(f"make_plant: trim_free indices must lie in [0, {n_x}), got {trim_free}")
    if u_trim is None:
        x_base = jnp.asarray(x_trim, dtype)
        idx = jnp.asarray(free, dtype=jnp.int32)

        def residual(z):
            x = x_base.at[idx].set(z[n_u:]) if free else x_base
            return fp(x, z[:n_u])

        z = find_trim(residual, np.concatenate([0.5 * (u_min + u_max), x_trim[list(free)]]), tol=trim_tol)
        u_trim = z[:n_u]
        if free:
            x_trim = x_trim.copy()
            x_trim[list(free)] = z[n_u:]
    elif free:
        raise ValueError("make_plant: trim_free is only used when u_trim is found (u_trim=None)")
    u_trim = _vec("u_trim", u_trim, n_u)
    if not np.all((u_min <= u_trim) & (u_trim <= u_max)):
        raise ValueError(f"make_plant: u_trim {u_trim} lies outside the box [{u_min}, {u_max}]")
    res = np.asarray(fp(jnp.asarray(x_trim, dtype), jnp.asarray(u_trim, dtype)))
    if not np.all(np.isfinite(res)):
        raise ValueError("make_plant: f(x_trim, u_trim) is not finite")
    if np.max(np.abs(res)) > trim_tol:
        raise ValueError(f"make_plant: (x_trim, u_trim) is not an equilibrium: |f| = {np.max(np.abs(res)):.3g} > "
                         f"trim_tol = {trim_tol:g} (the SDC design model needs f(x*, u*) = 0)")
    rk4(fp, dt, substeps)  # validates dt and substeps
    model = VectorFieldPlant(x_trim=jnp.asarray(x_trim, dtype), u_trim=jnp.asarray(u_trim, dtype),
                             u_min=jnp.asarray(u_min, dtype), u_max=jnp.asarray(u_max, dtype), params=params,
                             f=f, n_x=int(n_x), n_u=int(n_u), dt=float(dt), substeps=int(substeps),
                             sdc_nodes=int(sdc_nodes))
    return PlantPair(model, _make_truth(model, truth, trim_tol))


def _make_truth(model: VectorFieldPlant, truth, trim_tol: float) -> Plant:
    if truth is None:
        return model
    dtype = model.x_trim.dtype
    if isinstance(truth, ActuatorLag):
        tau = _vec("actuator_lag tau", truth.tau, model.n_u)
        if not np.all(tau > 0):
            raise ValueError(f"make_plant: actuator lag time constants must be positive, got {tau}")
        return LaggedTruth(model=model, tau=jnp.asarray(tau, dtype))
    if not isinstance(truth, TruthExtension):
        raise ValueError(f"make_plant: truth must be None, actuator_lag(...) or a TruthExtension, "
                         f"got {type(truth).__name__}")
    n_s = int(truth.n_state)
    if n_s < model.n_x:
        raise ValueError(f"make_plant: the truth extension has n_state = {n_s} < n_x = {model.n_x}")
    fp = (lambda s, c: _call(truth.f, truth.params, s, c))
    S = jax.ShapeDtypeStruct((n_s,), dtype)
    got = jax.eval_shape(fp, S, jax.ShapeDtypeStruct((model.n_u,), dtype)).shape
    if got != (n_s,):
        raise ValueError(f"make_plant: the truth vector field must return shape ({n_s},), got {got}")
    if truth.measure is not None and jax.eval_shape(truth.measure, S).shape != (model.n_x,):
        raise ValueError(f"make_plant: the truth measure(s) must return the model state ({model.n_x},), got "
                         f"{jax.eval_shape(truth.measure, S).shape}")
    u_t = model.u_trim
    if truth.s_trim is None:
        if truth.measure is not None:
            raise ValueError("make_plant: give the truth extension's s_trim (its measure is not the default slice)")
        x_t = model.x_trim

        def residual(z):
            return fp(jnp.concatenate([x_t, z]), u_t)

        extra = find_trim(residual, np.zeros(n_s - model.n_x), tol=trim_tol) if n_s > model.n_x else np.zeros(0)
        s_trim = np.concatenate([np.asarray(x_t), extra])
    else:
        s_trim = _vec("truth s_trim", truth.s_trim, n_s)
    res = np.asarray(fp(jnp.asarray(s_trim, dtype), u_t))
    if not np.all(np.isfinite(res)) or np.max(np.abs(res)) > trim_tol:
        raise ValueError(f"make_plant: the truth extension's s_trim is not an equilibrium at u_trim (|f| = "
                         f"{np.max(np.abs(res)):.3g})")
    return ExtendedTruth(model=model, s_trim=jnp.asarray(s_trim, dtype), params=truth.params, f=truth.f,
                         measure_fn=truth.measure, n_state=n_s)
