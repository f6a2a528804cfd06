"""The quadrotor's registration with the CLI and the benchmarks (``--system quadrotor``).

The scenario at a target speed (the figure-eight's crossing-point speed, m/s) and its
range. No trim report (the hover trim is analytic: ``u_trim = (m g, 0, 0, 0)``) and no
Monte-Carlo perturbation yet (a parameter Monte Carlo would fly a
:class:`~mpnc_jax.systems.quadrotor.plant.QuadrotorTruth` with perturbed parameters).
"""
from __future__ import annotations

from mpnc_jax.registry import SpeedRange, System

#: Largest crossing-point speed offered, m/s: the target's peak speed (0.6 % above it)
#: then stays below the crash monitor's 4 m/s model envelope (Förster's rotor-drag fit
#: is a low-speed one) with room for tracking overshoot; peak acceleration 8.6 m/s^2.
MAX_SPEED = 3.5


def _scenario(speed: float | None = None, status=None):
    from mpnc_jax.systems.quadrotor.path import DEFAULT_SPEED
    from mpnc_jax.systems.quadrotor.scenario import quadrotor_scenario

    # the default speed builds the default path exactly (period 5 s, ramp 2 s)
    return quadrotor_scenario(None if speed is None or speed == DEFAULT_SPEED else speed, status=status)


def _default_speed() -> float:
    from mpnc_jax.systems.quadrotor.path import DEFAULT_SPEED

    return DEFAULT_SPEED


SYSTEM = System(
    name="quadrotor",
    description="Crazyflie 2.0 quadrotor (16-state truth with lagged rotors, 12-state SDC design model) "
                "on a climbing figure-eight",
    scenario=_scenario,
    speed=SpeedRange(default=_default_speed(), max=MAX_SPEED, units="m/s",
                     why="crossing-point speed of the figure-eight; above it the target's peak speed nears the "
                         "crash monitor's 4 m/s model envelope (low-speed rotor-drag fit)"),
)
