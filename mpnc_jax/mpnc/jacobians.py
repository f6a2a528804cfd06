"""Jacobian strategies: what the backward pass of an MPNC rollout sees (Section 3.3).

The forward pass always runs the full truth plant (``plant.step``). A strategy
decides, per step ``k`` of the horizon, where the SDRE gain ``K_k`` used in the
forward pass comes from and how the step is differentiated, and it decides what
is recomputed or reused between epochs and horizons. A strategy is a small frozen
object with two per-epoch *rules* and a horizon-start hook:

* ``strategy.first``: the rule of the first epoch of a horizon,
* ``strategy.later``: the rule of epochs 2..E (reading the cache the first epoch wrote),
* ``strategy.begin_horizon(cache, k)``: how the previous horizon's cache is carried
  into the horizon that starts at sample ``k``.

A rule provides ``matrices(plant, sdre, x, cached, valid, P_cached) -> (StepMatrices, P)``
(the gain for the forward pass, ``Phi, Gamma`` for the backward pass, and the
Riccati solution ``P`` of the same solve, or ``P_cached`` where the rule reuses
the cache) and ``advance(plant, s, u, mats) -> s_next``. The rollout evaluates
``matrices`` once more at ``x_N`` for the cost-to-go's ``P(x_N)``, in the same
scan (one Riccati call site per program, not two). No rule branches on a level:
the level *is* the choice of objects.

Levels:

=================  ====================================================================
``Exact()``         accurate: ``jax.grad`` through the truth step, ``sdc``, the Riccati
                    solve (implicit VJP) and ``task.desired`` (e.g. ``T(x) x_tar``).
``SDCJacobian()``   level 1: the step's VJP uses ``Phi(x_k)'`` and ``Gamma(x_k)'`` in
                    controller space (unmodelled truth states get no adjoint); the SDRE
                    term is ``stop_gradient(K(x)) e(x)`` (exact ``de/dx``); ``P(x_N)`` of
                    the cost-to-go is held constant too.
``FrozenPhi()``     level 2: as 1; epochs 2..E use the first epoch's ``Phi_k, Gamma_k``
                    in the backward pass (the forward pass still re-solves ``K(x_k)``).
``FrozenPhiK()``    level 3: as 2; epochs 2..E also reuse ``K_k`` and ``P_N``: no SDC
                    evaluation and no Riccati solve after the first epoch.
``ReuseOverlap()``  level 4: as 3; the first epoch reuses the previous horizon's cached
                    matrices on the overlapping steps (shift by the sample offset) and
                    solves only the new steps and the terminal ``P``.
=================  ====================================================================

Requirement of the surrogate levels: ``plant.observe`` is linear in ``s`` with
orthonormal rows (a selection / permutation of truth states, ``C C' = I``); the
backward pass maps a truth-state cotangent to controller space with ``C`` and back
with ``C'``.

The cache (:class:`JacobianCache`) holds arrays only (pytree leaves carried through
``lax.scan`` and from horizon to horizon); nothing in it is static.
"""
from __future__ import annotations

import abc
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mpnc_jax import pytree

__all__ = [
    "StepMatrices", "JacobianCache", "init_cache", "record_cache",
    "JacobianStrategy", "Exact", "SDCJacobian", "FrozenPhi", "FrozenPhiK", "ReuseOverlap",
    "LEVELS", "strategy_for_level", "surrogate_step",
]


class StepMatrices(NamedTuple):
    """Per-step design matrices: ``Phi (n_x, n_x)``, ``Gamma (n_x, n_u)``, gain ``K (n_u, n_x)``."""

    Phi: jax.Array
    Gamma: jax.Array
    K: jax.Array


class JacobianCache(pytree.PyTreeNode):
    """Matrices memorized over one horizon of ``N`` steps starting at sample ``k0``.

    ``Phi (N, n_x, n_x)``, ``Gamma (N, n_x, n_u)``, ``K (N, n_u, n_x)``: step ``j``
    of the horizon; ``P (n_x, n_x)``: Riccati solution at the horizon end;
    ``valid (N,)`` bool: entry ``j`` holds matrices for this horizon's step ``j``;
    ``k0 ()`` int: the sample at which the horizon the entries describe starts.
    """

    Phi: jax.Array
    Gamma: jax.Array
    K: jax.Array
    P: jax.Array
    valid: jax.Array
    k0: jax.Array


def init_cache(n_x: int, n_u: int, horizon: int, dtype=None) -> JacobianCache:
    """An empty cache (all entries invalid) for a horizon of ``horizon`` steps."""
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    N = int(horizon)
    return JacobianCache(
        Phi=jnp.zeros((N, n_x, n_x), dtype), Gamma=jnp.zeros((N, n_x, n_u), dtype),
        K=jnp.zeros((N, n_u, n_x), dtype), P=jnp.zeros((n_x, n_x), dtype),
        valid=jnp.zeros((N,), bool), k0=jnp.zeros((), jnp.int32))


def record_cache(mats: StepMatrices, P: jax.Array, k0: jax.Array) -> JacobianCache:
    """The cache written by a first epoch: stacked ``mats`` (leading axis N), ``P``, start ``k0``.

    Entries are marked valid where all three matrices are finite (a diverged step is
    never reused by a later horizon).
    """
    mats = jax.tree.map(lax.stop_gradient, mats)
    valid = jnp.ones(mats.Phi.shape[:1], bool)
    for M in mats:
        valid = valid & jnp.all(jnp.isfinite(M), axis=(1, 2))
    return JacobianCache(mats.Phi, mats.Gamma, mats.K, lax.stop_gradient(P),
                         valid, jnp.asarray(k0, jnp.int32))


# --------------------------------------------------------------------------- SDRE design


def _sdre_solve(sdre, Phi: jax.Array, Gamma: jax.Array, x: jax.Array):
    """SDRE gain on the frozen pair ``(Phi, Gamma)``: ``SDREGain(K, P, ok)``.

    The only place the rollout solves a Riccati equation (tests count calls here).
    ``sdre`` is a :class:`mpnc_jax.control.sdre.SDRE` (Q, R, optional fallback gain).
    """
    return sdre.gain(lambda _x: (Phi, Gamma), x)


def _fresh(plant, sdre, x):
    """``Phi, Gamma = sdc(x)``, ``K(x)`` and ``P(x)``, all without gradient (level 1 inputs)."""
    xs = lax.stop_gradient(x)
    Phi, Gamma = plant.sdc(xs)
    g = _sdre_solve(sdre, Phi, Gamma, xs)
    return StepMatrices(Phi, Gamma, g.K), g.P


# --------------------------------------------------------------------------- surrogate step


def _zero_cotangent(tree):
    def z(a):
        a = jnp.asarray(a)
        if jnp.issubdtype(a.dtype, jnp.inexact):
            return jnp.zeros_like(a)
        return np.zeros(a.shape, jax.dtypes.float0)
    return jax.tree.map(z, tree)


@jax.custom_vjp
def surrogate_step(plant, s, u, Phi, Gamma):
    """``plant.step(s, u)`` whose VJP is the SDC surrogate (level 1).

    Forward: the truth step. Backward, for the cotangent ``sb`` of ``s_next``:
    ``xb = C sb`` (controller space), ``s_bar = C' Phi' xb``, ``u_bar = Gamma' xb``,
    where ``C = d observe / ds`` (linear, ``C C' = I``). ``plant``, ``Phi`` and
    ``Gamma`` get zero cotangents.
    """
    return plant.step(s, u)


def _surrogate_fwd(plant, s, u, Phi, Gamma):
    return plant.step(s, u), (plant, s, Phi, Gamma)


def _surrogate_bwd(res, sb):
    plant, s, Phi, Gamma = res
    xb = jax.jvp(plant.observe, (s,), (sb,))[1]          # C sb
    _, observe_vjp = jax.vjp(plant.observe, s)
    (s_bar,) = observe_vjp(Phi.T @ xb)                    # C' Phi' xb
    u_bar = Gamma.T @ xb
    return (_zero_cotangent(plant), s_bar, u_bar, jnp.zeros_like(Phi), jnp.zeros_like(Gamma))


surrogate_step.defvjp(_surrogate_fwd, _surrogate_bwd)


# --------------------------------------------------------------------------- per-epoch rules


class _Rule(pytree.PyTreeNode, abc.ABC):
    """How one epoch's rollout obtains its matrices and differentiates its steps."""

    @abc.abstractmethod
    def matrices(self, plant, sdre, x, cached: StepMatrices, valid, P_cached) -> tuple[StepMatrices, jax.Array]:
        """``(StepMatrices, P)`` at controller state ``x``; ``P`` feeds the cost-to-go at ``x_N``."""

    def advance(self, plant, s, u, mats: StepMatrices):
        return surrogate_step(plant, s, u, mats.Phi, mats.Gamma)


class _ExactRule(_Rule):
    """Everything differentiated: truth step, ``sdc``, Riccati (implicit VJP)."""

    def matrices(self, plant, sdre, x, cached, valid, P_cached):
        Phi, Gamma = plant.sdc(x)
        g = _sdre_solve(sdre, Phi, Gamma, x)
        return StepMatrices(Phi, Gamma, g.K), g.P

    def advance(self, plant, s, u, mats):
        return plant.step(s, u)


class _FreshSurrogate(_Rule):
    """Level 1: fresh ``sdc`` and Riccati each step, surrogate VJP, frozen gain (and ``P``)."""

    def matrices(self, plant, sdre, x, cached, valid, P_cached):
        return _fresh(plant, sdre, x)


class _CachedPhi(_Rule):
    """Level 2, later epochs: cached ``Phi, Gamma`` for the VJP, fresh gain ``K(x)`` (and ``P``)."""

    def matrices(self, plant, sdre, x, cached, valid, P_cached):
        fresh, P = _fresh(plant, sdre, x)
        return StepMatrices(cached.Phi, cached.Gamma, fresh.K), P


class _CachedAll(_Rule):
    """Level 3, later epochs: cached ``Phi, Gamma, K`` and ``P``; no SDC, no Riccati."""

    def matrices(self, plant, sdre, x, cached, valid, P_cached):
        return cached, P_cached


class _CachedWhereValid(_Rule):
    """Level 4, first epoch: cached matrices where ``valid``, fresh (level 1) elsewhere.

    The cost-to-go's extra evaluation at ``x_N`` has ``valid`` False: ``P(x_N)`` is fresh.
    """

    def matrices(self, plant, sdre, x, cached, valid, P_cached):
        xs = lax.stop_gradient(x)
        return lax.cond(valid, lambda: (cached, P_cached), lambda: _fresh(plant, sdre, xs))


# --------------------------------------------------------------------------- strategies


class JacobianStrategy(pytree.PyTreeNode, abc.ABC):
    """A simplification level: first-epoch rule, later-epoch rule, horizon-start hook."""

    @property
    @abc.abstractmethod
    def first(self) -> _Rule: ...

    @property
    def later(self) -> _Rule:
        return self.first

    def begin_horizon(self, cache: JacobianCache, k) -> JacobianCache:
        """Cache for the horizon starting at sample ``k``: by default nothing is reused."""
        return cache.replace(valid=jnp.zeros_like(cache.valid))


class Exact(JacobianStrategy):
    """Accurate level: exact reverse-mode gradient of the rollout cost."""

    @property
    def first(self):
        return _ExactRule()


class SDCJacobian(JacobianStrategy):
    """Level 1: SDC surrogate Jacobians ``Phi, Gamma``; ``K(x) de/dx`` for the SDRE term."""

    @property
    def first(self):
        return _FreshSurrogate()


class FrozenPhi(JacobianStrategy):
    """Level 2: level 1 with ``Phi_k, Gamma_k`` memorized in the first epoch."""

    @property
    def first(self):
        return _FreshSurrogate()

    @property
    def later(self):
        return _CachedPhi()


class FrozenPhiK(JacobianStrategy):
    """Level 3: level 2 with ``K_k`` and ``P_N`` memorized too (no Riccati after epoch 1)."""

    @property
    def first(self):
        return _FreshSurrogate()

    @property
    def later(self):
        return _CachedAll()


class ReuseOverlap(JacobianStrategy):
    """Level 4: level 3, reusing the previous horizon's matrices where horizons overlap.

    For a horizon starting at ``k`` after one cached at ``k0 <= k``, step ``j`` takes the
    cached entry ``j + (k - k0)`` when that lies inside the old horizon and was valid;
    the remaining (new) steps and the terminal ``P`` are solved fresh.
    """

    @property
    def first(self):
        return _CachedWhereValid()

    @property
    def later(self):
        return _CachedAll()

    def begin_horizon(self, cache, k):
        N = cache.valid.shape[0]
        d = jnp.asarray(k, jnp.int32) - cache.k0
        src = jnp.arange(N, dtype=jnp.int32) + d
        inside = (d >= 0) & (src < N)
        src = jnp.clip(src, 0, N - 1)
        return cache.replace(Phi=cache.Phi[src], Gamma=cache.Gamma[src], K=cache.K[src],
                             valid=inside & cache.valid[src], k0=jnp.asarray(k, jnp.int32))


#: CLI-edge names of the levels.
LEVELS = {"accurate": Exact, "1": SDCJacobian, "2": FrozenPhi, "3": FrozenPhiK, "4": ReuseOverlap}


def strategy_for_level(level) -> JacobianStrategy:
    """Strategy for a level name (``"accurate"``, 1, 2, 3, 4). Raises ``ValueError`` if unknown."""
    key = str(level).strip().lower()
    if key not in LEVELS:
        raise ValueError(f"unknown simplification level {level!r}; expected one of {sorted(LEVELS)}")
    return LEVELS[key]()
