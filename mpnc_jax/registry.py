"""Systems the CLI and the benchmarks offer: built-in plant packages and users' plugins.

A :class:`System` is what a plant package registers: a name, a one-line
description, a scenario builder and what the edge needs to know about it (the
target-speed parameter of its task, if any; its trim report; its Monte-Carlo
perturbation). Strings become systems here and only here (the CLI's
``--system NAME``, the benchmarks' ``--system NAME``).

Where systems come from, in order:

1. systems registered in this process with :func:`register`;
2. the Python entry points of group ``mpnc_jax.systems`` (this package declares its
   built-ins, helicopter, quadrotor and cartpole, there; a user's package adds its
   own the same way in its ``pyproject.toml``)::

       [project.entry-points."mpnc_jax.systems"]
       myplane = "myplane.mpnc:SYSTEM"

3. ``module:attribute`` spelled out, e.g. ``--system myplane.mpnc:SYSTEM`` (no
   installation needed, only importability).
"""
from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
from typing import Any, Callable

__all__ = ["ENTRY_POINT_GROUP", "SpeedRange", "System", "get", "names", "register"]

ENTRY_POINT_GROUP = "mpnc_jax.systems"

#: The package's own systems (also declared as entry points in pyproject.toml; listed here
#: so that they are found from a source checkout that was never installed).
BUILTIN = {
    "helicopter": "mpnc_jax.systems.helicopter.app:SYSTEM",
    "quadrotor": "mpnc_jax.systems.quadrotor.app:SYSTEM",
    "cartpole": "mpnc_jax.systems.cartpole.app:SYSTEM",
}


@dataclasses.dataclass(frozen=True)
class SpeedRange:
    """The task's target-speed parameter: default, open lower bound 0, upper bound, units."""

    default: float
    max: float
    units: str
    why: str = ""

    def check(self, speed) -> float:
        """``speed`` as a float in ``(0, max]``; ``ValueError`` naming the valid range otherwise."""
        try:
            v = float(speed)
        except (TypeError, ValueError):
            raise ValueError(f"speed must be a number, got {speed!r}") from None
        if not (v == v and 0.0 < v <= self.max):
            raise ValueError(f"speed must lie in (0, {self.max:.1f}] {self.units}"
                             f"{': ' + self.why if self.why else ''}; got {speed}")
        return v


@dataclasses.dataclass(frozen=True)
class System:
    """A plant package's registration (see the module docstring).

    name: the ``--system`` name. description: one line. scenario: ``scenario(speed=...,
    status=...) -> mpnc_jax.scenario.Scenario`` (``speed`` only when ``speed`` is set;
    ``status`` an optional callable told each set-up phase). speed: the task's target
    speed parameter (:class:`SpeedRange`) or None. controllers: names the factory offers
    (default: all of ``mpnc_jax.scenario.CONTROLLERS`` that the task supports).
    trim_report: optional ``trim_report(speed, altitude, status) -> dict`` for ``mpnc trim``;
    trim_check: optional ``trim_check(speed, altitude)`` raising ``ValueError`` on a point
    outside the model's envelope (run before any work); trim_format: optional
    ``trim_format(report) -> str`` (the human-readable report; JSON otherwise).
    perturbation: optional ``perturbation(scenario, wind, uncertainty) -> Perturbation``
    for Monte Carlo (``mpnc_jax.montecarlo``); wind_levels: the names ``wind`` accepts.
    placeholder: optional ``placeholder(speed=...) -> Scenario`` (``speed`` as for
    ``scenario``): the scenario's structure, static fields, shapes and dtypes with
    meaningless values, built without the expensive set-up (the helicopter's: its trim).
    The CLI compiles the flight programs on it while the real set-up runs
    (:func:`mpnc_jax.compile.aot` keys executables on structure and shapes, not values);
    a placeholder whose structure differs costs that work twice (the helicopter's is checked
    in ``tests/test_helicopter_flight.py``: the same program keys for every controller).
    """

    name: str
    description: str
    scenario: Callable[..., Any]
    speed: SpeedRange | None = None
    controllers: tuple = ("lq", "lq-heading", "sdre", "mpnc")
    trim_report: Callable | None = None
    trim_check: Callable | None = None
    trim_format: Callable | None = None
    perturbation: Callable | None = None
    wind_levels: tuple = ("none",)
    placeholder: Callable | None = None

    def build(self, speed=None, status=None, cache_dir=None):
        """The system's scenario (at ``speed`` when it has one; its default when None).

        ``cache_dir``: a directory the scenario may keep expensive set-up in across
        processes (the helicopter keeps its trimmed hover plant there); passed only to
        scenario builders that take a ``cache_dir`` keyword.
        """
        import inspect

        kw = {"status": status}
        if cache_dir is not None and "cache_dir" in inspect.signature(self.scenario).parameters:
            kw["cache_dir"] = cache_dir
        speed = self._speed(speed)
        return self.scenario(**kw) if speed is None else self.scenario(speed=speed, **kw)

    def build_placeholder(self, speed=None):
        """The :attr:`placeholder` scenario at ``speed`` (as :meth:`build`), or None without one."""
        if self.placeholder is None:
            return None
        speed = self._speed(speed)
        return self.placeholder() if speed is None else self.placeholder(speed=speed)

    def _speed(self, speed) -> float | None:
        """``speed`` checked against :attr:`speed` (its default when None); None without one."""
        if self.speed is None:
            if speed is not None:
                raise ValueError(f"system {self.name!r} has no speed parameter")
            return None
        return self.speed.check(self.speed.default if speed is None else speed)


_REGISTERED: dict[str, System] = {}


def register(system: System) -> System:
    """Offer ``system`` in this process (replaces one of the same name)."""
    if not isinstance(system, System):
        raise TypeError(f"register: expected an mpnc_jax.registry.System, got {type(system).__name__}")
    _REGISTERED[system.name] = system
    return system


def _entry_points() -> dict[str, str]:
    try:
        eps = importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)
    except Exception:  # noqa: BLE001 - broken metadata must not break the built-ins
        return {}
    return {ep.name: ep.value for ep in eps}


def names() -> list[str]:
    """Every system name on offer (registered, entry points, built-ins), helicopter first."""
    found = list(dict.fromkeys([*BUILTIN, *_entry_points(), *_REGISTERED]))
    return sorted(found, key=lambda n: (n != "helicopter", n))


def _load(target: str, what: str) -> System:
    module, _, attr = target.partition(":")
    if not module or not attr:
        raise ValueError(f"{what}: {target!r} is not of the form module:attribute")
    try:
        obj = importlib.import_module(module)
    except ImportError as err:
        raise ValueError(f"{what}: cannot import {module!r} ({err})") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"{what}: {module!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if callable(obj) and not isinstance(obj, System):
        obj = obj()
    if not isinstance(obj, System):
        raise ValueError(f"{what}: {target!r} is a {type(obj).__name__}, not an mpnc_jax.registry.System")
    return obj


def get(name: str) -> System:
    """The system called ``name``, or spelled ``module:attribute``; ``ValueError`` if none."""
    if name in _REGISTERED:
        return _REGISTERED[name]
    eps = _entry_points()
    if name in eps:
        return _load(eps[name], f"system {name!r} (entry point)")
    if name in BUILTIN:
        return _load(BUILTIN[name], f"system {name!r}")
    if ":" in name:
        return _load(name, f"--system {name}")
    raise ValueError(f"unknown system {name!r}; choose from {', '.join(names())} or give module:attribute")
