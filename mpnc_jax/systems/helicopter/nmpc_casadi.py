"""Peer baseline: CasADi + IPOPT multiple-shooting NMPC on the helicopter's 6DOF design model.

What a user without the truth plant's equations would build: the SDRE design model
(:mod:`mpnc_jax.systems.helicopter.design`) written in CasADi symbolics,

    x' = drift6(x) + B_r u          (controller order, x (12,), u (4,) deviation from trim)

i.e. the same ``A(x) x + B_r u`` the SDRE designs on (``A(x) x == drift6(x)``; the
exact heave-gravity variant, the library default), discretized by RK4 over the
sample ``dt`` (``substeps`` RK4 steps per sample), ``horizon`` shooting intervals.

Optimal control problem solved at every call of :meth:`CasadiNMPC.solve`::

    min  sum_{j<N} e_j'Q e_j + u_j'R u_j  +  e_N' P e_N
    s.t. X_0 = x_meas,  X_{j+1} = F_rk4(X_j, U_j),
         u_min <= u_trim + U_j <= u_max                 (hard bounds: u_over = 0)

with ``e_j = X_j - x_des_j``. ``x_des_j`` is eq. 14 *on the predicted state*: the
target NED velocity at sample ``k + j`` rotated into the body frame through the
predicted attitude ``X_j``, trim roll/pitch, zero rates, desired yaw, target position
(``mpnc_jax.systems.helicopter.path.desired_state``, written symbolically). Documented
simplification: the yaw error is not wrapped inside the NLP; instead the desired yaws
of the horizon are shifted once per solve by the multiple of 2 pi that brings the
first one nearest the measured yaw (exact unless the yaw error crosses +-pi within
one horizon). ``P`` is a parameter (the benchmark passes the SDRE Riccati solution
at the measured state, the NMPC analogue of MPNC's cost-to-go eq. 10).

Warm start: the previous solution shifted by one sample (last interval repeated),
its first node replaced by the measurement. IPOPT with ``print_level 0``, exact
Hessian (CasADi AD), ``max_iter`` and ``max_cpu_time`` per solve; a solve that stops
on those limits returns its last iterate, flagged ``success=False`` in the info.

Scenario: :func:`check_scenario` says whether a :class:`mpnc_jax.scenario.Scenario`
is one this NMPC can model (the helicopter's: a ``HelicopterPlant`` model flying a
``PathTask``); :func:`target_rows` reads the target rows of its path.

``casadi`` is an optional dependency (the ``peers`` extra): it is imported when an
object is built, never at module import.
"""
from __future__ import annotations

import math
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax.systems.helicopter import design

#: Columns of one target row: NED position (3), NED velocity (3), desired yaw (1).
TARGET_WIDTH = 7


def check_scenario(sc) -> None:
    """``ValueError`` unless scenario ``sc`` is one this NMPC models: its model a
    :class:`~mpnc_jax.systems.helicopter.plant.HelicopterPlant` (the 6DOF design model's
    parameters, ``B_r``, trim attitude) and its task a
    :class:`~mpnc_jax.systems.helicopter.path.PathTask` (the target rows)."""
    from mpnc_jax.systems.helicopter.path import PathTask
    from mpnc_jax.systems.helicopter.plant import HelicopterPlant

    if not isinstance(sc.model, HelicopterPlant) or not isinstance(sc.task, PathTask):
        raise ValueError(f"CasadiNMPC models the helicopter's 6DOF design model on its test path; scenario "
                         f"{sc.name!r} has a {type(sc.model).__name__} model and a {type(sc.task).__name__} task")


def target_rows(task, k, horizon: int) -> jax.Array:
    """``(horizon + 1, TARGET_WIDTH)`` target rows of a ``PathTask`` for samples ``k .. k + horizon``:
    NED position (ft), NED velocity (ft/s), desired yaw (rad) at ``t = sample * task.dt`` (jittable)."""
    t = (k + jnp.arange(int(horizon) + 1)) * task.dt
    pos, vel, psi = jax.vmap(task.path.target)(t)
    return jnp.concatenate([pos, vel, psi[:, None]], axis=1)


def _casadi():
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError("mpnc_jax.systems.helicopter.nmpc_casadi needs casadi: pip install 'mpnc_jax[peers]'") from exc
    return casadi


def _rotation(ca, psi, theta, phi):
    """CasADi ``R_nb`` (3, 3), same formula as :func:`design.rotation_body_to_ned`."""
    cps, sps = ca.cos(psi), ca.sin(psi)
    cth, sth = ca.cos(theta), ca.sin(theta)
    cph, sph = ca.cos(phi), ca.sin(phi)
    return ca.vertcat(
        ca.horzcat(cth * cps, sph * sth * cps - cph * sps, cph * sth * cps + sph * sps),
        ca.horzcat(cth * sps, sph * sth * sps + cph * cps, cph * sth * sps - sph * cps),
        ca.horzcat(-sth, sph * cth, cph * cth),
    )


def casadi_drift(params):
    """CasADi ``Function('drift6', [x (12)], [x' (12)])`` mirroring :func:`design.drift6`.

    Rotor force frozen at the level-hover balance, exact heave gravity
    ``g (cos theta cos phi - 1)``; angular accelerations from ``J w' = -w x J w`` with
    ``J = [[Ixx, 0, -Ixz], [0, Iyy, 0], [-Ixz, 0, Izz]]`` (inverted numerically once).
    Units as in the design model (ft, s, rad).
    """
    ca = _casadi()
    g = float(params.g)
    Ixx, Iyy, Izz, Ixz = (float(params.Ixx), float(params.Iyy), float(params.Izz), float(params.Ixz))
    J = np.array([[Ixx, 0.0, -Ixz], [0.0, Iyy, 0.0], [-Ixz, 0.0, Izz]])
    x = ca.SX.sym("x", design.N_X)
    u, w, q, th, v, p, ph, r, ps = (x[i] for i in range(9))
    sth, cth = ca.sin(th), ca.cos(th)
    sph, cph = ca.sin(ph), ca.cos(ph)
    u_d = -(w * q - v * r) - g * sth
    v_d = -(u * r - w * p) + g * cth * sph
    w_d = -(v * p - u * q) + g * (cth * cph - 1.0)
    om = ca.vertcat(p, q, r)
    omd = ca.mtimes(ca.DM(np.linalg.inv(J)), -ca.cross(om, ca.mtimes(ca.DM(J), om)))
    tth = sth / cth
    phi_d = p + q * sph * tth + r * cph * tth
    th_d = q * cph - r * sph
    psi_d = (q * sph + r * cph) / cth
    pos_d = ca.mtimes(_rotation(ca, ps, th, ph), ca.vertcat(u, v, w))
    xd = ca.vertcat(u_d, w_d, omd[1], th_d, v_d, omd[0], phi_d, omd[2], psi_d, pos_d[0], pos_d[1], pos_d[2])
    return ca.Function("drift6", [x], [xd])


def casadi_dynamics(params, B_r):
    """``Function('f', [x (12), u (4)], [drift6(x) + B_r u])``; ``B_r (12, 4)`` numpy/JAX array."""
    ca = _casadi()
    B_r = np.asarray(B_r, dtype=float)
    if B_r.ndim != 2 or B_r.shape[0] != design.N_X:
        raise ValueError(f"casadi_dynamics: B_r must be ({design.N_X}, m), got {B_r.shape}")
    drift = casadi_drift(params)
    x = ca.SX.sym("x", design.N_X)
    u = ca.SX.sym("u", B_r.shape[1])
    return ca.Function("f", [x, u], [drift(x) + ca.mtimes(ca.DM(B_r), u)])


def rk4_map(f, dt: float, substeps: int = 1):
    """``Function('F', [x, u], [x_next])``: ``substeps`` RK4 steps of ``f`` over ``dt`` s, u held."""
    ca = _casadi()
    nx, nu = f.size1_in(0), f.size1_in(1)
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", nu)
    h = float(dt) / int(substeps)
    y = x
    for _ in range(int(substeps)):
        k1 = f(y, u)
        k2 = f(y + 0.5 * h * k1, u)
        k3 = f(y + 0.5 * h * k2, u)
        k4 = f(y + h * k3, u)
        y = y + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", [x, u], [y])


def _desired(ca, X, tgt, theta_trim: float, phi_trim: float):
    """Eq. 14 on a symbolic state ``X (12)`` with target row ``tgt (7)`` (pos, vel, psi)."""
    vb = ca.mtimes(_rotation(ca, X[design.IPSI], X[design.ITHETA], X[design.IPHI]).T, tgt[3:6])
    z = ca.SX(0)
    # controller order (u, w, q, theta, v, p, phi, r, psi, x, y, z)
    return ca.vertcat(vb[0], vb[2], z, theta_trim, vb[1], z, phi_trim, z, tgt[6], tgt[0], tgt[1], tgt[2])


class CasadiNMPC:
    """Multiple-shooting NMPC (see module docstring). Mutable: it holds the warm start.

    Args:
      plant: :class:`mpnc_jax.systems.helicopter.plant.HelicopterPlant`, the scenario's
        model (uses ``params``, ``B_r``, ``dt``, ``u_trim``, the box ``u_min``/``u_max``,
        ``trim_attitude``).
      weights: :class:`mpnc_jax.mpnc.cost.CostWeights` (``Q``, ``R``; ``R_sat`` is
        not needed: the bounds are hard).
      horizon: shooting intervals N (paper: 25).
      substeps: RK4 steps per sample in the prediction model.
      max_iter, max_cpu_time: IPOPT limits per solve (iterations, seconds).
      tol: IPOPT convergence tolerance.
    """

    def __init__(self, plant, weights, *, horizon: int = 25, substeps: int = 1, max_iter: int = 50,
                 max_cpu_time: float = 0.5, tol: float = 1e-6, ipopt_options: dict | None = None):
        ca = _casadi()
        if not (isinstance(horizon, (int, np.integer)) and horizon >= 1):
            raise ValueError(f"CasadiNMPC: horizon must be an integer >= 1, got {horizon!r}")
        self.N = N = int(horizon)
        self.nx, self.nu = design.N_X, int(np.asarray(plant.B_r).shape[1])
        nx, nu = self.nx, self.nu
        Q = np.asarray(weights.Q, dtype=float)
        R = np.asarray(weights.R, dtype=float)
        u_trim = np.asarray(plant.u_trim, dtype=float)
        u_min = np.asarray(plant.u_min, dtype=float)
        u_max = np.asarray(plant.u_max, dtype=float)
        theta_trim, phi_trim = (float(a) for a in np.asarray(plant.trim_attitude))
        f = casadi_dynamics(plant.params, plant.B_r)
        F = rk4_map(f, float(plant.dt), substeps)

        X = ca.SX.sym("X", nx, N + 1)
        U = ca.SX.sym("U", nu, N)
        x0 = ca.SX.sym("x0", nx)
        T = ca.SX.sym("T", TARGET_WIDTH, N + 1)
        P = ca.SX.sym("P", nx, nx)
        Qd, Rd = ca.DM(Q), ca.DM(R)
        J = 0
        g = [X[:, 0] - x0]
        for j in range(N):
            e = X[:, j] - _desired(ca, X[:, j], T[:, j], theta_trim, phi_trim)
            J = J + ca.mtimes([e.T, Qd, e]) + ca.mtimes([U[:, j].T, Rd, U[:, j]])
            g.append(X[:, j + 1] - F(X[:, j], U[:, j]))
        eN = X[:, N] - _desired(ca, X[:, N], T[:, N], theta_trim, phi_trim)
        J = J + ca.mtimes([eN.T, P, eN])
        w = ca.vertcat(ca.reshape(X, -1, 1), ca.reshape(U, -1, 1))
        p = ca.vertcat(x0, ca.reshape(T, -1, 1), ca.reshape(P, -1, 1))
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.max_iter": int(max_iter), "ipopt.max_cpu_time": float(max_cpu_time),
                "ipopt.tol": float(tol)}
        opts.update(ipopt_options or {})
        self._solver = ca.nlpsol("nmpc", "ipopt", {"x": w, "p": p, "f": J, "g": ca.vertcat(*g)}, opts)
        self._n_xvars = nx * (N + 1)
        lbu = np.tile(u_min - u_trim, N)
        ubu = np.tile(u_max - u_trim, N)
        self._lbw = np.concatenate([np.full(self._n_xvars, -np.inf), lbu])
        self._ubw = np.concatenate([np.full(self._n_xvars, np.inf), ubu])
        self._ng = nx * (N + 1)
        self._w = None

    def reset(self):
        """Forget the warm start."""
        self._w = None

    def _unpack(self, w):
        X = np.asarray(w[: self._n_xvars]).reshape(self.N + 1, self.nx)
        U = np.asarray(w[self._n_xvars:]).reshape(self.N, self.nu)
        return X, U

    def _initial_guess(self, x0):
        if self._w is None:
            X = np.tile(x0, (self.N + 1, 1))
            U = np.zeros((self.N, self.nu))
        else:
            Xp, Up = self._unpack(self._w)
            X = np.concatenate([Xp[1:], Xp[-1:]])
            U = np.concatenate([Up[1:], Up[-1:]])
            X[0] = x0
        return np.concatenate([X.ravel(), U.ravel()])

    def solve(self, x0, targets, P) -> tuple[np.ndarray, dict[str, Any]]:
        """One NMPC update from measured controller state ``x0 (12,)``.

        Args:
          x0: (12,) measured controller state (controller order).
          targets: (N + 1, 7) target rows for samples k .. k + N: NED position (ft),
            NED velocity (ft/s), desired yaw (rad, unwrapped).
          P: (12, 12) terminal weight.

        Returns ``(u0 (4,), info)``: the first control deviation of the solution and
        ``{"success", "status", "iterations", "seconds", "cost", "X" (N + 1, 12),
        "U" (N, 4)}`` (``seconds``: wall time of the IPOPT call; ``X, U`` the returned
        iterate, or the warm start where IPOPT returned non-finite values).
        """
        x0 = np.asarray(x0, dtype=float)
        targets = np.array(targets, dtype=float)
        P = np.asarray(P, dtype=float)
        if x0.shape != (self.nx,) or targets.shape != (self.N + 1, TARGET_WIDTH) or P.shape != (self.nx, self.nx):
            raise ValueError(f"CasadiNMPC.solve: shapes x0 {x0.shape}, targets {targets.shape}, P {P.shape}; "
                             f"expected ({self.nx},), ({self.N + 1}, {TARGET_WIDTH}), ({self.nx}, {self.nx})")
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(targets)) and np.all(np.isfinite(P))):
            raise ValueError("CasadiNMPC.solve: non-finite input")
        # yaw wrap resolved once per solve (module docstring)
        two_pi = 2.0 * math.pi
        targets[:, 6] += two_pi * np.round((x0[design.IPSI] - targets[0, 6]) / two_pi)
        p = np.concatenate([x0, targets.T.ravel(order="F"), P.ravel(order="F")])
        w0 = self._initial_guess(x0)
        t0 = time.perf_counter()
        sol = self._solver(x0=w0, p=p, lbx=self._lbw, ubx=self._ubw, lbg=np.zeros(self._ng), ubg=np.zeros(self._ng))
        seconds = time.perf_counter() - t0
        st = self._solver.stats()
        w = np.asarray(sol["x"]).ravel()
        finite = bool(np.all(np.isfinite(w)))
        if finite:
            self._w = w
        X, U = self._unpack(w if finite else w0)
        info = {"success": bool(st.get("success", False)) and finite, "status": str(st.get("return_status", "")),
                "iterations": int(st.get("iter_count", -1)), "seconds": seconds,
                "cost": float(sol["f"]) if finite else float("nan"), "X": X, "U": U}
        return np.clip(U[0], self._lbw[self._n_xvars:self._n_xvars + self.nu],
                       self._ubw[self._n_xvars:self._n_xvars + self.nu]), info
