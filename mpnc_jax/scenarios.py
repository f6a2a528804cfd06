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

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax.control.feedback import HeadingLQController, LQController, SDREController, design_lq_gain
from mpnc_jax.flight import FlightSpec
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.reference import PathTask, n_samples, paper_max_speed, paper_path, paper_path_length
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


def check_speed(speed: float) -> float:
    """Validate a test-path target speed: finite, in ``(0, paper_max_speed()]`` ft/s."""
    vmax = paper_max_speed()
    if not (isinstance(speed, (int, float, np.floating, np.integer)) and math.isfinite(speed) and 0 < speed <= vmax):
        raise ValueError(f"speed must lie in (0, {vmax:.1f}] ft/s: the test path's speed profile "
                         f"(4 ft/s^2 ramps over {paper_path_length():.0f} ft) peaks at {vmax:.1f} ft/s; got {speed}")
    return float(speed)


@jax.jit
def _start_state(plant: HelicopterPlant, path):
    pos0, _, psi0 = path.target(0.0)
    s0 = plant.initial_state(pos0, psi0)
    return s0, plant.observe(s0)


def helicopter_scenario(speed: float = 20.0, *, altitude_ft: float = 100.0, plant: HelicopterPlant | None = None,
                        weights: CostWeights | None = None, status=None) -> HelicopterScenario:
    """The paper's test flight at target ``speed`` ft/s: plant trimmed in hover at the start.

    ``speed`` must lie in ``(0, paper_max_speed()]`` (52.6 ft/s; ``ValueError``
    otherwise). The hover plant (trim + quasi-steady control linearization) is
    cached per altitude within the process. ``status``: optional callable told one
    line per set-up phase (trimming, linearizing, designing).
    """
    check_speed(speed)
    if plant is None:
        if altitude_ft not in _PLANT_CACHE:
            _PLANT_CACHE[altitude_ft] = hover_plant(altitude_ft=altitude_ft, status=status)
        plant = _PLANT_CACHE[altitude_ft]
    path = paper_path(speed)
    task = PathTask(path=path, trim_attitude=plant.trim_attitude, dt=plant.dt)
    s0, x0 = _start_state(plant, path)
    weights = default_weights() if weights is None else weights
    if status is not None:
        status("designing the hover LQ gain")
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
        return helicopter_mpnc(sc, **mpnc_options)
    raise ValueError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")


def flight_spec(sc: HelicopterScenario, controller, n_steps: int | None = None) -> FlightSpec:
    """FlightSpec of the scenario for ``controller``; ``n_steps`` (default: the whole path) shortens it."""
    n = sc.n_steps if n_steps is None else int(n_steps)
    if n < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    return FlightSpec(truth=sc.plant, model=sc.plant, controller=controller, task=sc.task,
                      weights=sc.weights, monitor=sc.monitor, n_steps=n)


#: Feature scales for the helicopter network inputs (``helicopter_features`` order:
#: u v w [ft/s], p q r [rad/s], sin/cos of psi theta phi, then e in controller order):
#: the network sees ``z / Z_SCALE`` of order one.
Z_SCALE = np.concatenate([np.full(3, 20.0), np.full(3, 0.3), np.ones(6), E_MAX])


#: Delta-bar-delta settings for the helicopter at ``default_weights()``. The rates are
#: weight change per unit of cost gradient, so they scale with 1 / (cost scale). Chosen
#: by a sweep over one 25-sample horizon at four points of an SDRE flight (level 1,
#: 10 epochs): initial rate 1e-6 / 2e-6 / 5e-6 (kappa = rate / 10) and adam(1e-3);
#: 2e-6 lowered the horizon cost most reliably (227 -> 25, 406 -> 49, 154 -> 87);
#: 5e-6 overshot for the first epochs, the paper-style kappa = 1e-3 with rate 1e-2
#: diverged to NaN in the first update.
HELICOPTER_DBD = dict(learning_rate=2e-6, kappa=2e-7, phi=0.2, theta=0.7, max_rate=1e-4)


_OPTIMIZERS: dict = {}


def helicopter_mpnc(sc: HelicopterScenario, *, level="3", hidden: int = 200, horizon: int = 25, update: int = 5,
                    epochs: int = 10, alpha: float = 0.7, cost_to_go: bool = True, seed: int = 0,
                    optimizer=None):
    """The paper's MPNC for the helicopter scenario (defaults: 200 neurons, 25/5, 10 epochs, level 3).

    The network's initialization seed is the flight's PRNG key (``mpnc fly --seed``);
    ``seed`` is accepted here for the CLI's option set and not used otherwise.
    """
    from mpnc_jax.mpnc.controller import MPNCController
    from mpnc_jax.mpnc.jacobians import strategy_for_level
    from mpnc_jax.mpnc.optim import delta_bar_delta
    from mpnc_jax.mpnc.policy import helicopter_features
    from mpnc_jax.mpnc.train import MPNCConfig

    del seed
    if optimizer is None:
        # one instance per process: the optimizer is a static jit argument (hashed by
        # identity), so a fresh instance per controller would recompile every update
        optimizer = _OPTIMIZERS.setdefault("dbd", delta_bar_delta(**HELICOPTER_DBD))
    cfg = MPNCConfig(hidden=int(hidden), horizon=int(horizon), update=int(update), epochs=int(epochs),
                     alpha=float(alpha), use_cost_to_go=bool(cost_to_go))
    return MPNCController.create(sc.plant, sc.weights, cfg, strategy=strategy_for_level(level),
                                 optimizer=optimizer, features=helicopter_features,
                                 z_scale=jnp.asarray(Z_SCALE), fallback_K=sc.lq_gain)
