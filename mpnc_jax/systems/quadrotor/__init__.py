"""Quadrotor application package: the Bitcraze Crazyflie 2.0 (parameters attributed to Förster 2015;
C_T and C_D unverified, see :mod:`.params`).

Modules: ``params`` (parameters and their status), ``truth`` (16-state nonlinear truth
model with lagged rotors), ``design`` (12-state SDC design model), ``plant``
(:class:`QuadrotorPlant`, :class:`QuadrotorTruth`, :func:`hover_plant`,
:class:`QuadrotorCrashMonitor`), ``path`` (climbing figure-eight task), ``scenario``
(weights, features, MPNC rates, :func:`quadrotor_scenario`), ``app`` (the registry's
``SYSTEM``).
"""
from mpnc_jax.systems.quadrotor.params import QuadrotorParams, crazyflie2
from mpnc_jax.systems.quadrotor.plant import QuadrotorCrashMonitor, QuadrotorPlant, QuadrotorTruth, hover_plant

__all__ = ["QuadrotorParams", "crazyflie2", "QuadrotorPlant", "QuadrotorTruth", "hover_plant",
           "QuadrotorCrashMonitor"]
