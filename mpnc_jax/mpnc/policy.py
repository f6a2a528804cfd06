"""The MPNC network ``Nnet(x, e; w)`` and the composite control law (eq. 5).

* :class:`MLP`: one hidden ``tanh`` layer (flax.linen), linear output. The
  output layer starts at ``init_scale`` times the usual LeCun initialization
  (1e-3 by default) so that at first the SDRE term dominates the control.
* :class:`Policy`: a frozen pytree bundling the network, the feature map
  ``features(x, e) -> z (n_f,)`` (static callable), a per-feature input scale
  and the per-control output scale (control units, e.g. rad). The network
  output is ``u_scale * MLP(z / z_scale)``: a deviation from ``u_trim``.
* :func:`composite`: eq. 5 in the project's sign convention (ARCHITECTURE.md),
  ``u = alpha * Nnet(x, e; w) - (1 - alpha) * K(x) e``.
* :func:`concat_features` (default). Plant packages supply their own feature maps
  (the helicopter's: ``mpnc_jax.systems.helicopter.scenario.helicopter_features``).
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import linen as nn

from mpnc_jax import pytree


def concat_features(x: jax.Array, e: jax.Array) -> jax.Array:
    """Default feature map: ``concatenate([x, e])``, shape ``(2 n_x,)``."""
    return jnp.concatenate([x, e])


class MLP(nn.Module):
    """``z (n_f,) -> (n_out,)``: Dense(hidden) - tanh - Dense(n_out); output layer scaled by ``init_scale``.

    ``param_dtype``: parameter dtype (:meth:`Policy.create` uses JAX's default float,
    float64 when x64 is enabled).
    """

    hidden: int
    n_out: int
    init_scale: float = 1e-3
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        dt = self.param_dtype
        h = jnp.tanh(nn.Dense(self.hidden, param_dtype=dt, dtype=dt, name="hidden")(z))
        out_init = nn.initializers.variance_scaling(self.init_scale ** 2, "fan_in", "truncated_normal")
        return nn.Dense(self.n_out, kernel_init=out_init, bias_init=nn.initializers.zeros,
                        param_dtype=dt, dtype=dt, name="out")(h)


class Policy(pytree.PyTreeNode):
    """The network ``Nnet(x, e; w)`` with its feature map and scales.

    Fields:
      net: :class:`MLP` (static).
      features: ``(x (n_x,), e (n_x,)) -> z (n_f,)`` (static callable).
      z_scale: ``(n_f,)`` or scalar; the network sees ``z / z_scale``.
      u_scale: ``(n_u,)`` or scalar; output in control units, ``u_scale * MLP``.
    """

    net: MLP = pytree.field(pytree_node=False)
    features: Callable = pytree.field(pytree_node=False, default=concat_features)
    z_scale: jax.Array = 1.0
    u_scale: jax.Array = 1.0

    @classmethod
    def create(cls, n_u: int, hidden: int, *, features: Callable = concat_features,
               z_scale=1.0, u_scale=1.0, init_scale: float = 1e-3) -> "Policy":
        """Build a policy with ``hidden`` tanh units and ``n_u`` outputs."""
        if int(hidden) < 1 or int(n_u) < 1:
            raise ValueError(f"Policy: hidden and n_u must be >= 1, got hidden={hidden}, n_u={n_u}")
        dtype = jnp.zeros(()).dtype          # float64 under x64, else float32
        return cls(MLP(int(hidden), int(n_u), float(init_scale), dtype), features,
                   jnp.asarray(z_scale), jnp.asarray(u_scale))

    def init(self, key: jax.Array, n_x: int):
        """Flax parameters for controller-space dimension ``n_x``."""
        z = self.features(jnp.zeros((n_x,)), jnp.zeros((n_x,)))
        return self.net.init(key, z)

    def __call__(self, params, x: jax.Array, e: jax.Array) -> jax.Array:
        """Network control deviation ``(n_u,)`` for state ``x`` and error ``e`` (both ``(n_x,)``)."""
        z = self.features(x, e) / self.z_scale
        return self.u_scale * self.net.apply(params, z)


def composite(alpha: jax.Array, u_net: jax.Array, K: jax.Array, e: jax.Array) -> jax.Array:
    """Eq. 5, project sign convention: ``alpha * u_net - (1 - alpha) * K @ e``.

    ``u_net (n_u,)``, ``K (n_u, n_x)`` the SDRE gain (``u_sd = -K e``), ``e (n_x,)``.
    ``alpha = 1``: the network alone; ``alpha = 0``: the SDRE alone.
    """
    return alpha * u_net - (1.0 - alpha) * (K @ e)
