"""One receding-horizon training update: E epochs of rollout, gradient, optimizer step.

:func:`train_horizon` is pure: at truth state ``s`` and sample ``k`` it runs the
first epoch with ``strategy.first`` (which writes the Jacobian cache), then
``E - 1`` epochs with ``strategy.later`` in one ``lax.scan`` (a single scan over all
``E`` epochs where both rules coincide). Each epoch is ``value_and_grad`` of
:func:`mpnc_jax.mpnc.rollout.rollout` with respect to the network weights and one
optax update; an epoch whose cost or gradient is non-finite skips its step (recorded
in :class:`UpdateInfo`). :func:`make_update` wraps it in one ``jax.jit``: the whole update is
one compiled program, reused across updates (new ``s``, ``k``, weights, caches and
cost weights are arguments, not constants).
"""
from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax

from mpnc_jax import pytree
from mpnc_jax.mpnc.optim import Optimizer
from mpnc_jax.mpnc.jacobians import JacobianCache, JacobianStrategy, init_cache, record_cache
from mpnc_jax.mpnc.rollout import rollout


def _concrete_float(a):
    """``float(a)`` for a concrete scalar, None for tracers / placeholders."""
    if not pytree.is_concrete(a):
        return None
    try:
        return float(a)
    except Exception:   # noqa: BLE001 - placeholders during pytree manipulation
        return None


class MPNCConfig(pytree.PyTreeNode):
    """MPNC settings. Counts are static; ``alpha`` is a leaf (changing it does not recompile).

    hidden: hidden tanh units (paper: 50, 200; default 200, the paper's main setting). horizon: N samples per horizon.
    update: U samples between updates (``U <= N``). epochs: E >= 1 per update.
    alpha: eq. 5 blend in [0, 1] (0.7 in the paper). use_cost_to_go: eq. 10 on/off.
    Invalid values raise ``ValueError`` on construction (before anything is traced).

    On a new plant: the untrained network contributes ~0, so at first only
    ``(1 - alpha) K e`` acts; with alpha = 0.7 that is 30% of the SDRE gain, which
    must still stabilize the plant (it does for the helicopter; a cart-pole in
    notebook 05 needed alpha = 0.3). Optimizer rates scale with 1 / (cost scale):
    see ``mpnc_jax.systems.helicopter.scenario.HELICOPTER_DBD`` for how the helicopter's were chosen.
    """

    hidden: int = pytree.field(pytree_node=False, default=200)
    horizon: int = pytree.field(pytree_node=False, default=25)
    update: int = pytree.field(pytree_node=False, default=5)
    epochs: int = pytree.field(pytree_node=False, default=10)
    alpha: Any = 0.7
    use_cost_to_go: bool = pytree.field(pytree_node=False, default=True)

    def __post_init__(self):
        for name in ("hidden", "horizon", "update", "epochs"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"MPNCConfig: {name} must be an integer >= 1, got {v!r}")
        if self.horizon < self.update:
            raise ValueError(f"MPNCConfig: horizon ({self.horizon}) must be >= update interval ({self.update})")
        if not isinstance(self.use_cost_to_go, (bool, np.bool_)):
            raise ValueError(f"MPNCConfig: use_cost_to_go must be a bool, got {self.use_cost_to_go!r}")
        a = _concrete_float(self.alpha)
        if a is not None and not (math.isfinite(a) and 0.0 <= a <= 1.0):
            raise ValueError(f"MPNCConfig: alpha must lie in [0, 1], got {self.alpha!r}")


class TrainState(pytree.PyTreeNode):
    """Carried from update to update: network ``params``, ``opt_state``, Jacobian ``cache``."""

    params: Any
    opt_state: Any
    cache: JacobianCache


class UpdateInfo(pytree.PyTreeNode):
    """Per-update record, one entry per epoch.

    costs: (E,) rollout cost J at each epoch (before its optimizer step).
    ok: (E,) bool; False where J or its gradient was non-finite and the step was skipped.
    """

    costs: jax.Array
    ok: jax.Array


class StaticTransformation(pytree.PyTreeNode):
    """A user's ``optax.GradientTransformation`` carried as a static (identity-hashed) value."""

    transformation: Any = pytree.field(pytree_node=False)

    def build(self) -> optax.GradientTransformation:
        return self.transformation


def as_optimizer_value(optimizer):
    """An :class:`~mpnc_jax.mpnc.optim.Optimizer` as it is; an optax transformation wrapped
    in :class:`StaticTransformation` (a new instance then compiles a new program)."""
    if isinstance(optimizer, (Optimizer, StaticTransformation)):
        return optimizer
    if isinstance(optimizer, optax.GradientTransformation):
        return StaticTransformation(optimizer)
    raise ValueError(f"optimizer must be an mpnc_jax.mpnc.optim.Optimizer or an optax.GradientTransformation, "
                     f"got {type(optimizer).__name__}")


def init_train_state(policy, optimizer, plant, cfg: MPNCConfig, key: jax.Array) -> TrainState:
    """Fresh weights (small output layer), optimizer state and an empty cache.

    ``optimizer``: an :class:`~mpnc_jax.mpnc.optim.Optimizer` or an optax transformation.
    """
    params = policy.init(key, plant.n_x)
    tx = as_optimizer_value(optimizer).build()
    return TrainState(params, tx.init(params), init_cache(plant.n_x, plant.n_u, cfg.horizon))


def train_horizon(plant, task, policy, weights, sdre, cfg: MPNCConfig, strategy: JacobianStrategy,
                  optimizer, state: TrainState, s, k):
    """E epochs over the horizon starting at model state ``s (n_state,)``, sample ``k``.

    Returns ``(new_state, UpdateInfo)``. Pure; ``strategy`` is static (hashable),
    ``optimizer`` an :class:`~mpnc_jax.mpnc.optim.Optimizer` (hyperparameters may be
    traced) or an optax transformation; everything else may be traced.
    """
    optimizer = as_optimizer_value(optimizer).build()
    cache = strategy.begin_horizon(state.cache, k)

    def epoch(rule, cache, carry):
        params, opt_state = carry
        (J, aux), g = jax.value_and_grad(
            lambda p: rollout(plant, task, policy, p, s, k, weights, sdre, cfg, rule, cache),
            has_aux=True)(params)
        new_updates, new_opt_state = optimizer.update(g, opt_state, params)
        # A non-finite cost or gradient (e.g. a diverging rollout) must not poison the
        # weights: that epoch's step is skipped (outcome recorded, no exception).
        ok = jnp.isfinite(J) & jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(g)]))
        params = jax.tree.map(lambda p, u: jnp.where(ok, (p + u).astype(p.dtype), p), params, new_updates)
        opt_state = jax.tree.map(lambda n, o: jnp.where(ok, n, o), new_opt_state, opt_state)
        return (params, opt_state), ((J, ok), aux)

    carry = (state.params, state.opt_state)
    E = cfg.epochs
    if strategy.first == strategy.later:
        carry, (Js, aux) = lax.scan(lambda c, _: epoch(strategy.first, cache, c), carry, None, length=E)
        first = jax.tree.map(lambda a: a[0], aux)
        new_cache = record_cache(first.mats, first.P, k)
    else:
        carry, (J1, aux1) = epoch(strategy.first, cache, carry)
        new_cache = record_cache(aux1.mats, aux1.P, k)
        if E > 1:
            carry, Jl = lax.scan(lambda c, _: _later(epoch, strategy.later, new_cache, c),
                                 carry, None, length=E - 1)
            Js = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), J1, Jl)
        else:
            Js = jax.tree.map(lambda a: a[None], J1)
    params, opt_state = carry
    return TrainState(params, opt_state, new_cache), UpdateInfo(*Js)


def _later(epoch, rule, cache, carry):
    carry, (J_ok, _aux) = epoch(rule, cache, carry)
    return carry, J_ok


_train_horizon_jit = jax.jit(train_horizon, static_argnames=("strategy",))


def check_state(s, name: str = "s") -> None:
    """``ValueError`` if a concrete state has non-finite entries (skipped under tracing)."""
    if not pytree.is_concrete(s):
        return
    a = np.asarray(s)
    if a.ndim != 1:
        raise ValueError(f"{name} must be a 1-D state, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite entries: {a}")


def make_update(policy, weights, sdre, cfg: MPNCConfig, strategy: JacobianStrategy, optimizer):
    """The compiled update ``update(plant, task, state, s, k) -> (state, UpdateInfo)``.

    Validates eagerly; the returned function checks a concrete ``s`` for finiteness
    before calling the single jitted program (compiled on first use, then reused).
    """
    if not isinstance(cfg, MPNCConfig):
        raise ValueError(f"cfg must be an MPNCConfig, got {type(cfg).__name__}")
    if not isinstance(strategy, JacobianStrategy):
        raise ValueError(f"strategy must be a JacobianStrategy object (e.g. FrozenPhiK()), got {strategy!r}")
    optimizer = as_optimizer_value(optimizer)

    def update(plant, task, state, s, k):
        check_state(s)
        return _train_horizon_jit(plant, task, policy, weights, sdre, cfg, strategy=strategy,
                                  optimizer=optimizer, state=state, s=s, k=k)

    return update
