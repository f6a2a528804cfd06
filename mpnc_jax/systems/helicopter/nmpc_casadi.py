"""Peer baseline: CasADi + IPOPT multiple-shooting NMPC on the helicopter's 6DOF rigid body.

What a user without the truth plant's equations would build: the SDRE design model's
rigid body (:mod:`mpnc_jax.systems.helicopter.design`) written in CasADi symbolics,
with the rotor force and moment modelled as *trim plus linear deviation*::

    x' = f_rb(x) + B_r u + d(x, u)     (controller order, x (12,), u (4,) deviation from trim)

* ``f_rb`` (:func:`casadi_drift`): rigid-body kinematics and gravity with the rotor
  force frozen at its **trim value in body axes**, ``F/m = g (sin th_t, -cos th_t sin ph_t,
  -cos th_t cos ph_t)`` (``model="trim"``, the default), and zero moment. At hover trim
  (zero body velocities and rates, attitude ``(th_t, ph_t)``) this force balances
  gravity exactly, so ``f_rb(x_trim) + B_r 0 = 0``: the trim attitude the cost asks
  for is an equilibrium of the model. ``model="level"`` is the former (issue 13)
  prediction model, the SDRE's :func:`design.drift6` with the force frozen at the
  level-hover balance ``(0, 0, -m g)``; its equilibrium is level attitude, and at the
  trim attitude it predicts ``-g sin th_t`` forward and ``g cos th_t sin ph_t``
  lateral acceleration (kept only to reproduce that result).
* ``B_r (12, 4)``: the truth model's quasi-steady control linearization at hover trim
  (the plant's ``B_r``), acting on the deviation ``u`` from the trim command.
* ``d(x, u) = c + D_x (x - x_lin) + D_u (u - u_lin)`` (12,): an affine correction,
  parameters of every solve (zero by default). The benchmark uses it for the
  offset-free variant (``c`` = an acceleration-bias estimate) and for the
  truth-linearization variant (``c, D_x, D_u`` make the model's value and first
  derivatives at the measured state equal the truth plant's quasi-steady ones).

Discretized by RK4 over the sample ``dt`` (``substeps`` RK4 steps per sample), ``u``
and ``d``'s parameters held over the sample, ``horizon`` shooting intervals.

Optimal control problem solved at every call of :meth:`CasadiNMPC.solve`::

    min  sum_{j<N} e_j'Q e_j + u_j'R u_j  +  e_N' P e_N
    s.t. X_0 = x_meas,  X_{j+1} = F_rk4(X_j, U_j; d),
         u_min <= u_trim + U_j <= u_max                 (hard bounds: u_over = 0)

with ``e_j = X_j - x_des_j``. ``x_des_j`` is eq. 14 *on the predicted state*: the
target NED velocity at sample ``k + j`` rotated into the body frame through the
predicted attitude ``X_j``, trim roll/pitch, zero rates, desired yaw, target position
(``mpnc_jax.systems.helicopter.path.desired_state``, written symbolically). Documented
simplification: the yaw error is not wrapped inside the NLP; instead the desired yaws
of the horizon are shifted once per solve by the multiple of 2 pi that brings the
first one nearest the measured yaw (exact unless the yaw error crosses +-pi within
one horizon). ``P`` is a parameter (the benchmark passes the SDRE Riccati solution
at the predicted state at the horizon's end, eq. 10's ``P(x[t+N])``; see
:meth:`CasadiNMPC.terminal_state_guess`).

Warm start: the previous primal solution shifted by the samples elapsed since it
(``solve(..., elapsed=m)``, default one; the last node / interval repeated ``m`` times),
its first node replaced by the measurement, and (``warm_start_dual``, default) the
previous bound and constraint multipliers ``lam_x``, ``lam_g`` shifted the same way, passed with IPOPT ``warm_start_init_point yes`` (and the warm-start
pushes and ``mu_init`` of :data:`WARM_START_OPTIONS`). IPOPT with ``print_level 0``,
exact Hessian (CasADi AD), ``max_iter`` and ``max_cpu_time`` per solve; a solve that
stops on those limits returns its last iterate, flagged ``success=False`` in the info.

Between re-solves (a flight that solves every ``resolve`` samples only,
``benchmarks.peers.casadi_nmpc_flight``): :meth:`CasadiNMPC.plan_feedback` gives the
time-varying LQ feedback of the last solution, the Riccati recursion of the NLP's own
Gauss-Newton approximation along the returned plan (dynamics ``F`` linearized at
``(X_j, U_j)`` with the solve's correction; stage weight ``J_e' Q J_e`` and terminal
``J_e' P J_e`` with ``J_e = de/dX`` of the tracking error, eq. 14's dependence on the
predicted attitude included; ``R``), i.e. the first-order sensitivity of the optimal
plan to the state where no control bound is active. Sample ``k_s + j`` then applies
``U_j - K_j (x - X_j)``, clipped to the box.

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


#: The prediction models :class:`CasadiNMPC` can use (module docstring).
MODELS = ("trim", "level")

#: IPOPT options added when the dual warm start is on: start from the given primal and
#: multipliers (``warm_start_init_point``), push them off the bounds by little, and start
#: the barrier parameter small so the first iterations do not move far from the warm start.
WARM_START_OPTIONS = {"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-6,
                      "ipopt.warm_start_bound_frac": 1e-6, "ipopt.warm_start_mult_bound_push": 1e-6,
                      "ipopt.warm_start_slack_bound_push": 1e-6, "ipopt.warm_start_slack_bound_frac": 1e-6,
                      "ipopt.mu_init": 1e-4}


def trim_specific_force(params, trim_attitude) -> np.ndarray:
    """``(3,)`` ft/s^2: the rotor force per unit mass, body axes, that balances gravity at
    hover with pitch/roll ``trim_attitude = (theta_t, phi_t)`` rad (zero velocity and rates):
    ``-R_nb(0, theta_t, phi_t)' (0, 0, g) = g (sin theta_t, -cos theta_t sin phi_t,
    -cos theta_t cos phi_t)``. ``(0, 0)`` gives the level-hover balance ``(0, 0, -g)``."""
    th, ph = (float(a) for a in np.asarray(trim_attitude, dtype=float).reshape(2))
    g = float(params.g)
    return g * np.array([math.sin(th), -math.cos(th) * math.sin(ph), -math.cos(th) * math.cos(ph)])


def casadi_drift(params, trim_attitude=None):
    """CasADi ``Function('drift6', [x (12)], [x' (12)])``: the rigid body with a frozen rotor force.

    ``trim_attitude`` None (the former prediction model, :func:`design.drift6` exactly):
    rotor force frozen at the level-hover balance, exact heave gravity
    ``g (cos theta cos phi - 1)``. ``trim_attitude = (theta_t, phi_t)`` rad: rotor force
    frozen at :func:`trim_specific_force`, so that (zero velocities and rates)
    ``theta = theta_t, phi = phi_t`` is an equilibrium::

        u' = -(w q - v r) - g sin(theta)          + g sin(theta_t)
        v' = -(u r - w p) + g cos(theta) sin(phi) - g cos(theta_t) sin(phi_t)
        w' = -(v p - u q) + g cos(theta) cos(phi) - g cos(theta_t) cos(phi_t)

    (``(0, 0)`` reproduces the level model). Angular accelerations from
    ``J w' = -w x J w`` with ``J = [[Ixx, 0, -Ixz], [0, Iyy, 0], [-Ixz, 0, Izz]]`` (inverted
    numerically once); Euler kinematics; NED position rates ``R_nb (u, v, w)``. Units as
    in the design model (ft, s, rad).
    """
    ca = _casadi()
    g = float(params.g)
    a_r = trim_specific_force(params, (0.0, 0.0) if trim_attitude is None else trim_attitude)
    Ixx, Iyy, Izz, Ixz = (float(params.Ixx), float(params.Iyy), float(params.Izz), float(params.Ixz))
    J = np.array([[Ixx, 0.0, -Ixz], [0.0, Iyy, 0.0], [-Ixz, 0.0, Izz]])
    x = ca.SX.sym("x", design.N_X)
    u, w, q, th, v, p, ph, r, ps = (x[i] for i in range(9))
    sth, cth = ca.sin(th), ca.cos(th)
    sph, cph = ca.sin(ph), ca.cos(ph)
    u_d = -(w * q - v * r) - g * sth + a_r[0]
    v_d = -(u * r - w * p) + g * cth * sph + a_r[1]
    if trim_attitude is None:   # the level model, written as drift6 writes it (rounding-identical)
        w_d = -(v * p - u * q) + g * (cth * cph - 1.0)
    else:
        w_d = -(v * p - u * q) + g * cth * cph + a_r[2]
    om = ca.vertcat(p, q, r)
    omd = ca.mtimes(ca.DM(np.linalg.inv(J)), -ca.cross(om, ca.mtimes(ca.DM(J), om)))
    tth = sth / cth
    phi_d = p + q * sph * tth + r * cph * tth
    th_d = q * cph - r * sph
    psi_d = (q * sph + r * cph) / cth
    pos_d = ca.mtimes(_rotation(ca, ps, th, ph), ca.vertcat(u, v, w))
    xd = ca.vertcat(u_d, w_d, omd[1], th_d, v_d, omd[0], phi_d, omd[2], psi_d, pos_d[0], pos_d[1], pos_d[2])
    return ca.Function("drift6", [x], [xd])


def casadi_dynamics(params, B_r, trim_attitude=None):
    """``Function('f', [x (12), u (4)], [f_rb(x) + B_r u])``; ``B_r (12, 4)`` numpy/JAX array,
    ``f_rb = casadi_drift(params, trim_attitude)``."""
    ca = _casadi()
    B_r = np.asarray(B_r, dtype=float)
    if B_r.ndim != 2 or B_r.shape[0] != design.N_X:
        raise ValueError(f"casadi_dynamics: B_r must be ({design.N_X}, m), got {B_r.shape}")
    drift = casadi_drift(params, trim_attitude)
    x = ca.SX.sym("x", design.N_X)
    u = ca.SX.sym("u", B_r.shape[1])
    return ca.Function("f", [x, u], [drift(x) + ca.mtimes(ca.DM(B_r), u)])


def corrected_dynamics(f):
    """``Function('fc', [x, u, c, Dx, Du, x_lin, u_lin], [f(x, u) + c + Dx (x - x_lin) + Du (u - u_lin)])``
    for ``f = Function([x (n), u (m)], [x' (n)])``: ``c (n)``, ``Dx (n, n)``, ``Du (n, m)``,
    ``x_lin (n)``, ``u_lin (m)`` (the affine correction ``d`` of the module docstring)."""
    ca = _casadi()
    nx, nu = f.size1_in(0), f.size1_in(1)
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    c, Dx, Du = ca.SX.sym("c", nx), ca.SX.sym("Dx", nx, nx), ca.SX.sym("Du", nx, nu)
    xl, ul = ca.SX.sym("x_lin", nx), ca.SX.sym("u_lin", nu)
    return ca.Function("fc", [x, u, c, Dx, Du, xl, ul],
                       [f(x, u) + c + ca.mtimes(Dx, x - xl) + ca.mtimes(Du, u - ul)])


def rk4_map(f, dt: float, substeps: int = 1):
    """``Function('F', [x, u, *rest], [x_next])``: ``substeps`` RK4 steps of ``f(x, u, *rest)``
    over ``dt`` s, ``u`` and the further inputs ``rest`` (if any) held."""
    ca = _casadi()
    ins = [ca.SX.sym(f.name_in(i), f.size_in(i)) for i in range(f.n_in())]
    x, rest = ins[0], ins[1:]
    h = float(dt) / int(substeps)
    y = x
    for _ in range(int(substeps)):
        k1 = f(y, *rest)
        k2 = f(y + 0.5 * h * k1, *rest)
        k3 = f(y + 0.5 * h * k2, *rest)
        k4 = f(y + h * k3, *rest)
        y = y + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", ins, [y])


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
      model: ``"trim"`` (rotor force frozen at the trim force: the trim is an
        equilibrium; default) or ``"level"`` (the former, inconsistent model).
      warm_start_dual: pass the shifted multipliers of the previous solve with
        :data:`WARM_START_OPTIONS` (True) or the primal warm start only (False).
      ipopt_options: further CasADi/IPOPT options (``"ipopt.<name>"``), applied last.
    """

    def __init__(self, plant, weights, *, horizon: int = 25, substeps: int = 1, max_iter: int = 50,
                 max_cpu_time: float = 0.5, tol: float = 1e-6, model: str = "trim", warm_start_dual: bool = True,
                 ipopt_options: dict | None = None):
        ca = _casadi()
        if not (isinstance(horizon, (int, np.integer)) and horizon >= 1):
            raise ValueError(f"CasadiNMPC: horizon must be an integer >= 1, got {horizon!r}")
        if model not in MODELS:
            raise ValueError(f"CasadiNMPC: model must be one of {MODELS}, got {model!r}")
        if not (isinstance(substeps, (int, np.integer)) and substeps >= 1):
            raise ValueError(f"CasadiNMPC: substeps must be an integer >= 1, got {substeps!r}")
        self.N = N = int(horizon)
        self.model = model
        self.nx, self.nu = design.N_X, int(np.asarray(plant.B_r).shape[1])
        nx, nu = self.nx, self.nu
        Q = np.asarray(weights.Q, dtype=float)
        R = np.asarray(weights.R, dtype=float)
        u_trim = np.asarray(plant.u_trim, dtype=float)
        u_min = np.asarray(plant.u_min, dtype=float)
        u_max = np.asarray(plant.u_max, dtype=float)
        theta_trim, phi_trim = (float(a) for a in np.asarray(plant.trim_attitude))
        #: ``x_trim (12,)``: hover at the trim attitude, zero velocities, rates, heading, position.
        self.x_trim = np.zeros(nx)
        self.x_trim[design.ITHETA], self.x_trim[design.IPHI] = theta_trim, phi_trim
        self.B_r = np.asarray(plant.B_r, dtype=float)
        self.dt = float(plant.dt)
        self.f = casadi_dynamics(plant.params, plant.B_r, (theta_trim, phi_trim) if model == "trim" else None)
        xs, us = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        fx = self.f(xs, us)
        self.f_jac = ca.Function("f_jac", [xs, us], [fx, ca.jacobian(fx, xs), ca.jacobian(fx, us)])
        self.F = F = rk4_map(corrected_dynamics(self.f), self.dt, substeps)
        fi = [ca.SX.sym(F.name_in(i), F.size_in(i)) for i in range(F.n_in())]
        Fo = F(*fi)
        #: ``(x, u, c, Dx, Du, x_lin, u_lin) -> (dF/dx, dF/du)``: the discrete model's Jacobians.
        self.F_jac = ca.Function("F_jac", fi, [ca.jacobian(Fo, fi[0]), ca.jacobian(Fo, fi[1])])
        xe, te = ca.SX.sym("x", nx), ca.SX.sym("t", TARGET_WIDTH)
        ee = xe - _desired(ca, xe, te, theta_trim, phi_trim)
        #: ``(x, target row) -> de/dx``: the tracking error's Jacobian (eq. 14 on the predicted state).
        self.e_jac = ca.Function("e_jac", [xe, te], [ca.jacobian(ee, xe)])
        self._Q, self._R = Q, R

        X = ca.SX.sym("X", nx, N + 1)
        U = ca.SX.sym("U", nu, N)
        x0 = ca.SX.sym("x0", nx)
        T = ca.SX.sym("T", TARGET_WIDTH, N + 1)
        P = ca.SX.sym("P", nx, nx)
        c, Dx, Du = ca.SX.sym("c", nx), ca.SX.sym("Dx", nx, nx), ca.SX.sym("Du", nx, nu)
        xl, ul = ca.SX.sym("x_lin", nx), ca.SX.sym("u_lin", nu)
        Qd, Rd = ca.DM(Q), ca.DM(R)
        J = 0
        g = [X[:, 0] - x0]
        for j in range(N):
            e = X[:, j] - _desired(ca, X[:, j], T[:, j], theta_trim, phi_trim)
            J = J + ca.mtimes([e.T, Qd, e]) + ca.mtimes([U[:, j].T, Rd, U[:, j]])
            g.append(X[:, j + 1] - F(X[:, j], U[:, j], c, Dx, Du, xl, ul))
        eN = X[:, N] - _desired(ca, X[:, N], T[:, N], theta_trim, phi_trim)
        J = J + ca.mtimes([eN.T, P, eN])
        w = ca.vertcat(ca.reshape(X, -1, 1), ca.reshape(U, -1, 1))
        p = ca.vertcat(x0, ca.reshape(T, -1, 1), ca.reshape(P, -1, 1), c, ca.reshape(Dx, -1, 1),
                       ca.reshape(Du, -1, 1), xl, ul)
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.max_iter": int(max_iter), "ipopt.max_cpu_time": float(max_cpu_time),
                "ipopt.tol": float(tol)}
        self.warm_start_dual = bool(warm_start_dual)
        if self.warm_start_dual:
            opts.update(WARM_START_OPTIONS)
        opts.update(ipopt_options or {})
        #: The IPOPT options in force (for reports).
        self.ipopt_options = {k: v for k, v in opts.items() if k.startswith("ipopt.")}
        self._solver = ca.nlpsol("nmpc", "ipopt", {"x": w, "p": p, "f": J, "g": ca.vertcat(*g)}, opts)
        self._n_xvars = nx * (N + 1)
        lbu = np.tile(u_min - u_trim, N)
        ubu = np.tile(u_max - u_trim, N)
        self._lbw = np.concatenate([np.full(self._n_xvars, -np.inf), lbu])
        self._ubw = np.concatenate([np.full(self._n_xvars, np.inf), ubu])
        self._ng = nx * (N + 1)
        self._w = None
        self._lam_x = None
        self._lam_g = None
        self._last = None   # (targets, P, correction) of the last solve (plan_feedback)

    def reset(self):
        """Forget the warm start (primal and dual)."""
        self._w = self._lam_x = self._lam_g = None
        self._last = None

    def _unpack(self, w):
        X = np.asarray(w[: self._n_xvars]).reshape(self.N + 1, self.nx)
        U = np.asarray(w[self._n_xvars:]).reshape(self.N, self.nu)
        return X, U

    @staticmethod
    def _shift_rows(a, m: int):
        """Rows of ``a`` shifted ``m`` ahead, the last row repeated ``m`` times at the end."""
        return np.concatenate([a[m:], np.repeat(a[-1:], m, axis=0)])

    def _shift(self, w, first=None, m: int = 1):
        """Shift a primal-shaped vector (X nodes, then U) ``m`` samples; last node / interval repeated."""
        Xp, Up = self._unpack(w)
        X = self._shift_rows(Xp, m)
        U = self._shift_rows(Up, m)
        if first is not None:
            X[0] = first
        return np.concatenate([X.ravel(), U.ravel()])

    def _initial_guess(self, x0, m: int = 1):
        if self._w is None:
            X = np.tile(x0, (self.N + 1, 1))
            U = np.zeros((self.N, self.nu))
            return np.concatenate([X.ravel(), U.ravel()])
        return self._shift(self._w, first=x0, m=m)

    def terminal_state_guess(self) -> np.ndarray | None:
        """``(12,)`` the state the previous plan predicts at the end of the next horizon
        (its last node, the shifted warm start's ``X_N``); None before the first solve."""
        if self._w is None:
            return None
        return self._unpack(self._w)[0][-1].copy()

    def _correction(self, correction):
        nx, nu = self.nx, self.nu
        if correction is None:
            return np.zeros(nx), np.zeros((nx, nx)), np.zeros((nx, nu)), np.zeros(nx), np.zeros(nu)
        try:
            c, Dx, Du, xl, ul = (np.asarray(a, dtype=float) for a in correction)
        except (TypeError, ValueError):
            raise ValueError("CasadiNMPC: correction must be (c, Dx, Du, x_lin, u_lin) or None") from None
        if (c.shape, Dx.shape, Du.shape, xl.shape, ul.shape) != ((nx,), (nx, nx), (nx, nu), (nx,), (nu,)):
            raise ValueError(f"CasadiNMPC: correction shapes c {c.shape}, Dx {Dx.shape}, Du {Du.shape}, x_lin "
                             f"{xl.shape}, u_lin {ul.shape}; expected ({nx},), ({nx}, {nx}), ({nx}, {nu}), "
                             f"({nx},), ({nu},)")
        if not all(np.all(np.isfinite(a)) for a in (c, Dx, Du, xl, ul)):
            raise ValueError("CasadiNMPC: non-finite correction")
        return c, Dx, Du, xl, ul

    def derivative(self, x, u=None) -> np.ndarray:
        """``(12,)`` the model's ``x' = f_rb(x) + B_r u`` (no correction) at ``x (12,)``, ``u (4,)``
        (deviation from trim, default 0); controller-order units per second."""
        u = np.zeros(self.nu) if u is None else np.asarray(u, dtype=float)
        return np.asarray(self.f(np.asarray(x, dtype=float), u)).ravel()

    def jacobians(self, x, u) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x' (12,), A = dx'/dx (12, 12), B = dx'/du (12, 4))`` of the uncorrected model."""
        fx, A, B = self.f_jac(np.asarray(x, dtype=float), np.asarray(u, dtype=float))
        return np.asarray(fx).ravel(), np.asarray(A), np.asarray(B)

    def predict(self, x, u, correction=None) -> np.ndarray:
        """``(12,)`` the model's state one sample after ``x (12,)`` under ``u (4,)`` held, with
        the affine ``correction`` (see :meth:`solve`): the discretization the NLP uses."""
        c = self._correction(correction)
        return np.asarray(self.F(np.asarray(x, dtype=float), np.asarray(u, dtype=float), *c)).ravel()

    def solve(self, x0, targets, P, correction=None, elapsed: int = 1) -> tuple[np.ndarray, dict[str, Any]]:
        """One NMPC update from measured controller state ``x0 (12,)``.

        Args:
          x0: (12,) measured controller state (controller order).
          targets: (N + 1, 7) target rows for samples k .. k + N: NED position (ft),
            NED velocity (ft/s), desired yaw (rad, unwrapped).
          P: (12, 12) terminal weight.
          correction: None (the model alone) or ``(c (12,), Dx (12, 12), Du (12, 4),
            x_lin (12,), u_lin (4,))``: the model becomes
            ``f(x, u) + c + Dx (x - x_lin) + Du (u - u_lin)`` over the whole horizon.
          elapsed: samples since the previous solve (1 .. N): the primal and dual warm
            starts are shifted by that many samples.

        Returns ``(u0 (4,), info)``: the first control deviation of the solution and
        ``{"success", "status", "iterations", "seconds", "cost", "X" (N + 1, 12),
        "U" (N, 4), "cpu_seconds"}`` (``seconds``: wall time of the IPOPT call, ``cpu_seconds`` the
        process CPU time it took (less sensitive to other load on the machine); ``X, U`` the returned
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
        if not (isinstance(elapsed, (int, np.integer)) and 1 <= elapsed <= self.N):
            raise ValueError(f"CasadiNMPC.solve: elapsed must be an integer in 1 .. N = {self.N}, got {elapsed!r}")
        m = int(elapsed)
        corr = self._correction(correction)
        # yaw wrap resolved once per solve (module docstring)
        two_pi = 2.0 * math.pi
        targets[:, 6] += two_pi * np.round((x0[design.IPSI] - targets[0, 6]) / two_pi)
        p = np.concatenate([x0, targets.T.ravel(order="F"), P.ravel(order="F"), corr[0], corr[1].ravel(order="F"),
                            corr[2].ravel(order="F"), corr[3], corr[4]])
        w0 = self._initial_guess(x0, m)
        args = dict(x0=w0, p=p, lbx=self._lbw, ubx=self._ubw, lbg=np.zeros(self._ng), ubg=np.zeros(self._ng))
        if self.warm_start_dual and self._lam_x is not None:
            args["lam_x0"] = self._shift(self._lam_x, m=m)
            lg = self._lam_g.reshape(self.N + 1, self.nx)
            args["lam_g0"] = self._shift_rows(lg, m).ravel()
        t0, c0 = time.perf_counter(), time.process_time()
        sol = self._solver(**args)
        seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - c0
        st = self._solver.stats()
        w = np.asarray(sol["x"]).ravel()
        lam_x = np.asarray(sol["lam_x"]).ravel()
        lam_g = np.asarray(sol["lam_g"]).ravel()
        finite = bool(np.all(np.isfinite(w)))
        if finite:
            self._w = w
            if np.all(np.isfinite(lam_x)) and np.all(np.isfinite(lam_g)):
                self._lam_x, self._lam_g = lam_x, lam_g
        X, U = self._unpack(w if finite else w0)
        self._last = (targets, P, corr)
        info = {"success": bool(st.get("success", False)) and finite, "status": str(st.get("return_status", "")),
                "iterations": int(st.get("iter_count", -1)), "seconds": seconds, "cpu_seconds": cpu_seconds,
                "cost": float(sol["f"]) if finite else float("nan"), "X": X, "U": U}
        return np.clip(U[0], self._lbw[self._n_xvars:self._n_xvars + self.nu],
                       self._ubw[self._n_xvars:self._n_xvars + self.nu]), info

    def plan_feedback(self, X, U, steps: int) -> np.ndarray:
        """``(steps, 4, 12)`` LQ feedback gains ``K_0 .. K_{steps-1}`` along plan ``X (N + 1, 12)``,
        ``U (N, 4)`` of the last :meth:`solve` (its targets, terminal weight and correction).

        Backward Riccati recursion of the NLP's Gauss-Newton approximation (module docstring):
        ``S_N = J_N' P J_N``; ``K_j = (R + B_j' S B_j)^-1 B_j' S A_j``,
        ``S_j = J_j' Q J_j + A_j' S (A_j - B_j K_j)`` with ``A_j, B_j`` the Jacobians of the
        discrete (corrected) model at ``(X_j, U_j)`` and ``J_j = de/dX`` at ``X_j`` with the
        solve's (yaw-unwrapped) target row ``j``. The control of sample ``j`` after the solve is
        ``U_j - K_j (x - X_j)``. ``steps`` in ``1 .. N``.
        """
        if self._last is None:
            raise ValueError("CasadiNMPC.plan_feedback: no solve yet")
        steps = int(steps)
        if not 1 <= steps <= self.N:
            raise ValueError(f"CasadiNMPC.plan_feedback: steps must lie in 1 .. N = {self.N}, got {steps}")
        T, P, corr = self._last
        Q, R = self._Q, self._R
        JN = np.asarray(self.e_jac(X[self.N], T[self.N]))
        S = JN.T @ P @ JN
        K = [None] * self.N
        for j in range(self.N - 1, -1, -1):
            A, B = (np.asarray(a) for a in self.F_jac(X[j], U[j], *corr))
            BS = B.T @ S
            K[j] = np.linalg.solve(R + BS @ B, BS @ A)
            if j == 0:
                break
            Jj = np.asarray(self.e_jac(X[j], T[j]))
            S = Jj.T @ Q @ Jj + A.T @ S @ (A - B @ K[j])
            S = 0.5 * (S + S.T)
        return np.stack(K[:steps])

    def clip(self, u) -> np.ndarray:
        """``u (4,)`` deviation from trim clipped to the control box."""
        lo = self._lbw[self._n_xvars:self._n_xvars + self.nu]
        hi = self._ubw[self._n_xvars:self._n_xvars + self.nu]
        return np.clip(np.asarray(u, dtype=float), lo, hi)
