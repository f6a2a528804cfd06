"""A disturbed truth plant: the helicopter in wind, with perturbed parameters.

:class:`DisturbedHelicopter` is a :class:`mpnc_jax.systems.base.Plant` whose
truth state (``n_state = 32``) is

    0-25   the 26 helicopter truth states (truth.py order)
    26-30  Dryden shaping-filter states (wind.py)
    31     sample counter k (float; exact for k < 2^53)

``step(s, u)`` draws the sample's white noise from
``jax.random.fold_in(self.key, k)`` (standard normal, 5), so a flight is a pure
function of the plant's key: reproducible from its seed, vmappable over keys.
The wind ``steady + gust(k dt) + R_nb turbulence_body`` (ft/s NED) is held over
the sample and the 26 states advance with ``truth.step(params, s, c, wind_ned)``
under the *perturbed* ``params``; the command is ``nominal.u_trim + u`` (the
controller's trim).

``measure`` returns the first 26 states: the model state a controller may know
(the helicopter's own state; MPNC integrates its nominal model from it). ``sdc``,
the trim and the control limits are inherited from the nominal plant
(:class:`mpnc_jax.systems.base.TruthOf`): a controller's design model
(FlightSpec.model) knows neither the wind nor the perturbations, and no
controller ever sees the filter states or the counter.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from mpnc_jax import pytree
from mpnc_jax.montecarlo import Perturbation
from mpnc_jax.systems.base import TruthOf
from mpnc_jax.systems.helicopter import uncertainty as unc
from mpnc_jax.systems.helicopter import design, truth
from mpnc_jax.systems.helicopter.params import HelicopterParams
from mpnc_jax.systems.helicopter.plant import HelicopterPlant
from mpnc_jax.systems.helicopter.wind import N_FILTER, WIND_LEVELS, WindModel, wind_model

N_TRUTH = truth.N_STATE
IDX_FILTER = slice(N_TRUTH, N_TRUTH + N_FILTER)
IDX_COUNTER = N_TRUTH + N_FILTER


class DisturbedHelicopter(TruthOf):
    """Truth plant in wind with perturbed parameters (fields: see module docstring).

    ``model``: the design :class:`HelicopterPlant` (trim, limits, SDC; inherited);
    ``params``: the truth parameters (e.g. ``uncertainty.apply(model.params, pert)``);
    ``wind``: :class:`WindModel`; ``key``: PRNG key (raw uint32 (2,)) of the turbulence.
    """

    model: HelicopterPlant
    params: HelicopterParams
    wind: WindModel
    key: jax.Array

    n_state: int = pytree.field(pytree_node=False, default=N_TRUTH + N_FILTER + 1)

    @property
    def nominal(self) -> HelicopterPlant:
        """The design plant (alias of ``model``)."""
        return self.model

    def wind_ned(self, s: jax.Array) -> jax.Array:
        """Wind (3,) ft/s NED at disturbed state ``s`` (n_state,)."""
        t = s[IDX_COUNTER] * self.dt
        turb = self.wind.turbulence_body(s[IDX_FILTER])
        R = design.rotation_body_to_ned(s[8], s[7], s[6])
        return self.wind.steady_ned + self.wind.gust_ned(t) + R @ turb

    def step(self, s, u):
        k = s[IDX_COUNTER]
        noise = jax.random.normal(jax.random.fold_in(self.key, k.astype(jnp.uint32)), (N_FILTER,), dtype=s.dtype)
        s26 = truth.step(self.params, s[:N_TRUTH], self.model.c_trim + u, self.wind_ned(s))
        xf = self.wind.filter_step(s[IDX_FILTER], noise)
        return jnp.concatenate([s26, xf, (k + 1.0)[None]])

    def measure(self, s):
        return s[:N_TRUTH]

    def initial_state(self, s_truth: jax.Array, key: jax.Array | None = None) -> jax.Array:
        """Disturbed state from a 26-state ``s_truth``: filter in its stationary distribution
        (drawn with ``key``; zero if None), counter 0."""
        if key is None:
            xf = jnp.zeros(N_FILTER, s_truth.dtype)
        else:
            xf = self.wind.P0_chol @ jax.random.normal(key, (N_FILTER,), dtype=s_truth.dtype)
        return jnp.concatenate([s_truth, xf, jnp.zeros(1, s_truth.dtype)])


class HelicopterPerturbation(Perturbation):
    """Monte-Carlo draw for the helicopter: parameter perturbation at ``scale`` (truncated
    normal, :mod:`uncertainty`), Dryden turbulence key and the stationary initial filter
    state, all from one flight key; the truth plant is a :class:`DisturbedHelicopter`.
    """

    wind: WindModel
    scale: jax.Array
    sigma: unc.Perturbation
    truncate: float = pytree.field(pytree_node=False, default=2.0)
    level: str = pytree.field(pytree_node=False, default="custom")

    def sample(self, model, s0, key):
        k_pert, k_turb, k_init = jax.random.split(key, 3)
        pert = unc.sample(k_pert, self.scale, self.sigma, self.truncate)
        truth_plant = DisturbedHelicopter(model=model, params=unc.apply(model.params, pert), wind=self.wind,
                                          key=k_turb)
        info = {f"pert_{f}": getattr(pert, f) for f in unc.MULTIPLIERS + unc.OFFSETS}
        return truth_plant, truth_plant.initial_state(s0, k_init), info

    @property
    def identical(self) -> bool:
        return self.level == "none" and float(self.scale) == 0.0

    def describe(self) -> dict:
        return {"wind": self.level, "uncertainty": float(self.scale)}


def helicopter_perturbation(scenario, wind="none", uncertainty: float = 0.0) -> HelicopterPerturbation:
    """The perturbation of a Monte-Carlo run on the helicopter ``scenario`` (eager, validated).

    ``wind``: a level in :data:`~mpnc_jax.systems.helicopter.wind.WIND_LEVELS` or a
    :class:`WindModel`; ``uncertainty``: the parameter-uncertainty scale (0: nominal).
    """
    if not isinstance(wind, WindModel) and wind not in WIND_LEVELS:
        raise ValueError(f"unknown wind level {wind!r}; choose from {', '.join(WIND_LEVELS)}")
    try:
        u = float(uncertainty)
    except (TypeError, ValueError):
        raise ValueError(f"uncertainty scale must be a finite number, got {uncertainty!r}") from None
    if not math.isfinite(u):
        raise ValueError(f"uncertainty scale must be a finite number, got {uncertainty!r}")
    unc.check_scale(u)
    unc.check_servo_integrable(scenario.model.params, u)
    wm = wind if isinstance(wind, WindModel) else wind_model(
        wind, altitude_ft=-float(scenario.s0[11]), airspeed_ftps=float(scenario.task.path.speed),
        dt=scenario.model.dt)
    return HelicopterPerturbation(wind=wm, scale=jnp.asarray(u), sigma=unc.SIGMA,
                                  level=wind if isinstance(wind, str) else "custom")
