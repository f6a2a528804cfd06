"""The cart-pole flight: balance the pole while the cart follows ``p_ref(t) = A sin(w t)``.

Task: :class:`~mpnc_jax.systems.base.TrajectoryTask` with ``x_ref(t) = (A sin wt, 0,
A w cos wt, 0)``, ``A = 0.5`` m, period 4 s; the cart position is the task's position
(metrics in m). Start: pole 20 deg (0.35 rad) off upright, at rest. Length 10 s (200
samples of 0.05 s).

Weights, Bryson's rule (:meth:`CostWeights.bryson`): ``e_max`` = 0.316 m, 0.316 rad, 1 m/s,
1 rad/s, ``u_max`` = 4.47 N (the weights ``Q = diag(10, 10, 1, 1)``, ``R = 0.05`` of
notebook 05 before it became this package); ``R_sat = 100 R``.

MPNC default ``alpha = 0.3``: eq. 5 scales the SDRE term by ``1 - alpha`` and the network
starts near zero, so ``(1 - alpha) K`` must hold the pole on its own at first; with the
paper's 0.7 (SDRE share 0.3) the pole fell before the network had learned anything.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.scenario import Scenario, build_scenario
from mpnc_jax.systems.base import TrajectoryTask
from mpnc_jax.systems.cartpole.plant import DT, cartpole_plant
from mpnc_jax.systems.envelope import CRASH_ATTITUDE, CRASH_NONFINITE, CRASH_TRACKING, CrashMonitor

__all__ = ["CartPoleMonitor", "cartpole_scenario", "cartpole_task", "default_weights", "E_MAX", "U_MAX",
           "N_STEPS", "S0", "Z_SCALE"]

E_MAX = np.array([0.1 ** 0.5, 0.1 ** 0.5, 1.0, 1.0])
U_MAX = np.array([20.0 ** 0.5])
N_STEPS = 200
S0 = np.array([0.0, 0.35, 0.0, 0.0])
#: Network input scales (features ``concat(x, e)``): m, rad, m/s, rad/s, twice.
Z_SCALE = np.array([1.0, 0.5, 2.0, 2.0] * 2)


def default_weights(scale: float = 1.0) -> CostWeights:
    return CostWeights.bryson(E_MAX, U_MAX, sat_factor=100.0, scale=scale)


class CartPoleMonitor(CrashMonitor):
    """Ends a flight on a non-finite state, the pole past ``max_angle`` (rad) from upright
    ("attitude limit"), or the cart more than ``max_error`` m off its reference."""

    max_error: float = 5.0
    max_angle: float = 0.5 * np.pi

    def check(self, s, x, e):
        code = jnp.where(jnp.abs(e[0]) > self.max_error, CRASH_TRACKING, 0)
        code = jnp.where(jnp.abs(x[1]) > self.max_angle, CRASH_ATTITUDE, code)
        return jnp.where(jnp.all(jnp.isfinite(s)), code, CRASH_NONFINITE).astype(jnp.int32)


def cartpole_task(n_steps: int = N_STEPS, amplitude: float = 0.5, period: float = 4.0, dt: float = DT):
    """Cart position ``amplitude sin(2 pi t / period)`` (m), pole upright."""
    w = 2.0 * np.pi / period
    return TrajectoryTask.from_function(
        lambda t: jnp.stack([amplitude * jnp.sin(w * t), 0.0 * t, amplitude * w * jnp.cos(w * t), 0.0 * t]),
        n_steps, dt, position_index=(0,), position_units="m")


def cartpole_scenario(*, n_steps: int = N_STEPS, s0=S0, weights: CostWeights | None = None, status=None) -> Scenario:
    """The cart-pole :class:`~mpnc_jax.scenario.Scenario` (module docstring)."""
    model = cartpole_plant()
    return build_scenario("cartpole", model, cartpole_task(n_steps), default_weights() if weights is None else weights,
                          n_steps=n_steps, s0=jnp.asarray(s0, model.x_trim.dtype), monitor=CartPoleMonitor(),
                          z_scale=Z_SCALE, mpnc_defaults={"alpha": 0.3}, status=status)
