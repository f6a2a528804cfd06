"""Ready-made set-ups: the paper's helicopter test flight, by controller name.

This is the edge where user-facing strings (CLI, benchmarks, notebooks) become
objects; everything below it takes objects.

Cost weights (eq. 3), Bryson-style, in controller order
(u, w, q, theta, v, p, phi, r, psi, x, y, z) and SI-free units (ft, ft/s, rad,
rad/s): ``Q = diag(1 / e_max^2)`` with ``e_max`` = 5 ft/s for body velocities,
0.35 rad/s (20 deg/s) for rates, 0.17 rad (10 deg) for roll/pitch and yaw,
4 ft for position; ``R = diag(1 / u_max^2)`` with ``u_max`` = 0.087 rad (5 deg)
for every blade angle; ``R_sat = 100 R`` on the part of a command beyond its
limit. Costs are then in "squared tolerated errors per sample" and summed over
the flight; ``weights_scale`` divides them all (SDRE design is invariant to it).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from mpnc_jax.control.feedback import HeadingLQController, LQController, SDREController, design_lq_gain
from mpnc_jax.flight import FlightSpec
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.reference import PathTask, n_samples, paper_path
from mpnc_jax.systems.helicopter.plant import HelicopterCrashMonitor, HelicopterPlant, hover_plant

CONTROLLERS = ("lq", "lq-heading", "sdre", "mpnc")

#: e_max per controller-state component (see module docstring).
E_MAX = np.array([5.0, 5.0, 0.35, 0.17, 5.0, 0.35, 0.17, 0.35, 0.17, 4.0, 4.0, 4.0])
U_MAX = np.full(4, 5.0 * math.pi / 180.0)


def default_weights(scale: float = 1.0) -> CostWeights:
    Q = np.diag(1.0 / E_MAX**2) / scale
    R = np.diag(1.0 / U_MAX**2) / scale
    return CostWeights.create(jnp.asarray(Q), jnp.asarray(R), jnp.asarray(100.0 * R))


class HelicopterScenario(NamedTuple):
    plant: HelicopterPlant
    task: PathTask
    weights: CostWeights
    monitor: HelicopterCrashMonitor
    s0: jnp.ndarray
    n_steps: int
    lq_gain: jnp.ndarray  # hover LQ gain at the initial heading (also the SDRE fallback)


_PLANT_CACHE: dict = {}


def helicopter_scenario(speed: float = 20.0, *, altitude_ft: float = 100.0, plant: HelicopterPlant | None = None,
                        weights: CostWeights | None = None) -> HelicopterScenario:
    """The paper's test flight at target ``speed`` ft/s: plant trimmed in hover at the start.

    The hover plant (trim + quasi-steady control linearization) is cached per
    altitude within the process.
    """
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be a finite positive number of ft/s, got {speed}")
    if plant is None:
        if altitude_ft not in _PLANT_CACHE:
            _PLANT_CACHE[altitude_ft] = hover_plant(altitude_ft=altitude_ft)
        plant = _PLANT_CACHE[altitude_ft]
    path = paper_path(speed)
    task = PathTask(path=path, trim_attitude=plant.trim_attitude, dt=plant.dt)
    pos0, _, psi0 = path.target(0.0)
    s0 = plant.initial_state(pos0, psi0)
    weights = default_weights() if weights is None else weights
    x0 = plant.observe(s0)
    K = design_lq_gain(plant, x0, weights.Q, weights.R)
    return HelicopterScenario(plant, task, weights, HelicopterCrashMonitor(), s0, n_samples(path, plant.dt), K)


def make_controller(name: str, sc: HelicopterScenario, **mpnc_options):
    """Controller object for a CLI name in ``CONTROLLERS``; ``mpnc_options`` go to the MPNC factory."""
    if name == "lq":
        return LQController(K=sc.lq_gain)
    if name == "lq-heading":
        return HeadingLQController(K=sc.lq_gain, psi_design=sc.plant.observe(sc.s0)[8])
    if name == "sdre":
        return SDREController(Q=sc.weights.Q, R=sc.weights.R, fallback_K=sc.lq_gain)
    if name == "mpnc":
        from mpnc_jax.mpnc.factory import helicopter_mpnc

        return helicopter_mpnc(sc, **mpnc_options)
    raise ValueError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")


def flight_spec(sc: HelicopterScenario, controller) -> FlightSpec:
    return FlightSpec(truth=sc.plant, model=sc.plant, controller=controller, task=sc.task,
                      weights=sc.weights, monitor=sc.monitor, n_steps=sc.n_steps)
