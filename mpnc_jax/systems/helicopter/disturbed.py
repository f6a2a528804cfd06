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

``observe`` reads the 12 controller states from the first 26. ``sdc``,
``u_trim``, ``u_limits`` come from the nominal plant: a controller's design
model (FlightSpec.model) knows neither the wind nor the perturbations.
Controllers that integrate the model from the truth state (MPNC) must see only
the first 26 states: wrap them in :class:`TruthSliceController`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from mpnc_jax import pytree
from mpnc_jax.control.controller import Controller
from mpnc_jax.systems.base import Plant
from mpnc_jax.systems.helicopter import design, truth
from mpnc_jax.systems.helicopter.params import HelicopterParams
from mpnc_jax.systems.helicopter.plant import HelicopterPlant
from mpnc_jax.systems.helicopter.wind import N_FILTER, WindModel

N_TRUTH = truth.N_STATE
IDX_FILTER = slice(N_TRUTH, N_TRUTH + N_FILTER)
IDX_COUNTER = N_TRUTH + N_FILTER


class DisturbedHelicopter(Plant):
    """Truth plant in wind with perturbed parameters (fields: see module docstring).

    ``nominal``: the design :class:`HelicopterPlant` (trim, limits, SDC);
    ``params``: the truth parameters (e.g. ``uncertainty.apply(nominal.params, pert)``);
    ``wind``: :class:`WindModel`; ``key``: PRNG key (raw uint32 (2,)) of the turbulence.
    """

    nominal: HelicopterPlant
    params: HelicopterParams
    wind: WindModel
    key: jax.Array

    n_state: int = pytree.field(pytree_node=False, default=N_TRUTH + N_FILTER + 1)
    n_x: int = pytree.field(pytree_node=False, default=12)
    n_u: int = pytree.field(pytree_node=False, default=truth.N_U)

    @property
    def dt(self) -> float:
        return self.nominal.dt

    @property
    def u_trim(self) -> jax.Array:
        return self.nominal.u_trim

    @property
    def u_limits(self) -> jax.Array:
        return self.nominal.u_limits

    def wind_ned(self, s: jax.Array) -> jax.Array:
        """Wind (3,) ft/s NED at disturbed state ``s`` (n_state,)."""
        t = s[IDX_COUNTER] * self.dt
        turb = self.wind.turbulence_body(s[IDX_FILTER])
        R = design.rotation_body_to_ned(s[8], s[7], s[6])
        return self.wind.steady_ned + self.wind.gust_ned(t) + R @ turb

    def step(self, s, u):
        k = s[IDX_COUNTER]
        noise = jax.random.normal(jax.random.fold_in(self.key, k.astype(jnp.uint32)), (N_FILTER,), dtype=s.dtype)
        s26 = truth.step(self.params, s[:N_TRUTH], self.nominal.c_trim + u, self.wind_ned(s))
        xf = self.wind.filter_step(s[IDX_FILTER], noise)
        return jnp.concatenate([s26, xf, (k + 1.0)[None]])

    def observe(self, s):
        return design.controller_state(s[:N_TRUTH])

    def sdc(self, x):
        return self.nominal.sdc(x)

    def initial_state(self, s_truth: jax.Array, key: jax.Array | None = None) -> jax.Array:
        """Disturbed state from a 26-state ``s_truth``: filter in its stationary distribution
        (drawn with ``key``; zero if None), counter 0."""
        if key is None:
            xf = jnp.zeros(N_FILTER, s_truth.dtype)
        else:
            xf = self.wind.P0_chol @ jax.random.normal(key, (N_FILTER,), dtype=s_truth.dtype)
        return jnp.concatenate([s_truth, xf, jnp.zeros(1, s_truth.dtype)])


class TruthSliceController(Controller):
    """Pass only the first ``n`` truth states to ``inner`` (so its model plant can integrate them)."""

    inner: Controller
    n: int = pytree.field(pytree_node=False, default=N_TRUTH)

    @classmethod
    def wrap(cls, inner: Controller, n: int = N_TRUTH) -> "TruthSliceController":
        return cls(inner=inner, n=n, update_every=inner.update_every)

    def init(self, plant, task, s0, key):
        return self.inner.init(plant, task, s0[: self.n], key)

    def plan(self, plant, task, state, s, k):
        return self.inner.plan(plant, task, state, s[: self.n], k)

    def act(self, plant, task, state, s, k):
        return self.inner.act(plant, task, state, s[: self.n], k)
