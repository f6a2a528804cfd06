"""MPNC cost: eq. 3 stage cost with the saturation penalty, eq. 10 cost-to-go.

    L(e, u)   = e'Q e + u'R u + u_over' R_sat u_over          (eq. 3)
    phi(e, P) = e'P e,   P = P(x_N) the SDRE Riccati solution  (eq. 10)

``e (n_x,)`` is the tracking error in controller space, ``u (n_u,)`` the control
deviation from ``plant.u_trim`` and ``u_over = plant.u_over(u)`` the amount by
which the commanded control ``u_trim + u`` exceeds ``+-u_limits`` (zero inside).
The SDRE design inside the rollout uses the same ``Q`` and ``R``, so ``e'P e`` is
the SDRE's own infinite-horizon cost from the end of the horizon (a control
Lyapunov function).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax import pytree


class CostWeights(pytree.PyTreeNode):
    """Weights of eq. 3: ``Q (n_x, n_x)``, ``R (n_u, n_u)``, ``R_sat (n_u, n_u)``.

    ``Q`` symmetric PSD, ``R`` symmetric PD (also the SDRE design weights),
    ``R_sat`` symmetric PSD. Use :meth:`create` for eager validation.
    """

    Q: jax.Array
    R: jax.Array
    R_sat: jax.Array

    @classmethod
    def bryson(cls, e_max, u_max, *, sat_factor: float = 100.0, scale: float = 1.0) -> "CostWeights":
        """Bryson's rule: ``Q = diag(1 / e_max^2) / scale``, ``R = diag(1 / u_max^2) / scale``,
        ``R_sat = sat_factor R``.

        ``e_max (n_x,)``: the error tolerated in each controller-state component;
        ``u_max (n_u,)``: the control deviation tolerated per control (control units).
        Costs are then "squared tolerated errors per sample"; ``scale`` divides them all
        (SDRE design is invariant to it).
        """
        e_max = np.asarray(e_max, dtype=float)
        u_max = np.asarray(u_max, dtype=float)
        for name, v in (("e_max", e_max), ("u_max", u_max)):
            if v.ndim != 1 or not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ValueError(f"CostWeights.bryson: {name} must be a 1-D array of finite positive values, got {v}")
        R = np.diag(1.0 / u_max ** 2) / scale
        return cls.create(jnp.asarray(np.diag(1.0 / e_max ** 2) / scale), jnp.asarray(R), jnp.asarray(sat_factor * R))

    @classmethod
    def create(cls, Q, R, R_sat=None) -> "CostWeights":
        """Validated weights (``R_sat`` defaults to zeros). Raises ``ValueError`` on bad input."""
        Q = jnp.asarray(Q)
        R = jnp.asarray(R)
        R_sat = jnp.zeros_like(R) if R_sat is None else jnp.asarray(R_sat)
        for name, M in (("Q", Q), ("R", R), ("R_sat", R_sat)):
            if M.ndim != 2 or M.shape[0] != M.shape[1]:
                raise ValueError(f"CostWeights: {name} must be square 2-D, got shape {M.shape}")
            Mn = np.asarray(M)
            if not np.all(np.isfinite(Mn)):
                raise ValueError(f"CostWeights: {name} has non-finite entries")
            if not np.allclose(Mn, Mn.T, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(Mn).max())):
                raise ValueError(f"CostWeights: {name} must be symmetric")
        if R_sat.shape != R.shape:
            raise ValueError(f"CostWeights: R_sat shape {R_sat.shape} != R shape {R.shape}")
        if np.linalg.eigvalsh(np.asarray(R)).min() <= 0:
            raise ValueError("CostWeights: R must be positive definite")
        for name, M in (("Q", Q), ("R_sat", R_sat)):
            if np.linalg.eigvalsh(np.asarray(M)).min() < -1e-12 * max(1.0, float(np.abs(M).max())):
                raise ValueError(f"CostWeights: {name} must be positive semi-definite")
        return cls(Q, R, R_sat)


def stage_cost(plant, weights: CostWeights, e: jax.Array, u: jax.Array) -> jax.Array:
    """Eq. 3 ``L(e, u)`` (scalar) for error ``e (n_x,)`` and control deviation ``u (n_u,)``."""
    uo = plant.u_over(u)
    return e @ weights.Q @ e + u @ weights.R @ u + uo @ weights.R_sat @ uo


def terminal_cost(P: jax.Array, e: jax.Array) -> jax.Array:
    """Eq. 10 cost-to-go ``e' P e`` (scalar); ``P (n_x, n_x)``, ``e (n_x,)``."""
    return e @ P @ e
