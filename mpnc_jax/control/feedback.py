"""Feedback-law controllers for closed-loop flights: LQ, heading-scheduled LQ, SDRE.

All follow :class:`mpnc_jax.control.controller.Controller` and act on the task's
tracking error ``e = task.tracking_error(x, k)`` with ``u = -K e`` (python-control
sign convention, ARCHITECTURE.md). ``plant`` is the controller's model: it
supplies ``observe`` and the discrete SDC pair ``sdc(x) -> (Phi, Gamma)``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from mpnc_jax import pytree
from mpnc_jax.control.controller import Controller
from mpnc_jax.linalg.riccati import solve_dare_certified
from mpnc_jax.control.sdre import sdre_gain


@jax.jit
def _lq_gain(plant, x, Q, R):
    Phi, Gamma = plant.sdc(x)
    return solve_dare_certified(Phi, Gamma, Q, R).K


def design_lq_gain(plant, x_design, Q, R):
    """Constant discrete LQ gain ``K (n_u, n_x)`` on ``plant.sdc(x_design)``.

    For a continuous SDC this is the LQ design on the Jacobian at ``x_design``
    when the SDC is evaluated at the design point (A(x0) x0 = f(x0) family).
    Raises ``ValueError`` when the design pair has no stabilizing solution.
    """
    K = _lq_gain(plant, jnp.asarray(x_design), jnp.asarray(Q), jnp.asarray(R))
    if not bool(jnp.all(jnp.isfinite(K))):
        raise ValueError("LQ design failed: (Phi, Gamma) at x_design is not stabilizable/detectable for Q, R")
    return K


class LQController(Controller):
    """Constant-gain LQ: ``u = -K e`` with ``K`` designed once (e.g. at hover, initial heading)."""

    K: jax.Array

    def init(self, plant, task, s0, key):
        return ()

    def act(self, plant, task, state, s, k):
        e = task.tracking_error(plant.observe(s), k)
        return -self.K @ e, state, {}


class HeadingLQController(Controller):
    """The hover LQ gain applied to the error expressed in the current heading frame.

    ``K`` was designed at heading ``psi_design``. Before applying it the inertial
    position error components ``pos_index`` (x, y) are rotated by
    ``psi_design - psi`` so that the gain sees the error as it would at its design
    heading. ``psi_index`` locates psi in the controller vector.
    """

    K: jax.Array
    psi_design: jax.Array
    psi_index: int = pytree.field(pytree_node=False, default=8)
    pos_index: tuple = pytree.field(pytree_node=False, default=(9, 10))

    def init(self, plant, task, s0, key):
        return ()

    def act(self, plant, task, state, s, k):
        x = plant.observe(s)
        e = task.tracking_error(x, k)
        a = self.psi_design - x[self.psi_index]
        c, sn = jnp.cos(a), jnp.sin(a)
        i, j = self.pos_index
        ex, ey = e[i], e[j]
        e = e.at[i].set(c * ex - sn * ey).at[j].set(sn * ex + c * ey)
        return -self.K @ e, state, {}


class SDREController(Controller):
    """SDRE: at every sample solve the DARE on ``plant.sdc(x)`` and apply ``u = -K(x) e``.

    ``fallback_K`` (e.g. the hover LQ gain) is used at states where the Riccati
    certificate fails; ``info["sdre_ok"]`` records which.
    """

    Q: jax.Array
    R: jax.Array
    fallback_K: jax.Array

    def init(self, plant, task, s0, key):
        return ()

    def gain(self, plant, x):
        return sdre_gain(plant.sdc, x, self.Q, self.R, discrete=True, fallback_K=self.fallback_K)

    def act(self, plant, task, state, s, k):
        x = plant.observe(s)
        g = self.gain(plant, x)
        e = task.tracking_error(x, k)
        return -g.K @ e, state, {"sdre_ok": g.ok}
