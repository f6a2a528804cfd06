"""The helicopter as a :class:`mpnc_jax.systems.base.Plant`: truth model + SDRE design model.

* ``step(s, u)``: the 26-state truth model (``truth.step``) with the absolute
  command ``c = u_trim + u`` (saturated at the paper's limits inside the truth
  model, before the servos), ``dt = 0.097`` s.
* ``observe(s)``: the paper's 12-state controller vector
  (u, w, q, theta, v, p, phi, r, psi, x, y, z), read off the truth state.
* ``sdc(x)``: ``(Phi(x), Gamma)`` where ``Phi(x) = expm(A(x) dt)`` from the 6DOF
  SDC of the paper's Figure 4 and ``Gamma`` is the zero-order hold over ``dt`` of
  ``(A(x), B_r)``, ``B_r`` the *quasi-steady* control linearization of the truth
  model at hover trim (rotor, inflow and servo states residualized; see
  ``design.quasi_steady_gamma`` for why not the one-sample perturbation).

``u_trim`` is the hover trim command at the design altitude: controllers output
deviations from it. Build with :func:`hover_plant` (trims in float64).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax import pytree
from mpnc_jax.compile import SETUP_COMPILER_OPTIONS
from mpnc_jax.compile import jit as mjit
from mpnc_jax.systems.envelope import (
    CRASH_ATTITUDE,
    CRASH_ENVELOPE,
    CRASH_GROUND,
    CRASH_NONFINITE,
    CRASH_TRACKING,
    CrashMonitor,
)
from mpnc_jax.systems.base import Plant
from mpnc_jax.systems.helicopter import design, truth
from mpnc_jax.systems.helicopter.linearize import fast_indices, linearize
from mpnc_jax.systems.helicopter.params import HelicopterParams
from mpnc_jax.systems.helicopter.trim import trim

_DEG = math.pi / 180.0


class HelicopterPlant(Plant):
    """Truth model and design model of the UH-60-class helicopter (units: ft, slug, s, rad).

    Fields: ``params`` (HelicopterParams), ``c_trim (4,)`` hover trim command
    (rad), ``s_trim (26,)`` hover trim state at the design point, ``B_r (12, 4)``
    quasi-steady input matrix of the design model.
    """

    params: HelicopterParams
    c_trim: jax.Array
    s_trim: jax.Array
    B_r: jax.Array

    n_state: int = pytree.field(pytree_node=False, default=truth.N_STATE)
    n_x: int = pytree.field(pytree_node=False, default=12)
    n_u: int = pytree.field(pytree_node=False, default=truth.N_U)

    #: How plots show the commanded blade angles (rad shown in deg).
    control_names = ("theta0 (0.75R)", "theta1c (lateral)", "theta1s (longitudinal)", "thetaT (tail)")
    control_scale = 180.0 / math.pi
    control_units = "deg"

    @property
    def dt(self) -> float:
        return self.params.dt

    @property
    def u_trim(self) -> jax.Array:
        return self.c_trim

    @property
    def u_limits(self) -> jax.Array:
        return truth.control_limits(self.params)

    @property
    def trim_attitude(self) -> jax.Array:
        """(theta_trim, phi_trim), rad: the hover trim pitch and roll (roll/pitch reference)."""
        return jnp.stack([self.s_trim[7], self.s_trim[6]])

    def step(self, s, u):
        return truth.step(self.params, s, self.c_trim + u)

    def observe(self, s):
        return design.controller_state(s)

    def sdc(self, x):
        return design.design_sdc(self.params, x, self.B_r, self.params.dt)

    def initial_state(self, pos_ned, psi=0.0) -> jax.Array:
        """Hover trim state moved to ``pos_ned (3,)`` ft with heading ``psi`` rad.

        The trim is heading-independent (no wind), so only position and psi change.
        """
        s = self.s_trim
        s = s.at[9:12].set(jnp.asarray(pos_ned, s.dtype))
        return s.at[8].set(jnp.asarray(psi, s.dtype))


def _plant_key(params: HelicopterParams, altitude_ft: float) -> str:
    """Key of a trimmed hover plant: parameters, altitude, and the code and JAX version
    that computed it (every source file of the helicopter model and the linear solve)."""
    import hashlib
    from pathlib import Path

    import mpnc_jax
    from mpnc_jax.digest import tree_digest

    h = hashlib.sha256()
    for part in (mpnc_jax.__version__, jax.__version__, repr(float(altitude_ft))):
        h.update(part.encode())
    h.update(tree_digest(params))   # structure (static fields), shapes, dtypes and values
    here = Path(__file__).resolve().parent
    pkg = here.parent.parent
    for f in sorted(here.glob("*.py")) + [pkg / "systems" / "rotations.py", pkg / "linalg" / "solve.py",
                                          pkg / "linalg" / "options.py"]:
        h.update(f.read_bytes())
    return h.hexdigest()[:32]


def hover_plant(params: HelicopterParams | None = None, altitude_ft: float = 100.0, *, status=None,
                cache_dir=None, while_trimming=None) -> HelicopterPlant:
    """Trim at hover at ``altitude_ft`` and build the plant (eager; needs float64).

    ``status``: optional callable told one line per phase (trimming, linearizing).
    ``cache_dir``: optional directory where the trim and the linearization are kept
    (``helicopter-hover-<key>.npz``, keyed by the parameters, the altitude and the code and
    JAX versions); a later call with the same key loads them, bit for bit, instead of
    trimming again. ``while_trimming``: optional callable run in a thread of its own while
    the trim runs (not on a cache hit), e.g. compiling later set-up programs ahead on
    placeholder values (:func:`placeholder_plant`); its errors are ignored (the
    foreground work that needs it reports them). The interpreter waits for it at exit: it
    is not a daemon thread, since one inside a JAX call when the interpreter finalizes
    aborts the process (SIGABRT), which would replace the exit status of, e.g., a trim
    that failed.
    """
    import os

    params = HelicopterParams() if params is None else params
    path = None
    if cache_dir is not None:
        path = os.path.join(cache_dir, f"helicopter-hover-{_plant_key(params, altitude_ft)}.npz")
        if os.path.exists(path):
            try:
                with np.load(path) as z:
                    plant = HelicopterPlant(params=params, c_trim=jnp.asarray(z["c_trim"]),
                                            s_trim=jnp.asarray(z["s_trim"]), B_r=jnp.asarray(z["B_r"]))
                if status is not None:
                    status(f"hover trim and linearization from the cache ({path})")
                return plant
            except Exception:  # noqa: BLE001 - any unreadable entry (truncated zip, ...): trim again, overwrite
                pass
    if while_trimming is not None:
        import threading

        def ahead():
            try:
                while_trimming()
            except Exception:  # noqa: BLE001 - the foreground design reports any real error
                pass

        threading.Thread(target=ahead, name="mpnc_jax ahead of trim", daemon=False).start()
    tr = trim(params, 0.0, altitude_ft, status=status)
    if not bool(tr.converged):
        raise RuntimeError(f"hover trim did not converge (residual {float(tr.residual_norm):.3e})")
    if status is not None:
        status("linearizing the truth model at trim (quasi-steady rotor, inflow and servos)")
    A, B = linearize(params, tr.s, tr.c)   # eager: the trim's compiled program
    # residualize the dynamic non-rigid states (rotor, inflow, servo; the tail inflow
    # only when it is dynamic); rows come out in controller order
    keep = tuple(range(12)) + tuple(int(i) for i in fast_indices(params))
    B_r = _quasi_steady_B(A, B, keep)
    plant = HelicopterPlant(params=params, c_trim=tr.c, s_trim=tr.s, B_r=B_r)
    if path is not None:
        try:
            os.makedirs(cache_dir, exist_ok=True)
            tmp = f"{path}.{os.getpid()}.tmp.npz"
            np.savez(tmp, c_trim=np.asarray(tr.c), s_trim=np.asarray(tr.s), B_r=np.asarray(B_r))
            os.replace(tmp, path)
        except OSError:
            pass   # a read-only cache costs only the next trim
    return plant


def placeholder_plant(params: HelicopterParams | None = None) -> HelicopterPlant:
    """A plant of :func:`hover_plant`'s structure, shapes and dtypes with zero trim values:
    for compiling programs ahead of the trim (their results on it mean nothing)."""
    params = HelicopterParams() if params is None else params
    z = lambda *shape: jnp.zeros(shape, dtype=jnp.result_type(float))  # noqa: E731
    return HelicopterPlant(params=params, c_trim=z(truth.N_U), s_trim=z(truth.N_STATE), B_r=z(12, truth.N_U))


@mjit(static_argnames="keep", compiler_options=SETUP_COMPILER_OPTIONS)
def _quasi_steady_B(A, B, keep: tuple):
    """``B_r (12, 4)`` of the truth linearization restricted to ``keep`` (one compiled program)."""
    idx = np.asarray(keep)
    return design.quasi_steady_input(A[np.ix_(idx, idx)], B[idx], np.asarray(design.TRUTH_TO_CONTROLLER))


class HelicopterCrashMonitor(CrashMonitor):
    """Crash / loss-of-tracking / envelope tests for helicopter flights (documented thresholds).

    * non-finite truth state;
    * ground: altitude ``-z`` below ``min_altitude_ft`` (0 ft);
    * attitude: ``|phi|`` or ``|theta|`` above ``max_attitude_rad`` (60 deg);
    * lost tracking: inertial position error above ``max_position_error_ft`` (60 ft);
    * model envelope: vortex-ring descent (inertial descent rate above
      ``vrs_fraction`` (0.3) of the hover induced velocity ``v_h`` while horizontal
      speed is below ``v_h``, where momentum/Pitt-Peters inflow is invalid),
      airspeed above ``max_speed_ftps`` (250 ft/s), or flapping above
      ``max_flap_rad`` (15 deg, blade/droop-stop limits).
    """

    max_position_error_ft: float = 60.0
    max_attitude_rad: float = 60.0 * _DEG
    min_altitude_ft: float = 0.0
    v_h_ftps: float = 38.9
    vrs_fraction: float = 0.3
    max_speed_ftps: float = 250.0
    max_flap_rad: float = 15.0 * _DEG

    def check(self, s, x, e):
        pos_err = jnp.sqrt(jnp.sum(e[9:12] ** 2))
        R = design.rotation_body_to_ned(s[8], s[7], s[6])
        v_ned = R @ s[0:3]
        horiz = jnp.sqrt(v_ned[0] ** 2 + v_ned[1] ** 2)
        vrs = (v_ned[2] > self.vrs_fraction * self.v_h_ftps) & (horiz < self.v_h_ftps)
        speed = jnp.sqrt(jnp.sum(s[0:3] ** 2))
        flap = jnp.sqrt(s[13] ** 2 + s[14] ** 2)
        envelope = vrs | (speed > self.max_speed_ftps) | (flap > self.max_flap_rad)
        code = jnp.int32(0)
        code = jnp.where(envelope, CRASH_ENVELOPE, code)
        code = jnp.where(pos_err > self.max_position_error_ft, CRASH_TRACKING, code)
        code = jnp.where((jnp.abs(s[6]) > self.max_attitude_rad) | (jnp.abs(s[7]) > self.max_attitude_rad), CRASH_ATTITUDE, code)
        code = jnp.where(-s[11] < self.min_altitude_ft, CRASH_GROUND, code)
        code = jnp.where(jnp.all(jnp.isfinite(s)), code, CRASH_NONFINITE)
        return code.astype(jnp.int32)
