"""mpnc_jax: differentiable nonlinear control in JAX.

Riccati solvers, LQR and SDRE control, the Model Predictive Neural Control (MPNC)
method of Wan & Bogdanov on a generic plant interface, and plant packages
(helicopter, quadrotor, cart-pole) registered for the ``mpnc`` CLI.

Precision: Riccati solves, trim and linearization need float64. mpnc_jax does
not change JAX's global settings at import; call ``mpnc_jax.enable_x64()`` (or
``jax.config.update("jax_enable_x64", True)``) before use. The ``mpnc`` CLI and
the test-suite do this themselves.
"""

__version__ = "0.1.0"

from mpnc_jax.control import SDRE, SDREGain, auto_sdc, auto_sdc_joint, dlqr, lqr, sdre_gain
from mpnc_jax.linalg import (
    RiccatiError,
    RiccatiOptions,
    RiccatiSolution,
    discretize,
    expm,
    gj_solve,
    solve_care,
    solve_care_certified,
    solve_dare,
    solve_dare_certified,
    solve_lyapunov,
    solve_stein,
)

__all__ = [
    "RiccatiError",
    "RiccatiOptions",
    "RiccatiSolution",
    "SDRE",
    "SDREGain",
    "auto_sdc",
    "auto_sdc_joint",
    "discretize",
    "dlqr",
    "enable_x64",
    "expm",
    "gj_solve",
    "lqr",
    "sdre_gain",
    "solve_care",
    "solve_care_certified",
    "solve_dare",
    "solve_dare_certified",
    "solve_lyapunov",
    "solve_stein",
]


def enable_x64(enable: bool = True) -> None:
    """Turn on JAX float64 (``jax_enable_x64``). Needed for Riccati, trim, linearization."""
    import jax

    jax.config.update("jax_enable_x64", bool(enable))
