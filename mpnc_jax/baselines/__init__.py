"""Baselines and peers the benchmarks compare MPNC against.

* :mod:`mpnc_jax.baselines.shooting`: open-loop shooting MPC on the control
  sequence (a :class:`mpnc_jax.control.controller.Controller`, flies through
  :func:`mpnc_jax.flight.fly`; its gradient is one of MPNC's Jacobian strategies).
The CasADi + IPOPT NMPC peer models the helicopter's 6DOF design model and lives with
it: :mod:`mpnc_jax.systems.helicopter.nmpc_casadi`.
"""
from mpnc_jax.baselines.shooting import ShootingMPC, ShootingState

__all__ = ["ShootingMPC", "ShootingState"]
