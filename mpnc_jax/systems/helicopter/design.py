"""The SDRE design model: the paper's 6DOF rigid body in SDC form (Figure 4).

Controller vector (ARCHITECTURE.md, the paper's order)::

    x = (u, w, q, theta, v, p, phi, r, psi, x, y, z)      (12,)

body velocities u v w (ft/s), body rates p q r (rad/s), 3-2-1 Euler angles
(rad, psi unwrapped), NED position (ft, z down). Body axes x forward, y right,
z down.

Drift, precisely
----------------
:func:`drift6` is the paper's 6DOF right-hand side (method.md) evaluated with the
rotor force and moment frozen at the *level-hover balance*
``F = (0, 0, -m g)`` (body axes), ``L = M = N = 0``. Control deviations enter
through ``Gamma u``; this constant force is what makes ``x = 0`` an equilibrium
of the drift, so that an SDC factorization ``f(x) = A(x) x`` (no constant term,
as in Figure 4) exists::

    u' = -(w q - v r) - g sin(theta)
    v' = -(u r - w p) + g cos(theta) sin(phi)
    w' = -(v p - u q) + g (cos(theta) cos(phi) - 1)
    J (p', q', r')' = -(p, q, r) x J (p, q, r)          (Euler, with Ixz)
    Euler-angle kinematics, (x, y, z)' = R_nb(psi, theta, phi) (u, v, w)

with ``J = [[Ixx, 0, -Ixz], [0, Iyy, 0], [-Ixz, 0, Izz]]`` (``params.Ixz`` is
``+integral(x z dm)``, see params.py). Solving the coupled p'/r' equations gives
exactly the paper's a2..a5.

The heave term ``g (cos theta cos phi - 1)`` is second order in the angles. The
paper's Figure 4 has zeros in the (w, theta) and (w, phi) entries, i.e. it
treats the weight as balanced by thrust at every attitude. :func:`sdc_A` keeps
the exact term by default as ``A[w, theta] = g cos(phi) (cos theta - 1)/theta``,
``A[w, phi] = g (cos phi - 1)/phi`` (both vanish at level attitude); pass
``exact_heave_gravity=False`` to get Figure 4 verbatim, whose drift is then
:func:`drift6` with the same flag (w' without any gravity term). Either way
``A(x) x == drift6(x)`` holds to rounding.

The aircraft actually trims at theta ~ +4.5 deg, phi ~ -2 deg, where the trim
rotor force has body x and y components that this drift does not contain; the
controller references that trim attitude (``mpnc_jax.systems.helicopter.path``) and the
residual is left to feedback, as in the paper.

Discrete design pair and LAPACK
-------------------------------
``Phi(x) = expm(A(x) dt)``. ``jax.scipy.linalg.expm`` solves its Pade system with
an LU (LAPACK ``getrf``), which can deadlock in vmapped programs on this CPU
when two independent batched LUs are live; every exponential here goes through
``mpnc_jax.linalg.discretize`` (same Pade-13 algorithm, pure-jnp Gauss-Jordan
solve), so the design model is safe in vmapped hot paths.

Gamma
-----
See :func:`quasi_steady_input` / :func:`quasi_steady_gamma`: the truth model's
control linearization with rotor, inflow and servo states residualized, then
zero-order-hold discretized with the design ``A``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax.systems.rotations import euler321_body_to_world
from mpnc_jax.linalg.discretize import discretize, expm
from mpnc_jax.linalg.solve import gj_solve
from mpnc_jax.pytree import is_concrete
from mpnc_jax.systems.helicopter.params import HelicopterParams

__all__ = [
    "N_X", "N_TRUTH",
    "IU", "IW", "IQ", "ITHETA", "IV", "IP", "IPHI", "IR", "IPSI", "IX", "IY", "IZ",
    "TRUTH_TO_CONTROLLER", "TRUTH_FAST",
    "controller_state", "residualize", "rotation_body_to_ned", "safe_sinc", "inertia_coefficients",
    "drift6", "sdc_A", "sdc_Phi", "design_sdc",
    "quasi_steady_input", "quasi_steady_gamma",
]

#: Controller-space dimension and truth-state dimension (ARCHITECTURE.md).
N_X = 12
N_TRUTH = 26

#: Positions in the controller vector (u, w, q, theta, v, p, phi, r, psi, x, y, z).
IU, IW, IQ, ITHETA, IV, IP, IPHI, IR, IPSI, IX, IY, IZ = range(N_X)

#: ``x = s[TRUTH_TO_CONTROLLER]``: truth order is (u v w, p q r, phi theta psi,
#: x y z, rotor/inflow/servo ...), so u=0, w=2, q=4, theta=7, v=1, p=3, phi=6,
#: r=5, psi=8, x=9, y=10, z=11.
TRUTH_TO_CONTROLLER = np.array([0, 2, 4, 7, 1, 3, 6, 5, 8, 9, 10, 11], dtype=np.int64)
#: The 14 truth states outside controller space (flapping, inflow, servos), in
#: truth order; the "fast" set residualized by :func:`quasi_steady_input`.
TRUTH_FAST = np.arange(12, N_TRUTH, dtype=np.int64)

_SMALL = 1e-4  # |a| below which sin(a)/a uses its Maclaurin series


def _check_vector(name: str, x, n: int) -> jax.Array:
    x = jnp.asarray(x)
    if x.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {x.shape}")
    if is_concrete(x) and not bool(jnp.all(jnp.isfinite(x))):
        raise ValueError(f"{name}: non-finite entries in {x}")
    return x


def safe_sinc(a: jax.Array) -> jax.Array:
    """``sin(a)/a`` (1 at 0): ``jnp.sinc(a / pi)``, whose derivatives JAX defines at 0."""
    return jnp.sinc(a / jnp.pi)


def _cosm1_over(a: jax.Array) -> jax.Array:
    """``(cos(a) - 1)/a = -sin(a/2) * sinc(a/2)``: 0 at a = 0, smooth everywhere."""
    h = 0.5 * a
    return -jnp.sin(h) * safe_sinc(h)


def controller_state(s: jax.Array) -> jax.Array:
    """Controller vector ``x (12,)`` read off the truth state ``s (26,)`` (static gather)."""
    s = jnp.asarray(s)
    if s.ndim != 1 or s.shape[0] != N_TRUTH:
        raise ValueError(f"controller_state: expected shape ({N_TRUTH},), got {s.shape}")
    return s[TRUTH_TO_CONTROLLER]


#: ``R_nb (3, 3)`` of the 3-2-1 Euler angles: ``v_ned = R_nb @ v_body`` (the shared rotation).
rotation_body_to_ned = euler321_body_to_world


def inertia_coefficients(params: HelicopterParams) -> jax.Array:
    """The paper's a0..a5 (Figure 4 caption), shape (6,), 1/1 (dimensionless).

    ``q' = 2 a0 r p + a1 (r^2 - p^2)``, ``p' = 2 (a2 p q + a3 q r)``,
    ``r' = 2 (a4 p q + a5 q r)`` (torque-free part), from solving
    ``Ixx p' - Ixz r' = (Iyy - Izz) q r + Ixz p q`` and
    ``Izz r' - Ixz p' = (Ixx - Iyy) p q - Ixz q r`` for p', r'.
    """
    Ixx, Iyy, Izz, Ixz = params.Ixx, params.Iyy, params.Izz, params.Ixz
    gam2 = 2.0 * (Ixx * Izz - Ixz ** 2)
    return jnp.stack([
        (Izz - Ixx) / (2.0 * Iyy),
        Ixz / Iyy,
        Ixz * (Ixx - Iyy + Izz) / gam2,
        (Iyy * Izz - Izz ** 2 - Ixz ** 2) / gam2,
        (Ixx ** 2 - Iyy * Ixx + Ixz ** 2) / gam2,
        Ixz * (-Ixx + Iyy - Izz) / gam2,
    ])


def drift6(params: HelicopterParams, x: jax.Array, *, exact_heave_gravity: bool = True) -> jax.Array:
    """6DOF rigid-body drift ``x' (12,)`` in controller order (see module docstring).

    Rotor force frozen at the level-hover balance ``(0, 0, -m g)``, no moments.
    ``exact_heave_gravity`` (static): keep ``g (cos theta cos phi - 1)`` in w'
    (default) or drop it (the paper's Figure 4). The angular accelerations are
    computed from the inertia tensor directly (``J w' = -w x J w``, a 3x3
    solve), independently of the a0..a5 used by :func:`sdc_A`.
    """
    x = _check_vector("drift6", x, N_X)
    u, w, q, th, v, p, ph, r, ps = (x[i] for i in range(9))
    g = params.g
    sth, cth = jnp.sin(th), jnp.cos(th)
    sph, cph = jnp.sin(ph), jnp.cos(ph)

    u_d = -(w * q - v * r) - g * sth
    v_d = -(u * r - w * p) + g * cth * sph
    heave_g = g * (cth * cph - 1.0) if exact_heave_gravity else jnp.zeros_like(u)
    w_d = -(v * p - u * q) + heave_g

    J = jnp.stack([
        jnp.stack([params.Ixx, jnp.zeros_like(params.Ixx), -params.Ixz]),
        jnp.stack([jnp.zeros_like(params.Iyy), params.Iyy, jnp.zeros_like(params.Iyy)]),
        jnp.stack([-params.Ixz, jnp.zeros_like(params.Izz), params.Izz]),
    ]).astype(x.dtype)
    om = jnp.stack([p, q, r])
    p_d, q_d, r_d = gj_solve(J, -jnp.cross(om, J @ om))

    tth = sth / cth
    phi_d = p + q * sph * tth + r * cph * tth
    th_d = q * cph - r * sph
    psi_d = (q * sph + r * cph) / cth
    pos_d = rotation_body_to_ned(ps, th, ph) @ jnp.stack([u, v, w])
    return jnp.stack([u_d, w_d, q_d, th_d, v_d, p_d, phi_d, r_d, psi_d,
                      pos_d[0], pos_d[1], pos_d[2]])


def sdc_A(params: HelicopterParams, x: jax.Array, *, exact_heave_gravity: bool = True) -> jax.Array:
    """SDC matrix ``A(x) (12, 12)`` of Figure 4 with ``A(x) x == drift6(x)``.

    Coriolis terms split symmetrically (u row: -q/2 on w, -w/2 on q, r/2 on v,
    v/2 on r, ...), rigid-body rotation through a0..a5, gravity as
    ``-g sin(theta)/theta`` (u, theta) and ``g cos(theta) sin(phi)/phi`` (v, phi),
    and (default, see module docstring) the exact heave gravity terms
    ``g cos(phi)(cos theta - 1)/theta`` (w, theta), ``g (cos phi - 1)/phi``
    (w, phi). All factors are finite with finite derivatives at zero angles.
    Units: 1/s, ft/s^2 per rad, etc., matching x.
    """
    x = _check_vector("sdc_A", x, N_X)
    u, w, q, th, v, p, ph, r, ps = (x[i] for i in range(9))
    g = params.g
    a0, a1, a2, a3, a4, a5 = (c.astype(x.dtype) for c in inertia_coefficients(params))
    sth, cth = jnp.sin(th), jnp.cos(th)
    sph, cph = jnp.sin(ph), jnp.cos(ph)
    tth = sth / cth
    R = rotation_body_to_ned(ps, th, ph)

    A = jnp.zeros((N_X, N_X), dtype=x.dtype)
    # u' = -w q + v r - g sin(theta)
    A = A.at[IU, IW].set(-q / 2).at[IU, IQ].set(-w / 2)
    A = A.at[IU, ITHETA].set(-g * safe_sinc(th))
    A = A.at[IU, IV].set(r / 2).at[IU, IR].set(v / 2)
    # w' = u q - v p + g (cos theta cos phi - 1)
    A = A.at[IW, IU].set(q / 2).at[IW, IQ].set(u / 2)
    A = A.at[IW, IV].set(-p / 2).at[IW, IP].set(-v / 2)
    if exact_heave_gravity:
        A = A.at[IW, ITHETA].set(g * cph * _cosm1_over(th))
        A = A.at[IW, IPHI].set(g * _cosm1_over(ph))
    # q' = 2 a0 r p + a1 (r^2 - p^2)
    A = A.at[IQ, IP].set(a0 * r - a1 * p).at[IQ, IR].set(a0 * p + a1 * r)
    # theta' = q cos(phi) - r sin(phi)
    A = A.at[ITHETA, IQ].set(cph).at[ITHETA, IR].set(-sph)
    # v' = -u r + w p + g cos(theta) sin(phi)
    A = A.at[IV, IU].set(-r / 2).at[IV, IW].set(p / 2)
    A = A.at[IV, IP].set(w / 2).at[IV, IPHI].set(g * cth * safe_sinc(ph))
    A = A.at[IV, IR].set(-u / 2)
    # p' = 2 (a2 p q + a3 q r), r' = 2 (a4 p q + a5 q r)
    A = A.at[IP, IQ].set(a2 * p + a3 * r).at[IP, IP].set(a2 * q).at[IP, IR].set(a3 * q)
    A = A.at[IR, IQ].set(a4 * p + a5 * r).at[IR, IP].set(a4 * q).at[IR, IR].set(a5 * q)
    # Euler kinematics
    A = A.at[IPHI, IQ].set(sph * tth).at[IPHI, IP].set(1.0).at[IPHI, IR].set(cph * tth)
    A = A.at[IPSI, IQ].set(sph / cth).at[IPSI, IR].set(cph / cth)
    # Navigation: (x, y, z)' = R_nb (u, v, w)
    for row, i in ((IX, 0), (IY, 1), (IZ, 2)):
        A = A.at[row, IU].set(R[i, 0]).at[row, IV].set(R[i, 1]).at[row, IW].set(R[i, 2])
    return A


def sdc_Phi(params: HelicopterParams, x: jax.Array, dt, *, exact_heave_gravity: bool = True) -> jax.Array:
    """``Phi(x) = expm(A(x) dt) (12, 12)``; LAPACK-free expm, vmap-safe. dt in s."""
    return expm(sdc_A(params, x, exact_heave_gravity=exact_heave_gravity) * dt)


def design_sdc(params: HelicopterParams, x: jax.Array, B_r: jax.Array, dt, *,
               exact_heave_gravity: bool = True) -> tuple[jax.Array, jax.Array]:
    """Discrete SDC design pair ``(Phi(x) (12, 12), Gamma(x) (12, m))``.

    Zero-order hold of ``x' = A(x) x + B_r u`` over ``dt`` (one augmented
    exponential), ``B_r (12, m)`` the continuous quasi-steady input matrix from
    :func:`quasi_steady_input` (rad of blade angle -> controller-state rates).
    ``Phi`` equals :func:`sdc_Phi`.
    """
    B_r = jnp.asarray(B_r)
    if B_r.ndim != 2 or B_r.shape[0] != N_X:
        raise ValueError(f"design_sdc: B_r must be ({N_X}, m), got {B_r.shape}")
    return discretize(sdc_A(params, x, exact_heave_gravity=exact_heave_gravity), B_r, dt)


def _split_indices(n: int, slow_idx) -> tuple[np.ndarray, np.ndarray]:
    slow = np.asarray(slow_idx)
    if slow.ndim != 1 or not np.issubdtype(slow.dtype, np.integer):
        raise ValueError(f"slow_idx must be a 1-D array of static ints, got {slow!r}")
    if len(np.unique(slow)) != len(slow) or slow.min() < 0 or slow.max() >= n:
        raise ValueError(f"slow_idx must hold distinct indices in [0, {n}), got {slow}")
    fast = np.setdiff1d(np.arange(n), slow)
    return slow, fast


def quasi_steady_input(A_full: jax.Array, B_full: jax.Array, slow_idx) -> jax.Array:
    """Continuous input matrix of the slow states with the fast ones residualized.

    Singular perturbation (quasi-steady fast states, ``x_f' = 0``)::

        x_s' = A_ss x_s + A_sf x_f + B_s u,   0 = A_fs x_s + A_ff x_f + B_f u
        B_r  = B_s - A_sf A_ff^-1 B_f

    Args:
      A_full: (n, n) full linearization (e.g. truth model at hover trim).
      B_full: (n, m) its control matrix.
      slow_idx: static int array, the slow states in the order wanted for the
        output rows (for the helicopter ``TRUTH_TO_CONTROLLER``: the rows come
        out in controller order). The rest is fast; ``A_ff`` must be
        nonsingular (it is Hurwitz for rotor, inflow and servo states).

    Returns:
      ``B_r (len(slow_idx), m)``. Only ``B_r`` is formed: the slow dynamics
      come from the SDC ``A(x)``, not from ``A_ss - A_sf A_ff^-1 A_fs``.
    """
    A_full = jnp.asarray(A_full)
    B_full = jnp.asarray(B_full)
    n = A_full.shape[0]
    if A_full.ndim != 2 or A_full.shape != (n, n):
        raise ValueError(f"quasi_steady_input: A_full must be square, got {A_full.shape}")
    if B_full.ndim != 2 or B_full.shape[0] != n:
        raise ValueError(f"quasi_steady_input: B_full must be ({n}, m), got {B_full.shape}")
    slow, fast = _split_indices(n, slow_idx)
    return residualize(A_full, B_full, slow, fast)[1]


def residualize(A, B, slow, fast) -> tuple[jax.Array, jax.Array]:
    """Quasi-steady reduction onto the ``slow`` indices with the ``fast`` ones in equilibrium.

    ``A_r = A_ss - A_sf A_ff^-1 A_fs``, ``B_r = B_s - A_sf A_ff^-1 B_f`` (static index
    arrays; states in neither set are dropped). One pure-jnp solve (``gj_solve``).
    """
    slow, fast = np.asarray(slow), np.asarray(fast)
    A_ss, B_s = A[np.ix_(slow, slow)], B[slow]
    if fast.size == 0:
        return A_ss, B_s
    A_sf = A[np.ix_(slow, fast)]
    X = gj_solve(A[np.ix_(fast, fast)], jnp.concatenate([A[np.ix_(fast, slow)], B[fast]], axis=1))
    n = slow.size
    return A_ss - A_sf @ X[:, :n], B_s - A_sf @ X[:, n:]


def quasi_steady_gamma(A_full: jax.Array, B_full: jax.Array, slow_idx, A_design: jax.Array,
                       dt) -> jax.Array:
    """Discrete ``Gamma (len(slow_idx), m)``: ZOH of ``(A_design, B_r)`` over ``dt``.

    ``B_r`` from :func:`quasi_steady_input`; then
    ``expm([[A_design, B_r], [0, 0]] dt) = [[Phi, Gamma], [0, I]]``.

    Why this and not "perturb the one-sample map" (``Gamma_1 = d s[k+1]/du``
    of the truth step, slow rows): the truth step holds the *commanded* blade
    angle for one sample, but servos (time constants comparable to dt), flapping
    and inflow lags mean the slow states see only part of the force change
    within that first sample; ``Gamma_1`` therefore under-states the control
    power the design model applies every sample (for a first-order lag of time
    constant tau = dt in front of a double integrator, ``Gamma_1`` is 0.26
    (position row) and 0.37 (velocity row) of the quasi-steady value, 0.67 and
    0.80 at tau = 0.02 s; tests/test_design.py). Fed to the DARE, that
    smaller Gamma gives high gains; on this plant structure it produced cyclic
    limit cycles at mode transitions and ~3.5x the control effort (issue 3).
    The quasi-steady Gamma is the lag-free limit: exact as the fast time
    constants go to zero, and it tends to the same ZOH as the actuator-free
    plant (tested on a synthetic system).
    """
    A_design = jnp.asarray(A_design)
    ns = len(np.asarray(slow_idx))
    if A_design.shape != (ns, ns):
        raise ValueError(f"quasi_steady_gamma: A_design must be ({ns}, {ns}), got {A_design.shape}")
    B_r = quasi_steady_input(A_full, B_full, slow_idx)
    return discretize(A_design, B_r, dt)[1]
