"""Crash and envelope monitors: when a flight stops being scored, and why.

A monitor's ``check(s, x, e)`` returns an int32 code (0 = fine) from the truth
state ``s``, controller state ``x`` and tracking error ``e`` after a step; the
names are ``CRASH_REASONS[code]``. Pure and jittable.
"""
from __future__ import annotations

import jax.numpy as jnp

from mpnc_jax import pytree

CRASH_REASONS = (
    "none",
    "non-finite state",
    "ground contact",
    "attitude limit",
    "lost tracking (position error)",
    "left model envelope",
)
CRASH_NONFINITE, CRASH_GROUND, CRASH_ATTITUDE, CRASH_TRACKING, CRASH_ENVELOPE = 1, 2, 3, 4, 5


class CrashMonitor(pytree.PyTreeNode):
    """Generic crash test: non-finite truth state, or tracking error norm too large.

    ``max_error``: bound on ``||e||_2`` over the components ``error_index`` of the
    tracking error (all components when ``error_index`` is None).
    Plants with a richer envelope subclass this and extend :meth:`check`.
    """

    max_error: float = 1e6
    error_index: tuple | None = pytree.field(pytree_node=False, default=None)

    #: Names of the codes :meth:`check` returns (index = code). A subclass with codes of
    #: its own extends the tuple (``reasons = CRASH_REASONS + ("rotor overspeed",)``).
    reasons = CRASH_REASONS

    def check(self, s, x, e):
        """Return an int32 crash code (0 = fine) for truth state ``s``, controller state ``x``, error ``e``."""
        ee = e if self.error_index is None else e[jnp.asarray(self.error_index)]
        code = jnp.where(jnp.linalg.norm(ee) > self.max_error, CRASH_TRACKING, 0)
        return jnp.where(jnp.all(jnp.isfinite(s)), code, CRASH_NONFINITE).astype(jnp.int32)


