"""Bring your own plant, written as a user would: a planar VTOL aircraft in about 30 lines.

The planar vertical take-off and landing aircraft (PVTOL) of Hauser, Sastry and Meyer,
"Nonlinear control design for slightly non-minimum phase systems", Automatica 28(4),
1992: model state ``x = (p_x, p_z, theta, v_x, v_z, q)`` (m, m, rad, m/s, m/s, rad/s; z
up), inputs ``c = (T, M)``: thrust per unit mass (m/s^2, box ``[0, 3 g]``: a rotor
cannot pull) and pitch acceleration (rad/s^2, ``[-10, 10]``); ``EPS`` couples the pitch
moment into the translation (slightly non-minimum phase). The truth adds first-order
actuator lag (0.1 s thrust, 0.05 s moment): 8 truth states, 6 in the design model. The
task: fly a 2 m circle in 8 s from hover.

User code: 29 lines (below, without docstrings, comments and blank lines; the count is
checked by ``tests/test_notebooks.py``). Everything else (RK4, trim, the SDC design
model, LQ / SDRE / MPNC, flights, metrics, Monte Carlo, the CLI) comes from mpnc_jax:

    PYTHONPATH=notebooks mpnc compare --system my_aircraft:SYSTEM
    PYTHONPATH=notebooks mpnc montecarlo --system my_aircraft:SYSTEM --controller sdre -n 16
"""
import jax
import jax.numpy as jnp

from mpnc_jax import registry
from mpnc_jax.montecarlo import Perturbation
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.scenario import build_scenario
from mpnc_jax.systems.base import TrajectoryTask
from mpnc_jax.systems.vector_field import LaggedTruth, actuator_lag, make_plant

G, EPS, TAU = 9.81, 0.1, jnp.array([0.1, 0.05])


def pvtol(x, c):
    th, vx, vz, q = x[2:]
    T, M = c
    return jnp.stack([vx, vz, q, -T * jnp.sin(th) + EPS * M * jnp.cos(th), T * jnp.cos(th) - G + EPS * M * jnp.sin(th), M])


def circle(t, r=2.0, w=2 * jnp.pi / 8.0):
    s, c = jnp.sin(w * t), jnp.cos(w * t)
    return jnp.stack([r * s, r * (1 - c), 0 * t, r * w * c, r * w * s, 0 * t])


def scenario(n_steps=160, status=None):
    model, truth = make_plant(pvtol, dt=0.05, substeps=2, n_x=6, u_min=[0.0, -10.0], u_max=[3 * G, 10.0],
                              truth=actuator_lag(TAU))
    task = TrajectoryTask.from_function(circle, n_steps, model.dt, position_index=(0, 1), position_units="m")
    weights = CostWeights.bryson(e_max=[0.3, 0.3, 0.5, 1.0, 1.0, 2.0], u_max=[G, 5.0])
    return build_scenario("pvtol", model, task, weights, n_steps=n_steps, truth=truth, status=status)


class LagAndStart(Perturbation):
    """Monte Carlo: lag time constants x exp(0.3 N(0, 1)), start position and attitude + 0.1 N(0, 1)."""

    def sample(self, model, s0, key):
        k1, k2 = jax.random.split(key)
        tau = TAU * jnp.exp(0.3 * jax.random.normal(k1, (2,)))
        return LaggedTruth(model=model, tau=tau), s0.at[:3].add(0.1 * jax.random.normal(k2, (3,))), {"tau_T": tau[0], "tau_M": tau[1]}


SYSTEM = registry.System("pvtol", "planar VTOL aircraft, actuator lag in the truth (8 / 6 states)", scenario,
                         controllers=("lq", "sdre", "mpnc"), perturbation=lambda sc, wind, unc: LagAndStart())
