"""Open UH-60-class helicopter truth model (26 states), trim and linearization.

See ARCHITECTURE.md (conventions) and ``truth.py`` (state order, signs).
"""
from mpnc_jax.systems.helicopter.params import G_FTPS2, HelicopterParams
from mpnc_jax.systems.helicopter.truth import (
    N_STATE, N_U, STATE_NAMES, control_limits, density, deriv, diagnostics, step,
    tail_inflow_qs, with_qs_tail_inflow,
)
from mpnc_jax.systems.helicopter.trim import TrimResult, trim, trim_report
from mpnc_jax.systems.helicopter.linearize import (
    fast_indices, linearize, linearize_step, residualize, rigid_body_eigenvalues,
    rigid_body_linearization,
)

__all__ = [
    "G_FTPS2", "HelicopterParams", "N_STATE", "N_U", "STATE_NAMES", "control_limits",
    "density", "deriv", "diagnostics", "step", "tail_inflow_qs", "with_qs_tail_inflow",
    "TrimResult", "trim", "trim_report", "fast_indices", "linearize", "linearize_step",
    "residualize", "rigid_body_eigenvalues", "rigid_body_linearization",
]
