"""Plant-parameter uncertainty: a pytree of multipliers applied to a copy of HelicopterParams.

:class:`Perturbation` fields and the distribution :func:`sample` draws them from
at uncertainty ``scale`` (``z ~ N(0, 1)`` truncated to ``[-truncate, truncate]``,
default 2, independent per field):

    mass          multiplier  1 + scale * 0.05 z   (fuel / payload)
    Ixx Iyy Izz   multipliers 1 + scale * 0.10 z   (inertia estimates)
    lift_slope    multiplier  1 + scale * 0.05 z   (blade lift-curve slope a)
    tau_servo     multiplier  1 + scale * 0.20 z   (servo lag)
    cg_x, cg_z    additive    scale * 0.25 z, scale * 0.10 z  ft  (CG shift forward / down)

A CG shift ``d`` moves every CG-relative position ``r`` (hub, tail rotor,
fuselage, stabilator, fin) to ``r - d``. Lateral CG shift is not modelled (the
model's hub and fuselage sit on the plane of symmetry). The products of inertia
are kept. The sigma values are engineering estimates for a flight-test
weight/balance spread, not published data.

The truth model's RK4 substep must resolve the fastest sampled servo:
:func:`check_servo_integrable` rejects scales that would make a flight blow up
numerically (h / tau >= 2.785; with the default 2 substeps, scale <= ~1.6).

A multiplier must stay positive: :func:`sample` rejects a ``scale`` for which the
truncated range reaches ``<= 0.05``, and :func:`apply` raises ``ValueError`` for
non-finite or non-positive multipliers when called eagerly (concrete arrays).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax import pytree
from mpnc_jax.systems.helicopter.params import HelicopterParams

MULTIPLIERS = ("mass", "Ixx", "Iyy", "Izz", "lift_slope", "tau_servo")
OFFSETS = ("cg_x", "cg_z")
_POS_X = ("r_hub_x", "r_tr_x", "r_fus_x", "r_stab_x", "r_fin_x")
_POS_Z = ("r_hub_z", "r_tr_z", "r_fus_z", "r_stab_z", "r_fin_z")


@pytree.dataclass
class Perturbation:
    """Multipliers (1 = nominal) and additive CG offsets (ft, 0 = nominal)."""

    mass: jax.Array = 1.0
    Ixx: jax.Array = 1.0
    Iyy: jax.Array = 1.0
    Izz: jax.Array = 1.0
    lift_slope: jax.Array = 1.0
    tau_servo: jax.Array = 1.0
    cg_x: jax.Array = 0.0
    cg_z: jax.Array = 0.0


#: One-sigma spread at ``scale = 1`` (see module docstring).
SIGMA = Perturbation(mass=0.05, Ixx=0.10, Iyy=0.10, Izz=0.10, lift_slope=0.05, tau_servo=0.20, cg_x=0.25, cg_z=0.10)


def check_scale(scale: float, sigma: Perturbation = SIGMA, truncate: float = 2.0) -> None:
    """ValueError unless ``scale`` is finite, >= 0, and keeps every multiplier above 0.05."""
    scale = float(scale)
    if not np.isfinite(scale) or scale < 0:
        raise ValueError(f"uncertainty scale must be finite and >= 0, got {scale}")
    worst = max(float(getattr(sigma, f)) for f in MULTIPLIERS) * scale * truncate
    if 1.0 - worst <= 0.05:
        raise ValueError(f"uncertainty scale {scale} lets a multiplier reach {1.0 - worst:.2f} <= 0.05 "
                         f"(largest sigma x {truncate} truncation); use scale < {0.95 / (worst / scale):.2f}")


#: RK4's stability limit on the negative real axis, |h lambda| < 2.785.
RK4_REAL_LIMIT = 2.785


def check_servo_integrable(params: HelicopterParams, scale: float, sigma: Perturbation = SIGMA,
                           truncate: float = 2.0) -> None:
    """ValueError if the fastest sampled servo (``tau_servo`` at its truncated minimum) is
    beyond the RK4 substep's stability limit ``h / tau < 2.785`` (h = dt / n_substeps): such a
    flight would go non-finite for numerical, not physical, reasons."""
    tau_min = float(params.tau_servo) * (1.0 - float(scale) * float(sigma.tau_servo) * truncate)
    h = params.dt / params.n_substeps
    if tau_min <= 0 or h / tau_min >= RK4_REAL_LIMIT:
        n_need = int(params.dt / (RK4_REAL_LIMIT * max(tau_min, 1e-9))) + 1
        raise ValueError(f"uncertainty scale {scale}: servo time constant down to {tau_min:.4f} s is not "
                         f"integrable with RK4 substeps of {h:.4f} s (needs h / tau < {RK4_REAL_LIMIT}); use a "
                         f"smaller scale or params.n_substeps >= {n_need}")


def sample(key: jax.Array, scale, sigma: Perturbation = SIGMA, truncate: float = 2.0) -> Perturbation:
    """Draw a :class:`Perturbation` (jittable, vmappable over ``key``; ``scale`` may be traced), in
    ``scale``'s floating-point type (a Python float: the default, float64 under x64)."""
    names = MULTIPLIERS + OFFSETS
    z = jax.random.truncated_normal(key, -truncate, truncate, (len(names),), dtype=jnp.result_type(scale, 0.0))
    vals = {}
    for i, n in enumerate(names):
        base = 1.0 if n in MULTIPLIERS else 0.0
        vals[n] = base + scale * getattr(sigma, n) * z[i]
    return Perturbation(**vals)


def apply(params: HelicopterParams, pert: Perturbation) -> HelicopterParams:
    """A copy of ``params`` with ``pert`` applied (truth plant only)."""
    leaves = jax.tree.leaves(pert)
    if pytree.is_concrete(*leaves):
        arr = np.asarray([np.asarray(x, dtype=float) for x in leaves])
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"perturbation has non-finite entries: {pert}")
        mult = np.asarray([np.asarray(getattr(pert, n), dtype=float) for n in MULTIPLIERS])
        if np.any(mult <= 0):
            raise ValueError(f"perturbation multipliers must be positive: {pert}")
    upd = {n: getattr(params, n) * getattr(pert, n) for n in MULTIPLIERS}
    upd.update({n: getattr(params, n) - pert.cg_x for n in _POS_X})
    upd.update({n: getattr(params, n) - pert.cg_z for n in _POS_Z})
    return params.replace(**upd)
