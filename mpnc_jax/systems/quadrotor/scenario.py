"""The quadrotor test flight as a :class:`mpnc_jax.scenario.Scenario`: the Crazyflie 2.0
on the climbing figure-eight.

Cost weights (eq. 3), Bryson's rule (:meth:`CostWeights.bryson`), controller order
(x, y, z, vx, vy, vz, phi, theta, psi, p, q, r), SI units: ``e_max`` = 0.1 m for
position, 0.5 m/s for velocity, 0.2 rad (11.5 deg) for roll, pitch and yaw, 2 rad/s for
roll/pitch rate and 1 rad/s for yaw rate; ``u_max`` = 0.1 N thrust (0.38 m g) and 2e-3
N m (roll, pitch) and 1.5e-3 N m (yaw) torque, about a quarter of the torque the mixer
delivers at hover; ``R_sat = 100 R`` on the part of a command beyond its box. Costs are
then in squared tolerated errors per sample, summed over the flight.

Controllers come from the generic factory (:func:`mpnc_jax.scenario.make_controller`):
``lq``, ``lq-heading``, ``sdre``, ``mpnc``. This module adds the network features
(:func:`quadrotor_features`, :data:`Z_SCALE`), the measured MPNC rates
(:func:`quadrotor_optimizer`).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from mpnc_jax.compile import SETUP_COMPILER_OPTIONS, jit
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.mpnc.optim import Optimizer
from mpnc_jax.scenario import CONTROLLERS as GENERIC_CONTROLLERS
from mpnc_jax.scenario import Scenario, build_scenario, flight_spec, make_controller, mpnc_controller  # noqa: F401
from mpnc_jax.systems.quadrotor.path import FigureEightTask, figure_eight, n_samples
from mpnc_jax.systems.quadrotor.plant import QuadrotorCrashMonitor, QuadrotorPlant, hover_plant

__all__ = ["CONTROLLERS", "E_MAX", "U_MAX", "Z_SCALE", "QUADROTOR_DBD", "QUADROTOR_OPTIMIZER", "MPNC_DEFAULTS",
           "default_weights", "quadrotor_scenario", "quadrotor_features", "quadrotor_optimizer"]

CONTROLLERS = GENERIC_CONTROLLERS

#: Tolerated error per controller-state component (module docstring).
E_MAX = np.array([0.1, 0.1, 0.1, 0.5, 0.5, 0.5, 0.2, 0.2, 0.2, 2.0, 2.0, 1.0])
#: Tolerated control deviation (N, N m).
U_MAX = np.array([0.1, 2e-3, 2e-3, 1.5e-3])


def default_weights(scale: float = 1.0) -> CostWeights:
    """Bryson weights ``Q = diag(1/E_MAX^2)/scale``, ``R = diag(1/U_MAX^2)/scale``, ``R_sat = 100 R``."""
    return CostWeights.bryson(E_MAX, U_MAX, sat_factor=100.0, scale=scale)


#: Controller-state indices of the body rates and Euler angles.
_RATES = (9, 10, 11)
_ANGLES = (6, 7, 8)


def quadrotor_features(x, e):
    """MPNC network inputs ``(24,)``: NED velocity (3), body rates (3), sin and cos of
    (phi, theta, psi) (6), and the tracking error (12). Position enters only through e
    (the dynamics are translation invariant).
    """
    if x.shape != (12,) or e.shape != (12,):
        raise ValueError(f"quadrotor_features expects x, e of shape (12,), got {x.shape}, {e.shape}")
    ang = x[jnp.asarray(_ANGLES)]
    return jnp.concatenate([x[3:6], x[jnp.asarray(_RATES)], jnp.sin(ang), jnp.cos(ang), e])


#: Feature scales: the network sees ``z / Z_SCALE`` of order one (velocity 1 m/s,
#: rates 2 rad/s, sin/cos 1, error in units of ``E_MAX``).
Z_SCALE = np.concatenate([np.ones(3), np.full(3, 2.0), np.ones(6), E_MAX])

#: Delta-bar-delta settings measured for the quadrotor at ``default_weights()`` with the
#: network's output scale ``U_MAX`` (the quadrotor branch, before box limits were first
#: class). Rates are weight change per unit of cost gradient, so they scale with
#: 1 / (cost scale): a 25-sample horizon here costs 4-35 (the helicopter's 150-400).
#: Chosen by a sweep over one update (level 3, 50 neurons, 10 epochs, kappa = rate / 10)
#: from four states of an SDRE flight (samples 50, 120, 200, 300), horizon cost first ->
#: last epoch: rate 1e-5: 15.9->9.1, 30.6->23.5, 35.0->23.0, 4.5->3.5; 1e-4: ->7.8, 11.1,
#: 9.8, 3.3; 2e-4 and 4e-4 about the same as 1e-4; 1e-3 and 1e-2 diverged (1e24 to 1e300)
#: at all four. So 1e-4, with the rate capped at 3e-4, a factor 3 below the divergent 1e-3.
QUADROTOR_DBD = dict(learning_rate=1e-4, kappa=1e-5, phi=0.2, theta=0.7, max_rate=3e-4)


def _curvature(weights: CostWeights, u_scale) -> float:
    return float(np.mean(np.diag(np.asarray(weights.R)) * np.asarray(u_scale) ** 2))


def quadrotor_optimizer(model: QuadrotorPlant, weights: CostWeights | None = None) -> Optimizer:
    """:data:`QUADROTOR_DBD` carried over to the core's output scale (half the box span).

    The network's output is now ``u_scale * net`` with ``u_scale = (u_max - u_min) / 2``
    instead of ``U_MAX``; the cost's curvature in the output weights grows with
    ``mean_i(R_ii u_scale_i^2)`` (from 1 to about 16.8 for the Crazyflie), so the measured
    rates are divided by that ratio (the rule of :func:`mpnc_jax.scenario.default_optimizer`,
    applied to the measured rates instead of its helicopter calibration).
    """
    weights = default_weights() if weights is None else weights
    half_span = 0.5 * (np.asarray(model.u_max) - np.asarray(model.u_min))
    factor = _curvature(weights, U_MAX) / _curvature(weights, half_span)
    return Optimizer("delta_bar_delta", dict(QUADROTOR_DBD)).scaled(factor)


#: The carried-over rates for the default Crazyflie (equal settings share compiled programs).
QUADROTOR_OPTIMIZER = quadrotor_optimizer(hover_plant())

#: The quadrotor's MPNC defaults over the paper's (:func:`mpnc_jax.scenario.mpnc_defaults`;
#: explicit options win): none. The paper's 200 neurons, 25/5, 10 epochs, level 3,
#: alpha 0.7 and cost-to-go fly the whole path (``mpnc compare``: flight cost 78.3).
#: ``{"hidden": 50}`` would make each update about 4 times cheaper for about 3 % more
#: flight cost (quadrotor branch, level 3, key 0, output scale ``U_MAX``: 80.2 against
#: 78.0; here, with the box's half span as output scale, 80.5 against 78.3). alpha 0.7
#: suits the quadrotor: the untrained network gives ~0, and 0.3 of the hover LQ gain still
#: stabilizes the design model at hover (closed-loop spectral radius 0.967 against 0.929
#: with the full gain).
MPNC_DEFAULTS: dict = {}


@jit(compiler_options=SETUP_COMPILER_OPTIONS)
def _start(plant: QuadrotorPlant, task: FigureEightTask):
    x_des0 = task.desired_at(0.0)
    return plant.initial_state(x_des0[0:3], x_des0[8])


def quadrotor_scenario(speed: float | None = None, *, plant: QuadrotorPlant | None = None, path=None,
                       weights: CostWeights | None = None, truth=None, status=None) -> Scenario:
    """Hover at the path start, then the figure-eight.

    ``speed`` (m/s): crossing-point speed of the figure-eight (:func:`.path.figure_eight`;
    None: the default path, 2.67 m/s); ``path`` replaces the path altogether.
    ``truth``: the plant flown (default: ``plant`` itself; e.g. a
    :class:`~mpnc_jax.systems.quadrotor.plant.QuadrotorTruth` with perturbed parameters,
    which then starts hovering at its own rotor speed; ``plant`` defaults to its model).
    """
    if plant is None:
        plant = hover_plant() if truth is None else truth.model
    if path is None:
        path = figure_eight(speed=speed)
    elif speed is not None:
        raise ValueError("quadrotor_scenario: give speed or path, not both")
    task = FigureEightTask(path=path, dt=plant.dt)
    s0 = _start(plant if truth is None else truth, task)
    weights = default_weights() if weights is None else weights
    optimizer = quadrotor_optimizer(plant, weights)   # a value: equal rates share compiled programs
    monitor = QuadrotorCrashMonitor(omega_max=float((plant.params if truth is None else truth.params).omega_max))
    return build_scenario("quadrotor", plant, task, weights, n_steps=n_samples(path, plant.dt), s0=s0, truth=truth,
                          monitor=monitor, features=quadrotor_features, z_scale=Z_SCALE, optimizer=optimizer,
                          mpnc_defaults=MPNC_DEFAULTS, status=status)
