"""Delta-bar-delta (Jacobs 1988) as an optax ``GradientTransformation``.

Per weight ``w`` with gradient ``delta(t) = dE/dw(t)``, a learning rate
``eps`` and an exponential trace ``delta_bar``:

    eps(t+1)    = eps(t) + kappa            if delta_bar(t-1) * delta(t) > 0
                = eps(t) * (1 - phi)        if delta_bar(t-1) * delta(t) < 0
                = eps(t)                    otherwise
    eps(t+1)    clipped to [min_rate, max_rate]
    w(t+1)      = w(t) - eps(t+1) * delta(t)
    delta_bar(t) = (1 - theta) * delta(t) + theta * delta_bar(t-1)

(additive increase, multiplicative decrease; ``delta_bar(-1) = 0`` so the first
step uses the initial rate). Any other optax optimizer can be used in its place
by the MPNC trainer; this is the one the paper used.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from mpnc_jax import pytree


class DeltaBarDeltaState(NamedTuple):
    """Per-weight learning rates ``rates`` and gradient trace ``trace`` (same tree as params)."""

    rates: optax.Updates
    trace: optax.Updates


def scale_by_delta_bar_delta(
    learning_rate: float = 1e-2,
    kappa: float = 1e-3,
    phi: float = 0.2,
    theta: float = 0.7,
    min_rate: float = 1e-8,
    max_rate: float = 1.0,
) -> optax.GradientTransformation:
    """Scale each gradient entry by its own delta-bar-delta rate: ``g -> eps(t+1) * g``.

    Args:
      learning_rate: initial per-weight rate ``eps(0)``.
      kappa: additive rate increase when the gradient keeps its sign (>= 0).
      phi: multiplicative rate decrease factor in [0, 1) when the sign flips.
      theta: trace averaging weight in [0, 1).
      min_rate, max_rate: bounds on every rate, ``0 <= min_rate <= max_rate``.

    Returns the positive step ``eps * g``; ``delta_bar_delta`` negates it.
    """
    _check_dbd(learning_rate, kappa, phi, theta, min_rate, max_rate)

    def init_fn(params):
        rates = jax.tree.map(lambda p: jnp.full_like(p, learning_rate), params)
        trace = jax.tree.map(jnp.zeros_like, params)
        return DeltaBarDeltaState(rates, trace)

    def update_fn(updates, state, params=None):
        del params

        def new_rate(eps, bar, g):
            agree = bar * g
            eps = jnp.where(agree > 0, eps + kappa, jnp.where(agree < 0, eps * (1.0 - phi), eps))
            return jnp.clip(eps, min_rate, max_rate)

        rates = jax.tree.map(new_rate, state.rates, state.trace, updates)
        steps = jax.tree.map(lambda eps, g: eps * g, rates, updates)
        trace = jax.tree.map(lambda g, bar: (1.0 - theta) * g + theta * bar, updates, state.trace)
        return steps, DeltaBarDeltaState(rates, trace)

    return optax.GradientTransformation(init_fn, update_fn)


def _check_dbd(learning_rate, kappa, phi, theta, min_rate, max_rate) -> None:
    """Validate concrete hyperparameters (traced ones, e.g. from :class:`Optimizer`, pass)."""
    vals = (learning_rate, kappa, phi, theta, min_rate, max_rate)
    if not pytree.is_concrete(*vals):
        return
    for name, v in (("learning_rate", learning_rate), ("kappa", kappa), ("min_rate", min_rate)):
        if not float(v) >= 0.0:
            raise ValueError(f"delta-bar-delta: {name} must be >= 0, got {v}")
    if not 0.0 <= float(phi) < 1.0:
        raise ValueError(f"delta-bar-delta: phi must lie in [0, 1), got {phi}")
    if not 0.0 <= float(theta) < 1.0:
        raise ValueError(f"delta-bar-delta: theta must lie in [0, 1), got {theta}")
    if not float(min_rate) <= float(max_rate):
        raise ValueError(f"delta-bar-delta: min_rate {min_rate} > max_rate {max_rate}")


def delta_bar_delta(
    learning_rate: float = 1e-2,
    kappa: float = 1e-3,
    phi: float = 0.2,
    theta: float = 0.7,
    min_rate: float = 1e-8,
    max_rate: float = 1.0,
) -> optax.GradientTransformation:
    """Delta-bar-delta descent: updates ``-eps(t+1) * g`` (see the module docstring).

    The state is ``(DeltaBarDeltaState, optax.ScaleState)`` (an ``optax.chain``).
    Rates are weight change per unit gradient, so they must match the cost's scale
    (the helicopter uses 6e-6: ``mpnc_jax.systems.helicopter.scenario.HELICOPTER_OPTIMIZER``; these
    defaults diverge there).
    """
    return optax.chain(
        scale_by_delta_bar_delta(learning_rate, kappa, phi, theta, min_rate, max_rate),
        optax.scale(-1.0),
    )


#: Optimizers :class:`Optimizer` builds by name besides optax's own (``optax.<name>``).
FACTORIES = {"delta_bar_delta": delta_bar_delta}


class Optimizer(pytree.PyTreeNode):
    """An optimizer as a value: a factory name (static) and its hyperparameters (leaves).

    ``Optimizer("delta_bar_delta", {"learning_rate": 2e-6, ...})`` or any optax alias,
    ``Optimizer("adam", {"learning_rate": 1e-3})``. Being a pytree whose only static
    part is a string, two controllers with equal settings share one compiled program,
    and a changed learning rate (a leaf) does not recompile: no process-wide
    singleton is needed. :meth:`build` returns the ``optax.GradientTransformation``
    (call it inside the traced program).
    """

    name: str = pytree.field(pytree_node=False)
    hyperparams: dict = pytree.field(default_factory=dict)

    def __post_init__(self):
        if self.name not in FACTORIES and not callable(getattr(optax, self.name, None)):
            raise ValueError(f"Optimizer: unknown optimizer {self.name!r}: not in "
                             f"{sorted(FACTORIES)} nor an optax alias")
        if self.name == "delta_bar_delta":
            hp = {k: v for k, v in self.hyperparams.items() if not hasattr(v, "shape") or v.shape == ()}
            _check_dbd(**{**dict(learning_rate=1e-2, kappa=1e-3, phi=0.2, theta=0.7, min_rate=1e-8,
                                 max_rate=1.0), **hp})

    def build(self) -> optax.GradientTransformation:
        factory = FACTORIES.get(self.name) or getattr(optax, self.name)
        return factory(**self.hyperparams)

    def scaled(self, factor: float) -> "Optimizer":
        """The same optimizer with every rate-like hyperparameter multiplied by ``factor``
        (``learning_rate`` and, for delta-bar-delta, ``kappa``, ``min_rate``, ``max_rate``)."""
        keys = ("learning_rate", "kappa", "min_rate", "max_rate")
        hp = {k: (v * factor if k in keys else v) for k, v in self.hyperparams.items()}
        return self.replace(hyperparams=hp)

    def starting_at(self, lr: float) -> "Optimizer":
        """:meth:`scaled` so that the initial ``learning_rate`` is ``lr`` (``ValueError`` when
        ``lr`` is not a positive number or this optimizer has no positive ``learning_rate``)."""
        import math

        if not isinstance(lr, (int, float)) or not (math.isfinite(lr) and lr > 0):
            raise ValueError(f"lr must be a positive number, got {lr!r}")
        base = self.hyperparams.get("learning_rate")
        if base is None or not float(base) > 0:
            raise ValueError(f"lr needs an Optimizer with a positive learning_rate ({self.name} has {base!r})")
        return self.scaled(float(lr) / float(base))


def as_transformation(optimizer: Any) -> optax.GradientTransformation:
    """An :class:`Optimizer` built, or an ``optax.GradientTransformation`` as it is."""
    return optimizer.build() if isinstance(optimizer, Optimizer) else optimizer
