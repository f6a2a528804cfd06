"""Linearizations of the truth model: full 26-state, one-sample map, and the
quasi-steady rigid-body model (rotor, inflow and servo states residualized).

Residualization: partition the state into slow (rigid body) ``s1`` and fast
(flap, inflow, servo) ``s2``; setting ``s2_dot = 0`` gives
``A_r = A11 - A12 A22^-1 A21``, ``B_r = B1 - A12 A22^-1 B2``. These use
``jnp.linalg.solve`` (LU): call them eagerly or under jit, not inside a vmapped
hot path (see HELPER_COMMON: batched-LU deadlock).
"""
from __future__ import annotations

import jax
import numpy as np

from mpnc_jax.compile import SETUP_COMPILER_OPTIONS
from mpnc_jax.compile import jit as mjit
from mpnc_jax.systems.helicopter import truth
from mpnc_jax.pytree import is_concrete
from mpnc_jax.systems.helicopter.design import residualize
from mpnc_jax.systems.helicopter.params import HelicopterParams

RIGID_IDX = tuple(range(12))  # u v w p q r phi theta psi x y z
MODE_IDX = tuple(range(8))  # u v w p q r phi theta: the states with dynamics at hover


def fast_indices(p: HelicopterParams) -> tuple[int, ...]:
    """Rotor, inflow and servo state indices (lambdaT only with the lag model: with the
    quasi-steady tail inflow its slot has zero dynamics and no influence)."""
    idx = list(range(12, 21))
    if p.tail_inflow_dynamic:
        idx.append(21)
    return tuple(idx + [22, 23, 24, 25])


def _deriv_and_jacobians(p: HelicopterParams, s: jax.Array, c: jax.Array):
    (A, B), d = jax.jacfwd(lambda s, c: (truth.deriv(p, s, c),) * 2, argnums=(0, 1), has_aux=True)(s, c)
    return d, A, B


@jax.jit
def deriv_and_jacobians(p: HelicopterParams, s: jax.Array, c: jax.Array):
    """``(s_dot (26,), A = d deriv/ds (26, 26), B = d deriv/dc (26, 4))`` in one program
    (plain ``jax.jit``: usable inside a user's jit, vmap or grad)."""
    return _deriv_and_jacobians(p, s, c)


#: :func:`deriv_and_jacobians` for eager set-up, top-level calls only: the Newton trim and
#: eager :func:`linearize` calls (the hover plant's among them) run this one program, so a
#: process compiles the truth model's Jacobian once; compiled with
#: :data:`mpnc_jax.compile.SETUP_COMPILER_OPTIONS`.
setup_deriv_and_jacobians = mjit(_deriv_and_jacobians, compiler_options=SETUP_COMPILER_OPTIONS)


def linearize(p: HelicopterParams, s: jax.Array, c: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Continuous Jacobians ``A = d deriv/ds`` (26, 26) and ``B = d deriv/dc`` (26, 4).

    Called eagerly it runs the trim's compiled program (:data:`setup_deriv_and_jacobians`);
    inside a jit, vmap or grad, the plain jitted :func:`deriv_and_jacobians`."""
    eager = is_concrete(*jax.tree.leaves((p, s, c)))
    _, A, B = (setup_deriv_and_jacobians if eager else deriv_and_jacobians)(p, s, c)
    return A, B


@jax.jit
def linearize_step(p: HelicopterParams, s: jax.Array, c: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Jacobians of the one-sample map ``step``: ``Phi`` (26, 26), ``Gamma`` (26, 4)."""
    return jax.jacfwd(truth.step, argnums=(1, 2))(p, s, c)


def rigid_body_linearization(p: HelicopterParams, s: jax.Array, c: jax.Array):
    """Quasi-steady rigid-body model in truth order (u v w p q r phi theta psi x y z):
    ``A_r`` (12, 12), ``B_r`` (12, 4), rotor/inflow/servo states residualized."""
    A, B = linearize(p, s, c)
    return residualize(A, B, RIGID_IDX, fast_indices(p))


def rigid_body_eigenvalues(p: HelicopterParams, s: jax.Array, c: jax.Array) -> np.ndarray:
    """Eigenvalues (8,) of the residualized model on (u v w p q r phi theta) (1/s).

    psi and the position states are pure integrators at a trim point (zero
    eigenvalues, density variation with altitude aside) and are dropped.
    """
    Ar, _ = rigid_body_linearization(p, s, c)
    idx = np.asarray(MODE_IDX)
    return np.linalg.eigvals(np.asarray(Ar)[np.ix_(idx, idx)])
