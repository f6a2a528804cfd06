"""Cart-pole: a pole balanced upright on a cart that tracks a moving position (``--system cartpole``).

The third registered system and the worked answer to "what does a plant package
provide?". A plant package is a Python package (in this repository or the user's
own) with:

1. **A model plant**: a :class:`mpnc_jax.systems.base.Plant` with sizes, ``dt``, trim,
   the command box (``u_min``/``u_max`` or ``u_limits``), ``step``, ``observe`` and the SDC
   design model ``sdc``. From a vector field this is one call,
   :func:`mpnc_jax.systems.vector_field.make_plant` (here :func:`cartpole_plant`).
2. **Optionally a truth plant** (a :class:`~mpnc_jax.systems.base.TruthOf` the model, with
   its own state and ``measure(s)`` into the model state); none here: the truth is the model.
3. **A task**: :class:`~mpnc_jax.systems.base.Task` (``desired``, ``error``, and the
   ``position_index`` / ``heading_index`` / ``position_units`` that metrics read), often a
   :meth:`~mpnc_jax.systems.base.TrajectoryTask.from_function` of time.
4. **Cost weights**: :class:`~mpnc_jax.mpnc.cost.CostWeights`, e.g. Bryson's rule.
5. **A crash monitor** (a :class:`~mpnc_jax.systems.envelope.CrashMonitor`, default: only
   non-finite states end a flight).
6. **A scenario builder** returning :func:`mpnc_jax.scenario.build_scenario` (plus, if wanted,
   network features and their scales and MPNC defaults such as ``alpha``).
7. **Its registration**: ``SYSTEM = mpnc_jax.registry.System(...)`` in an ``app`` module, and an
   entry point in group ``mpnc_jax.systems`` (or ``--system module:SYSTEM``).

Controllers (LQ, SDRE, MPNC), flights, metrics, Monte Carlo, the CLI and the benchmarks
then come from the generic core. Modules: :mod:`.plant` (dynamics), :mod:`.scenario`
(task, weights, monitor, scenario), :mod:`.app` (registration).
"""
from mpnc_jax.systems.cartpole.plant import CartPoleParams, cartpole_field, cartpole_plant
from mpnc_jax.systems.cartpole.scenario import (CartPoleMonitor, cartpole_scenario, cartpole_task,
                                                default_weights)

__all__ = ["CartPoleParams", "CartPoleMonitor", "cartpole_field", "cartpole_plant", "cartpole_scenario",
           "cartpole_task", "default_weights"]
