"""A scenario: everything a flight of any plant needs, and the controllers built for it.

This module names no plant. A plant package builds a :class:`Scenario` with
:func:`build_scenario` (model and truth plant, task, weights, monitor, initial
state, length, network features) and the same factory then makes every
controller for it:

* ``lq``: constant LQ gain designed on ``model.sdc`` at the initial controller state;
* ``lq-heading``: that gain applied in the current heading frame (tasks that declare
  ``heading_index`` and ``position_index``);
* ``sdre``: :class:`~mpnc_jax.control.feedback.SDREController` on the scenario's SDRE
  design object (weights ``Q``, ``R``; the LQ gain as fallback);
* ``mpnc``: :class:`~mpnc_jax.mpnc.controller.MPNCController` with the same SDRE design
  object, the plant package's features, and defaults scaled to the plant.

Defaults scaled to the plant (so that a new plant does not diverge on untuned
settings): the network's output scale is half the span of the control box; the
delta-bar-delta rates follow the cost's curvature in the controls,

    learning_rate = DBD_GAIN / (N * mean_i(R_ii * u_scale_i^2)),  kappa = learning_rate / 10,
    min_rate = learning_rate / 100,  max_rate = 50 * learning_rate,

with ``N`` the horizon and ``DBD_GAIN = 1.6125e-3`` chosen so that the helicopter's
measured rate (2e-6 at its default weights, horizon 25) is reproduced. A plant
package may pass its own tuned :class:`~mpnc_jax.mpnc.optim.Optimizer` instead.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax.compile import SETUP_COMPILER_OPTIONS, jit
from mpnc_jax.control.feedback import HeadingLQController, LQController, SDREController, design_lq_gain
from mpnc_jax.control.sdre import SDRE
from mpnc_jax.flight import FlightSpec
from mpnc_jax.linalg.options import DEFAULT_OPTIONS, RiccatiOptions
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.mpnc.optim import Optimizer
from mpnc_jax.mpnc.policy import concat_features
from mpnc_jax.systems.envelope import CrashMonitor

__all__ = ["CONTROLLERS", "DBD_GAIN", "Scenario", "build_scenario", "default_optimizer", "flight_spec",
           "make_controller", "mpnc_controller"]

#: Controller names every scenario offers (``lq-heading`` needs a task with a heading).
CONTROLLERS = ("lq", "lq-heading", "sdre", "mpnc")

#: Calibration of the default delta-bar-delta rate (module docstring).
DBD_GAIN = 1.6125e-3


class Scenario(NamedTuple):
    """A ready flight set-up (see the module docstring).

    name: the system's name. model: the controller's plant (design model, trim,
    limits; its ``n_state`` is what controllers integrate). truth: the plant flown
    (``model`` itself, or a truth plant that measures into it). task, weights,
    monitor: what is tracked, how it is scored, when a flight ends. s0: initial
    *truth* state. n_steps: flight length in samples. lq_gain: (n_u, n_x) LQ gain at
    the initial controller state (LQ controller; SDRE and MPNC fallback). features,
    z_scale: the MPNC network's input map and scale. optimizer: MPNC optimizer for
    this cost scale (None: :func:`default_optimizer`). mpnc_defaults: overrides of
    :func:`mpnc_controller`'s defaults for this plant (e.g. ``alpha``).
    """

    name: str
    model: Any
    truth: Any
    task: Any
    weights: CostWeights
    monitor: Any
    s0: jax.Array
    n_steps: int
    lq_gain: jax.Array
    features: Callable = concat_features
    z_scale: Any = 1.0
    optimizer: Any = None
    mpnc_defaults: dict = {}

    @property
    def plant(self):
        """The controller's model plant (alias of ``model``)."""
        return self.model

    @property
    def x0(self) -> jax.Array:
        """Initial controller-space state ``model.observe(truth.measure(s0))``."""
        return self.model.observe(self.truth.measure(self.s0))


def build_scenario(name: str, model, task, weights: CostWeights, *, n_steps: int, s0=None, truth=None,
                   monitor=None, features: Callable = concat_features, z_scale=1.0, optimizer=None,
                   mpnc_defaults: dict | None = None, status=None, cache_dir=None, lq_gain=None) -> Scenario:
    """A :class:`Scenario` with its LQ gain designed; checks shapes (``ValueError``).

    ``s0``: initial truth state (default: ``truth`` is ``model`` and ``s0`` its
    ``s_trim`` if it has one, else zeros). ``truth`` defaults to ``model``;
    ``monitor`` to a :class:`~mpnc_jax.systems.envelope.CrashMonitor` that ends a
    flight only on non-finite states. ``status``: optional callable told each phase.
    ``cache_dir``: optional directory where the LQ gain is kept across processes
    (``lq-<key>.npy``, keyed by the model's structure and values, the initial state, the
    weights and the source of mpnc_jax and of the model's and truth's modules); a later
    build with the same key loads the gain, bit for bit, instead of designing it again.
    Raises ``ValueError`` when the LQ design pair at the initial state is not
    stabilizable for the weights. ``lq_gain``: an ``(n_u, n_x)`` gain to use instead of
    designing one (e.g. zeros in a placeholder scenario, :attr:`mpnc_jax.registry.System.placeholder`).
    """
    truth = model if truth is None else truth
    monitor = CrashMonitor() if monitor is None else monitor
    if s0 is None:
        s0 = getattr(truth, "s_trim", None)
        s0 = jnp.zeros(truth.n_state) if s0 is None else s0
    s0 = jnp.asarray(s0)
    if s0.shape != (truth.n_state,):
        raise ValueError(f"build_scenario: s0 must have shape ({truth.n_state},), got {s0.shape}")
    if not bool(jnp.all(jnp.isfinite(s0))):
        raise ValueError("build_scenario: s0 has non-finite entries")
    # the shape contract of the pieces, checked once here (FlightSpec does it again per flight)
    FlightSpec(truth=truth, model=model, controller=LQController(K=jnp.zeros((model.n_u, model.n_x))),
               task=task, weights=weights, monitor=monitor, n_steps=int(n_steps))
    if lq_gain is None:
        K = _lq_gain_cached(model, truth, s0, weights, cache_dir, status)
    else:
        K = jnp.asarray(lq_gain)
        if K.shape != (model.n_u, model.n_x):
            raise ValueError(f"build_scenario: lq_gain must have shape ({model.n_u}, {model.n_x}), got {K.shape}")
    return Scenario(name, model, truth, task, weights, monitor, s0, int(n_steps), K, features,
                    jnp.asarray(z_scale), optimizer, dict(mpnc_defaults or {}))


@jit(compiler_options=SETUP_COMPILER_OPTIONS)
def _initial_x(model, truth, s0):
    return model.observe(truth.measure(s0))


def _lq_cache_path(model, truth, s0, weights: CostWeights, cache_dir) -> str | None:
    """Where the LQ gain of these inputs is kept, or None when they cannot be keyed (a model
    class without a source file, a leaf that is no array): then it is designed every time."""
    import hashlib
    import inspect
    import os

    from mpnc_jax.digest import source_digest, tree_digest

    try:
        mods = sorted({inspect.getsourcefile(type(m)) for m in (model, truth)})
        if None in mods or not all(os.path.exists(f) for f in mods):
            return None
        h = hashlib.sha256(f"{jax.__version__} {type(model).__qualname__} {type(truth).__qualname__}".encode())
        h.update(source_digest(tuple(mods)))
        h.update(tree_digest(model, truth, s0, weights.Q, weights.R))
    except (TypeError, OSError, ValueError):
        return None
    return os.path.join(cache_dir, f"lq-{h.hexdigest()[:32]}.npy")


def _lq_gain_cached(model, truth, s0, weights: CostWeights, cache_dir, status):
    """:func:`design_lq_gain` at the initial controller state, through ``cache_dir`` when given."""
    import os

    path = _lq_cache_path(model, truth, s0, weights, cache_dir) if cache_dir is not None else None
    if path is not None:
        try:
            K = np.load(path)
            if K.shape == (model.n_u, model.n_x) and np.all(np.isfinite(K)):
                if status is not None:
                    status(f"LQ gain at the initial state from the cache ({path})")
                return jnp.asarray(K)
        except (OSError, ValueError):
            pass   # absent or unreadable: design it again
    if status is not None:
        status("designing the LQ gain at the initial state")
    K = design_lq_gain(model, _initial_x(model, truth, s0), weights.Q, weights.R)
    if path is not None:
        try:
            os.makedirs(cache_dir, exist_ok=True)
            tmp = f"{path}.{os.getpid()}.tmp.npy"
            np.save(tmp, np.asarray(K))
            os.replace(tmp, path)
        except OSError:
            pass   # a read-only cache costs only the next design
    return K


def default_optimizer(model, weights: CostWeights, horizon: int, u_scale=None) -> Optimizer:
    """Delta-bar-delta with rates scaled to the cost (module docstring)."""
    if u_scale is None:
        u_scale = 0.5 * (np.asarray(model.u_max) - np.asarray(model.u_min))
    curv = float(np.mean(np.diag(np.asarray(weights.R)) * np.asarray(u_scale) ** 2))
    if not (np.isfinite(curv) and curv > 0):
        raise ValueError(f"default_optimizer: R and the control span give a non-positive curvature {curv}")
    lr = DBD_GAIN / (int(horizon) * curv)
    return Optimizer("delta_bar_delta", {"learning_rate": lr, "kappa": lr / 10.0, "phi": 0.2, "theta": 0.7,
                                         "min_rate": lr / 100.0, "max_rate": 50.0 * lr})


def mpnc_defaults() -> dict:
    """The MPNC defaults, read from their one source (:class:`~mpnc_jax.mpnc.train.MPNCConfig`'s
    field defaults; level 3): the paper's 200 neurons, horizon 25 / update 5, 10 epochs,
    alpha 0.7, cost-to-go on."""
    import dataclasses

    from mpnc_jax.mpnc.train import MPNCConfig

    f = {x.name: x.default for x in dataclasses.fields(MPNCConfig)}
    return dict(level="3", hidden=f["hidden"], horizon=f["horizon"], update=f["update"], epochs=f["epochs"],
                alpha=f["alpha"], cost_to_go=f["use_cost_to_go"])


def mpnc_controller(sc: Scenario, *, level=None, hidden: int | None = None, horizon: int | None = None,
                    update: int | None = None, epochs: int | None = None, alpha: float | None = None,
                    cost_to_go: bool | None = None, seed: int = 0, optimizer=None, lr: float | None = None):
    """MPNC for scenario ``sc``. Each option not given (None) comes from ``sc.mpnc_defaults``
    (the plant's), else from :func:`mpnc_defaults` (the paper's).

    ``optimizer``: an :class:`~mpnc_jax.mpnc.optim.Optimizer` (default: the scenario's, else
    :func:`default_optimizer`); ``lr``: that optimizer with its rates scaled so that its initial
    ``learning_rate`` is ``lr`` (:meth:`~mpnc_jax.mpnc.optim.Optimizer.scaled`; ``ValueError`` if
    ``lr`` is not a positive number or the optimizer has no ``learning_rate``).

    The network's initialization seed is the flight's PRNG key (``mpnc fly --seed``);
    ``seed`` is accepted for the CLI's option set and not used otherwise.
    """
    from mpnc_jax.mpnc.controller import MPNCController
    from mpnc_jax.mpnc.jacobians import strategy_for_level
    from mpnc_jax.mpnc.train import MPNCConfig

    del seed
    given = dict(level=level, hidden=hidden, horizon=horizon, update=update, epochs=epochs, alpha=alpha,
                 cost_to_go=cost_to_go)
    unknown = set(sc.mpnc_defaults) - set(given)
    if unknown:
        raise ValueError(f"mpnc_controller: scenario {sc.name!r} has unknown MPNC default(s) {sorted(unknown)}")
    opts = {**mpnc_defaults(), **sc.mpnc_defaults, **{k: v for k, v in given.items() if v is not None}}
    cfg = MPNCConfig(hidden=int(opts["hidden"]), horizon=int(opts["horizon"]), update=int(opts["update"]),
                     epochs=int(opts["epochs"]), alpha=float(opts["alpha"]), use_cost_to_go=bool(opts["cost_to_go"]))
    if optimizer is None:
        optimizer = sc.optimizer if sc.optimizer is not None else default_optimizer(sc.model, sc.weights, cfg.horizon)
    if lr is not None:
        if not isinstance(optimizer, Optimizer):
            raise ValueError("mpnc_controller: lr needs an Optimizer with a positive learning_rate, "
                             f"got {type(optimizer).__name__}")
        try:
            optimizer = optimizer.starting_at(lr)
        except ValueError as err:
            raise ValueError(f"mpnc_controller: {err}") from None
    return MPNCController.create(sc.model, sc.weights, cfg, strategy=strategy_for_level(opts["level"]),
                                 optimizer=optimizer, features=sc.features, z_scale=sc.z_scale,
                                 sdre=sdre_design(sc))


#: Riccati settings of the SDRE controller flown on its own (``make_controller("sdre")``):
#: the doubling's per-iteration solve as an unrolled elimination
#: (:class:`~mpnc_jax.linalg.RiccatiOptions` ``unbatched="unrolled"``), so that its loop holds
#: no library call and XLA:CPU compiles the whole doubling iteration into one function
#: (jaxlib 0.12 with its defaults, jaxlib 0.10 with :func:`mpnc_jax.xla_cpu.hoist_small_loops`).
#: It costs compile time and pays in programs that solve hundreds of DAREs (a flight: one per
#: sample). Batched (vmapped) solves ignore it. MPNC's inner SDRE keeps the default settings:
#: its programs are dominated by the training's compile, not by these solves.
SDRE_FLIGHT_OPTIONS = RiccatiOptions(unbatched="unrolled")


def sdre_design(sc: Scenario, options: RiccatiOptions = DEFAULT_OPTIONS) -> SDRE:
    """The scenario's one SDRE design object: its weights, the LQ gain as fallback, and the
    Riccati settings ``options`` (static)."""
    return SDRE(sc.weights.Q, sc.weights.R, sc.lq_gain, options=options)


def make_controller(name: str, sc: Scenario, **mpnc_options):
    """Controller object for a name in :data:`CONTROLLERS`; ``mpnc_options`` go to
    :func:`mpnc_controller` (ignored by the feedback laws). ``ValueError`` if unknown."""
    if name == "lq":
        return LQController(K=sc.lq_gain)
    if name == "lq-heading":
        if sc.task.heading_index is None or sc.task.position_index is None:
            raise ValueError(f"lq-heading needs a task with a heading and a position; {sc.name}'s "
                             f"{type(sc.task).__name__} declares none")
        return HeadingLQController(K=sc.lq_gain, psi_design=sc.x0[sc.task.heading_index])
    if name == "sdre":
        return SDREController(sdre=sdre_design(sc, SDRE_FLIGHT_OPTIONS))
    if name == "mpnc":
        return mpnc_controller(sc, **mpnc_options)
    raise ValueError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")


def flight_spec(sc: Scenario, controller, n_steps: int | None = None, *, truth=None) -> FlightSpec:
    """FlightSpec of the scenario for ``controller``; ``n_steps`` (default: the whole
    task) shortens it; ``truth`` replaces the plant flown (e.g. a disturbed one)."""
    n = sc.n_steps if n_steps is None else int(n_steps)
    if n < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    return FlightSpec(truth=sc.truth if truth is None else truth, model=sc.model, controller=controller,
                      task=sc.task, weights=sc.weights, monitor=sc.monitor, n_steps=n)
