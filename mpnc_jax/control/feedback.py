"""Feedback-law controllers for closed-loop flights: LQ, heading-scheduled LQ, SDRE.

All follow :class:`mpnc_jax.control.controller.Controller` and act on the tracking
error ``obs.e`` of the sample's observation with ``u = -K e`` (python-control sign
convention, ARCHITECTURE.md). ``model`` is the controller's model: it supplies the
discrete SDC pair ``sdc(x) -> (Phi, Gamma)``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from mpnc_jax.compile import SETUP_COMPILER_OPTIONS, aot, jit
from mpnc_jax.control.controller import Controller
from mpnc_jax.linalg.riccati import solve_dare_certified
from mpnc_jax.control.sdre import SDRE


@jit(compiler_options=SETUP_COMPILER_OPTIONS)
def _lq_gain(plant, x, Q, R):
    Phi, Gamma = plant.sdc(x)
    return solve_dare_certified(Phi, Gamma, Q, R).K


def design_lq_gain(plant, x_design, Q, R):
    """Constant discrete LQ gain ``K (n_u, n_x)`` on ``plant.sdc(x_design)`` (eager; float64
    when ``jax_enable_x64`` is on, as the toolkit's set-up makes it).

    For a continuous SDC this is the LQ design on the Jacobian at ``x_design``
    when the SDC is evaluated at the design point (A(x0) x0 = f(x0) family).
    Raises ``ValueError`` when the design pair has no stabilizing solution. The
    program is compiled once per process and shapes (:func:`mpnc_jax.compile.aot`;
    :func:`precompile_lq_gain` compiles it ahead).
    """
    args = (plant, jnp.asarray(x_design), jnp.asarray(Q), jnp.asarray(R))
    K = aot(_lq_gain, *args)[0](*args)
    if not bool(jnp.all(jnp.isfinite(K))):
        raise ValueError("LQ design failed: (Phi, Gamma) at x_design is not stabilizable/detectable for Q, R")
    return K


def precompile_lq_gain(plant, Q, R) -> float:
    """Compile :func:`design_lq_gain`'s program for ``plant``'s shapes and the weights;
    returns the compile seconds (0 when already compiled).

    ``plant`` may hold placeholder values of the right shapes and dtypes (only its
    structure, shapes and static fields matter), so a plant package can compile the
    design in a worker thread while it is still trimming the real plant; the later
    :func:`design_lq_gain` then runs the executable (or waits for that compile).
    """
    x = jnp.zeros(plant.n_x, dtype=jnp.result_type(float))
    return aot(_lq_gain, plant, x, jnp.asarray(Q), jnp.asarray(R))[1]


class LQController(Controller):
    """Constant-gain LQ: ``u = -K e`` with ``K`` designed once (e.g. at hover, initial heading)."""

    K: jax.Array

    def init(self, model, task, m0, key):
        return ()

    def act(self, model, task, state, obs, k):
        return -self.K @ obs.e, state, {}


class HeadingLQController(Controller):
    """The hover LQ gain applied to the error expressed in the current heading frame.

    ``K`` was designed at heading ``psi_design``. Before applying it the first two
    inertial position error components (``task.position_index[:2]``, north and
    east) are rotated by ``psi_design - psi`` (``psi = x[task.heading_index]``) so
    that the gain sees the error as it would at its design heading. The task must
    declare both indices (``ValueError`` at trace time otherwise).
    """

    K: jax.Array
    psi_design: jax.Array

    def init(self, model, task, m0, key):
        if task.heading_index is None or task.position_index is None:
            raise ValueError(f"HeadingLQController needs a task with heading_index and position_index; "
                             f"{type(task).__name__} has {task.heading_index!r}, {task.position_index!r}")
        return ()

    def act(self, model, task, state, obs, k):
        a = self.psi_design - obs.x[task.heading_index]
        c, sn = jnp.cos(a), jnp.sin(a)
        i, j = task.position_index[0], task.position_index[1]
        e = obs.e
        ex, ey = e[i], e[j]
        e = e.at[i].set(c * ex - sn * ey).at[j].set(sn * ex + c * ey)
        return -self.K @ e, state, {}


class SDREController(Controller):
    """SDRE: at every sample solve the DARE on ``model.sdc(x)`` and apply ``u = -K(x) e``.

    ``sdre`` is the design object (:class:`mpnc_jax.control.sdre.SDRE`: weights and
    fallback gain, used where the Riccati certificate fails); MPNC uses the same
    object for its inner law and cost-to-go. ``info["sdre_ok"]`` records where the
    solve was certified.
    """

    sdre: SDRE

    def init(self, model, task, m0, key):
        return ()

    def gain(self, model, x):
        return self.sdre.gain(model.sdc, x)

    def act(self, model, task, state, obs, k):
        g = self.gain(model, obs.x)
        return -g.K @ obs.e, state, {"sdre_ok": g.ok}
