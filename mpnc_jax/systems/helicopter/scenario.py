"""The paper's helicopter test flight as a :class:`mpnc_jax.scenario.Scenario`.

Cost weights (eq. 3), Bryson's rule (:meth:`CostWeights.bryson`), in controller order
(u, w, q, theta, v, p, phi, r, psi, x, y, z) and units ft, ft/s, rad, rad/s:
``e_max`` = 5 ft/s for body velocities, 0.35 rad/s (20 deg/s) for rates, 0.17 rad
(10 deg) for roll/pitch and yaw, 4 ft for position; ``u_max`` = 0.087 rad (5 deg)
for every blade angle; ``R_sat = 100 R`` on the part of a command beyond its limit.
Costs are then in "squared tolerated errors per sample" and summed over the
flight; ``scale`` divides them all (SDRE design is invariant to it).

Controllers come from the generic factory (:func:`mpnc_jax.scenario.make_controller`);
this module adds the helicopter's network features and its measured MPNC rates.
"""
from __future__ import annotations

import math
import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax.compile import SETUP_COMPILER_OPTIONS, jit
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.mpnc.optim import Optimizer
from mpnc_jax.scenario import CONTROLLERS as GENERIC_CONTROLLERS
from mpnc_jax.scenario import Scenario, build_scenario, flight_spec, make_controller, mpnc_controller  # noqa: F401
from mpnc_jax.systems.helicopter.path import PathTask, n_samples, paper_path
from mpnc_jax.control.feedback import precompile_lq_gain
from mpnc_jax.systems.helicopter.plant import HelicopterCrashMonitor, HelicopterPlant, hover_plant, placeholder_plant

CONTROLLERS = GENERIC_CONTROLLERS

#: e_max per controller-state component (see module docstring).
E_MAX = np.array([5.0, 5.0, 0.35, 0.17, 5.0, 0.35, 0.17, 0.35, 0.17, 4.0, 4.0, 4.0])
U_MAX = np.full(4, 5.0 * math.pi / 180.0)


def default_weights(scale: float = 1.0) -> CostWeights:
    return CostWeights.bryson(E_MAX, U_MAX, sat_factor=100.0, scale=scale)


#: The helicopter scenario is a :class:`mpnc_jax.scenario.Scenario` (kept as a name).
HelicopterScenario = Scenario

_PLANT_CACHE: dict = {}


def check_speed(speed: float) -> float:
    """Validate a test-path target speed: finite, in ``(0, paper_max_speed()]`` ft/s
    (the helicopter system's :class:`~mpnc_jax.registry.SpeedRange`)."""
    from mpnc_jax.systems.helicopter.app import SYSTEM

    return SYSTEM.speed.check(speed)


@jit(compiler_options=SETUP_COMPILER_OPTIONS)
def _start_state(plant: HelicopterPlant, path):
    pos0, _, psi0 = path.target(0.0)
    return plant.initial_state(pos0, psi0)


def helicopter_scenario(speed: float = 20.0, *, altitude_ft: float = 100.0, plant: HelicopterPlant | None = None,
                        weights: CostWeights | None = None, status=None, cache_dir=None) -> Scenario:
    """The paper's test flight at target ``speed`` ft/s: plant trimmed in hover at the start.

    ``speed`` must lie in ``(0, paper_max_speed()]`` (52.6 ft/s; ``ValueError``
    otherwise). The hover plant (trim + quasi-steady control linearization) is
    cached per altitude within the process. ``status``: optional callable told one
    line per set-up phase (trimming, linearizing, designing). ``cache_dir``: where the
    trimmed hover plant (:func:`hover_plant`) and the hover LQ gain
    (:func:`~mpnc_jax.scenario.build_scenario`) are kept across processes.
    """
    check_speed(speed)
    weights = default_weights() if weights is None else weights
    if plant is None:
        if altitude_ft not in _PLANT_CACHE:
            # the hover LQ design compiles on the other core while the trim runs
            ahead = lambda: precompile_lq_gain(placeholder_plant(), weights.Q, weights.R)  # noqa: E731
            _PLANT_CACHE[altitude_ft] = hover_plant(altitude_ft=altitude_ft, status=status, cache_dir=cache_dir,
                                                    while_trimming=ahead)
        plant = _PLANT_CACHE[altitude_ft]
    return _on_plant(plant, speed, weights, status=status, cache_dir=cache_dir)


def placeholder_scenario(speed: float = 20.0) -> Scenario:
    """:func:`helicopter_scenario`'s structure, shapes and dtypes at ``speed`` with meaningless
    values: the zero-trim :func:`placeholder_plant` and a zero LQ gain, without the trim or
    the design (a first call compiles the start-state program, which the real build then
    reuses). For compiling flight programs while the real set-up runs
    (:attr:`mpnc_jax.registry.System.placeholder`); never fly it."""
    check_speed(speed)
    plant = placeholder_plant()
    return _on_plant(plant, speed, default_weights(), lq_gain=jnp.zeros((plant.n_u, plant.n_x)))


def _on_plant(plant: HelicopterPlant, speed: float, weights: CostWeights, *, status=None, cache_dir=None,
              lq_gain=None) -> Scenario:
    path = paper_path(speed)
    task = PathTask(path=path, trim_attitude=plant.trim_attitude, dt=plant.dt)
    s0 = _start_state(plant, path)
    return build_scenario("helicopter", plant, task, weights, n_steps=n_samples(path, plant.dt), s0=s0,
                          monitor=HelicopterCrashMonitor(), features=helicopter_features, z_scale=Z_SCALE,
                          optimizer=HELICOPTER_OPTIMIZER, status=status, cache_dir=cache_dir, lq_gain=lq_gain)


#: Controller-vector indices (ARCHITECTURE.md order u, w, q, theta, v, p, phi, r, psi, x, y, z).
HELI_BODY_RATES = (0, 4, 1, 5, 2, 7)   # u, v, w, p, q, r
HELI_ANGLES = (8, 3, 6)                # psi, theta, phi


def helicopter_features(x: jax.Array, e: jax.Array) -> jax.Array:
    """The paper's network inputs for the helicopter, shape ``(24,)``.

    ``x (12,)`` in the controller order (u, w, q, theta, v, p, phi, r, psi, x, y, z)
    (ft/s, rad/s, rad, ft) and ``e (12,)`` the tracking error in the same order.
    Returns ``(u, v, w, p, q, r, sin psi, sin theta, sin phi, cos psi, cos theta,
    cos phi, e)``; the inertial position (x, y, z) is excluded from x (it enters
    only through e).
    """
    if x.shape != (12,) or e.shape != (12,):
        raise ValueError(f"helicopter_features expects x, e of shape (12,), got {x.shape}, {e.shape}")
    vel = x[jnp.asarray(HELI_BODY_RATES)]
    ang = x[jnp.asarray(HELI_ANGLES)]
    return jnp.concatenate([vel, jnp.sin(ang), jnp.cos(ang), e])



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


#: Rate factor of the helicopter's MPNC optimizer over :data:`HELICOPTER_DBD` (initial rate
#: 6e-6): measured over whole flights (``benchmarks/RESULTS.md``, "MPNC search (issue 13,
#: item 4), session 6"): over 8 network seeds, level 3 at 25/5 and 10 epochs flies 535.2 +- 10.7
#: against 569.2 +- 10.3 at 2e-6 (paired -34.0 [-36.4, -31.7]) at the same compute, and 581
#: against 637 under light turbulence (16 flights); one seed of levels accurate / 1 / 4, of 10/2,
#: and of the 40 and 52.6 ft/s paths is as good or better. 2e-5 and above diverged: the
#: margin to divergence is ~3x (it was ~10x at 2e-6).
HELICOPTER_RATE_FACTOR = 3.0

#: The helicopter's MPNC optimizer (equal settings share compiled programs).
HELICOPTER_OPTIMIZER = Optimizer("delta_bar_delta", dict(HELICOPTER_DBD)).scaled(HELICOPTER_RATE_FACTOR)


def helicopter_mpnc(sc: Scenario, **options):
    """The paper's MPNC for the helicopter scenario (defaults: 200 neurons, 25/5, 10 epochs,
    level 3, alpha 0.7, cost-to-go, the measured delta-bar-delta rates): the generic
    :func:`mpnc_jax.scenario.mpnc_controller` on this scenario."""
    return mpnc_controller(sc, **options)
