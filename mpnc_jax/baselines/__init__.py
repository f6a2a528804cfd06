"""Baselines and peers the benchmarks compare MPNC against.

* :mod:`mpnc_jax.baselines.shooting`: open-loop shooting MPC on the control
  sequence (a :class:`mpnc_jax.control.controller.Controller`, flies through
  :func:`mpnc_jax.flight.fly`; its gradient is one of MPNC's Jacobian strategies).
* :mod:`mpnc_jax.baselines.nmpc_casadi`: CasADi + IPOPT multiple-shooting NMPC on
  the 6DOF design model (optional dependency ``casadi``, imported lazily; a Python
  object driven from a Python loop, not a jittable controller).
"""
from mpnc_jax.baselines.shooting import ShootingMPC, ShootingState

__all__ = ["ShootingMPC", "ShootingState"]
