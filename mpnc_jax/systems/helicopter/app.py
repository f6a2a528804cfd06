"""The helicopter's registration with the CLI and the benchmarks (``--system helicopter``).

Everything the edge needs, in one object (:class:`mpnc_jax.registry.System`): the
scenario at a target speed, the speed range of the test path, the trim report of
``mpnc trim`` and the Monte-Carlo perturbation (Dryden turbulence and parameter
uncertainty in the truth plant only).
"""
from __future__ import annotations

from mpnc_jax.registry import SpeedRange, System
from mpnc_jax.systems.helicopter.path import paper_max_speed, paper_path_length
from mpnc_jax.systems.helicopter.trim import check_trim_point
from mpnc_jax.systems.helicopter.wind import WIND_LEVELS


def _scenario(speed: float = 20.0, status=None, cache_dir=None):
    from mpnc_jax.systems.helicopter.scenario import helicopter_scenario

    return helicopter_scenario(speed, status=status, cache_dir=cache_dir)


def _placeholder(speed: float = 20.0):
    from mpnc_jax.systems.helicopter.scenario import placeholder_scenario

    return placeholder_scenario(speed)


def _trim_report(speed: float, altitude: float, status=None) -> dict:
    from mpnc_jax.systems.helicopter.params import HelicopterParams
    from mpnc_jax.systems.helicopter.trim import trim_report

    return trim_report(HelicopterParams(), speed, altitude, status=status)


def _trim_format(rep: dict) -> str:
    c, f = rep["controls_deg"], rep["flapping_deg"]
    return "\n".join([
        f"Trim at {rep['speed_ftps']:.1f} ft/s, {rep['altitude_ft']:.0f} ft  "
        f"(converged: {rep['converged']}, residual {rep['residual_norm']:.1e})",
        f"  controls [deg]  theta0(0.75R) {c['theta0']:7.3f}  theta1c {c['theta1c']:7.3f}  "
        f"theta1s {c['theta1s']:7.3f}  thetaT {c['thetaT']:7.3f}",
        f"  attitude [deg]  theta {rep['theta_deg']:7.3f} (nose up +)  phi {rep['phi_deg']:7.3f} (right wing down +)",
        f"  flapping [deg]  beta0 {f['beta0']:7.3f}  beta1c {f['beta1c']:7.3f}  beta1s {f['beta1s']:7.3f}",
        f"  inflow          lambda0 {rep['lambda0']:.5f}  (momentum sqrt(CT/2) {rep['lambda0_momentum']:.5f})  "
        f"lambda1c {rep['lambda1c']:.5f}  lambda1s {rep['lambda1s']:.5f}",
        f"  power           {rep['power_hp']:.0f} hp (main {rep['power_main_hp']:.0f}, tail {rep['power_tail_hp']:.0f})  "
        f"thrust main {rep['thrust_main_lb']:.0f} lb, tail {rep['thrust_tail_lb']:.0f} lb"])


def _perturbation(scenario, wind, uncertainty: float):
    from mpnc_jax.systems.helicopter.disturbed import helicopter_perturbation

    return helicopter_perturbation(scenario, wind, uncertainty)


SYSTEM = System(
    name="helicopter",
    description="UH-60-class helicopter (26-state truth, 12-state SDC design model) on the paper's 3-D test path",
    scenario=_scenario,
    placeholder=_placeholder,
    speed=SpeedRange(default=20.0, max=paper_max_speed(), units="ft/s",
                     why=f"the test path's speed profile (4 ft/s^2 ramps over {paper_path_length():.0f} ft) "
                         f"peaks at {paper_max_speed():.1f} ft/s"),
    trim_report=_trim_report,
    trim_check=check_trim_point,
    trim_format=_trim_format,
    perturbation=_perturbation,
    wind_levels=tuple(WIND_LEVELS),
)
