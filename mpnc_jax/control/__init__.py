"""Controllers built on the Riccati solvers: LQR, SDRE, automatic SDC."""
from mpnc_jax.control.lqr import dlqr, lqr
from mpnc_jax.control.sdc import auto_sdc, auto_sdc_joint, gauss_legendre_01, sdc_matrix
from mpnc_jax.control.sdre import SDRE, SDREGain, sdre_gain

__all__ = [
    "SDRE",
    "SDREGain",
    "auto_sdc",
    "auto_sdc_joint",
    "dlqr",
    "gauss_legendre_01",
    "lqr",
    "sdc_matrix",
    "sdre_gain",
]
