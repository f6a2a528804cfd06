"""Dense linear algebra for control, pure JAX (jit/vmap/grad, no LAPACK LU).

* :mod:`~mpnc_jax.linalg.solve`: ``gj_solve``, ``gj_inv`` (pivoted Gauss-Jordan).
* :mod:`~mpnc_jax.linalg.lyapunov`: ``solve_stein``, ``solve_lyapunov``.
* :mod:`~mpnc_jax.linalg.riccati`: ``solve_dare``, ``solve_care`` and their
  certified variants returning :class:`RiccatiSolution`.
* :mod:`~mpnc_jax.linalg.options`: :class:`RiccatiOptions` (solver settings as a value).
* :mod:`~mpnc_jax.linalg.discretize`: ``expm``, ``discretize`` (zero-order hold).
"""
from mpnc_jax.linalg.discretize import discretize, expm
from mpnc_jax.linalg.lyapunov import solve_lyapunov, solve_stein
from mpnc_jax.linalg.options import DEFAULT_OPTIONS, RiccatiOptions
from mpnc_jax.linalg.riccati import (
    RiccatiError,
    RiccatiSolution,
    solve_care,
    solve_care_certified,
    solve_dare,
    solve_dare_certified,
    spectral_radius,
)
from mpnc_jax.linalg.solve import gj_inv, gj_solve

__all__ = [
    "DEFAULT_OPTIONS",
    "RiccatiError",
    "RiccatiOptions",
    "RiccatiSolution",
    "discretize",
    "expm",
    "gj_inv",
    "gj_solve",
    "solve_care",
    "solve_care_certified",
    "solve_dare",
    "solve_dare_certified",
    "solve_lyapunov",
    "solve_stein",
    "spectral_radius",
]
