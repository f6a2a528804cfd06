"""UH-60-class helicopter parameters as a frozen pytree.

Units: ft, slug, s, rad (US customary, as the paper). Sources are in
``shared/reference/helicopter-model.md`` section 2 (G = J-GenHel constants,
P = the paper, D = derived, S = J-SimpleHel, Gt = GenHel tables).

Positions are body-axis offsets from the CG (x forward, y right, z down), ft,
computed from the GenHel stations with CG at FS 358.0, WL 248.2, BL 0 (in):
x = (358.0 - FS)/12, z = -(WL - 248.2)/12, y = BL/12.
"""
from __future__ import annotations

import math

from mpnc_jax import pytree

G_FTPS2 = 32.174  # standard gravity, ft/s^2
_DEG = math.pi / 180.0


@pytree.dataclass
class HelicopterParams:
    """Frozen parameter set; every field is a float (pytree leaf) unless marked static.

    Rigid body (source P, the paper; inertias in slug ft^2, whole aircraft):
      mass: 16308 lb weight / g = 506.9 slug.
      Ixx, Iyy, Izz: roll, pitch, yaw moments of inertia.
      Ixz: product of inertia in the convention J = [[Ixx, 0, -Ixz], [0, Iyy, 0],
        [-Ixz, 0, Izz]], i.e. Ixz = +integral(x z dm). The paper prints -1478
        (tensor-element convention); here +1478 (helicopter-model.md, pitfall 2).
      g: gravity, ft/s^2.

    Atmosphere:
      rho0: sea-level density, slug/ft^3 (ISA; density follows altitude h = -z
        through the ISA troposphere law rho0 (1 - 6.8756e-6 h)^4.2559).

    Main rotor (G unless noted; blade-element model in ``rotor.py``):
      R: radius, ft.  Omega: rotor speed, rad/s (governed, constant).
      n_blades: blade count.  chord: blade chord, ft (rectangular).
      e_hinge: flap hinge offset, ft.  M_beta: blade first mass moment about the
        hinge, slug ft.  I_beta: blade flap inertia about the hinge, slug ft^2.
      twist: linear twist, rad per unit rbar (theta = theta0_75 + twist (rbar - 0.75)
        + theta1c cos psi + theta1s sin psi); -16 deg (D, linear fit of the GenHel
        table; the planning prototype used the same).
      lift_slope: a, 1/rad (S).  cd0, cd2: profile drag cd = cd0 + cd2 alpha^2.
      alpha_stall: soft-saturation angle of the lift curve, rad.
      root_cutout, tip_loss: radial integration limits in rbar (B = 0.97 acts as
        tip-loss factor).
      shaft_tilt: forward shaft tilt i_s, rad.  r_hub_x, r_hub_z: hub position, ft.
      inflow_eps: regularisation of the inflow velocity norms (non-dimensional).

    Tail rotor (G, S; Bailey-coefficient thrust in ``tail.py``):
      R_T (ft), Omega_T (rad/s), sigma_T, lift_slope_T (1/rad), twist_T (rad per
      unit rbar), cant_T (rad; thrust direction (0, cos cant, -sin cant)),
      tip_loss_T, cd0_T, blockage_hover (fin blockage factor in hover, ramping to
      1 with airspeed over blockage_speed, ft/s), r_tr_x/y/z (ft).

    Airframe (Gt, S; ``airframe.py``):
      f_x, f_y, f_z: fuselage equivalent flat-plate areas (drag/q), ft^2, in
        forward, side and vertical flow.  k_downwash: fraction of the main-rotor
        induced velocity (lambda0 Omega R) the fuselage sees in hover (GenHel FKZWFT).
      fus_M_alpha: fuselage pitching moment slope M/q per rad, ft^3 (positive =
        nose up with angle of attack, i.e. statically unstable).
      r_fus_x, r_fus_z: fuselage aerodynamic centre, ft.
      S_h (ft^2), a_h (1/rad), i_h (rad), eps_h (downwash factor on the
        stabilator, times lambda0 Omega R; 0 by default: the real stabilator is
        scheduled trailing-edge down at low speed, which this fixed-incidence
        surface does not model), r_stab_x/z (ft).
      S_v (ft^2), a_v (1/rad), r_fin_x/z (ft).
      surf_alpha_max: soft-saturation angle of the tail surfaces' lift, rad.
      air_eps: ft/s regularisation of airspeed norms (smooth |.|, no NaN grads).

    Servos and limits:
      tau_servo: first-order servo time constant, s ([UNVERIFIED] 0.05 s).
      limit_theta0, limit_theta1c, limit_theta1s, limit_thetaT: symmetric limits on
        the commanded blade angles, rad (the paper: 20, 20, 20, 45 deg).

    Integration (static):
      dt: sample time, s (0.097, the paper).
      n_substeps: RK4 substeps per sample (static int). 2 (h = 0.0485 s) is stable
        with the quasi-steady tail inflow: the fastest pole is the advancing flap
        mode, -10 +- 51j rad/s, |h lambda| = 2.5 inside RK4's region (the lag model's
        -120 rad/s tail-inflow pole needs >= 5). Against 10 substeps, 2 s step
        responses agree to about 1e-3 relative.
      n_psi, n_r: azimuth and radial quadrature points of the blade grid (static).
        8 x 6 reproduces the 16 x 8 trims (hover to 120 ft/s) and step responses to
        4 digits (uniform azimuth points integrate harmonics up to 7/rev exactly).
      tail_inflow_dynamic: if True, lambdaT is a first-order state with the
        Pitt-Peters-type lag (pole about -120 rad/s, needs h <= ~0.02 s); if False
        (default) lambdaT is quasi-steady (solved by a fixed number of Newton
        iterations inside the derivative) and the lambdaT state slot carries that
        quasi-steady value (written at the end of every step; its derivative is 0).
    """

    mass: float = 16308.0 / G_FTPS2
    Ixx: float = 9969.0
    Iyy: float = 44493.0
    Izz: float = 44265.0
    Ixz: float = 1478.0
    g: float = G_FTPS2

    rho0: float = 0.0023769

    # main rotor
    R: float = 26.83
    Omega: float = 27.0
    n_blades: float = 4.0
    chord: float = 1.73
    e_hinge: float = 1.25
    M_beta: float = 86.7
    I_beta: float = 1512.6
    twist: float = -16.0 * _DEG
    lift_slope: float = 5.73
    cd0: float = 0.0085
    cd2: float = 0.35
    alpha_stall: float = 14.0 * _DEG
    root_cutout: float = 0.15
    tip_loss: float = 0.97
    shaft_tilt: float = 3.0 * _DEG
    r_hub_x: float = (358.0 - 341.25) / 12.0
    r_hub_z: float = -(315.0 - 248.2) / 12.0
    inflow_eps: float = 1e-4

    # tail rotor
    R_T: float = 5.5
    Omega_T: float = 124.62
    sigma_T: float = 0.1875
    lift_slope_T: float = 5.73
    twist_T: float = -17.2 * _DEG
    cant_T: float = 20.0 * _DEG
    tip_loss_T: float = 0.92
    cd0_T: float = 0.0095
    blockage_hover: float = 0.9
    blockage_speed: float = 30.0
    r_tr_x: float = (358.0 - 732.0) / 12.0
    r_tr_y: float = -14.0 / 12.0
    r_tr_z: float = -(324.7 - 248.2) / 12.0

    # airframe
    f_x: float = 35.0
    f_y: float = 194.0
    f_z: float = 150.0
    k_downwash: float = 1.1
    fus_M_alpha: float = 19.0 / _DEG
    r_fus_x: float = (358.0 - 345.5) / 12.0
    r_fus_z: float = -(234.0 - 248.2) / 12.0
    S_h: float = 45.0
    a_h: float = 4.1
    i_h: float = 0.0
    eps_h: float = 0.0
    r_stab_x: float = (358.0 - 700.0) / 12.0
    r_stab_z: float = -(244.0 - 248.2) / 12.0
    S_v: float = 32.3
    a_v: float = 2.5
    r_fin_x: float = (358.0 - 695.0) / 12.0
    r_fin_z: float = -(273.0 - 248.2) / 12.0
    surf_alpha_max: float = 20.0 * _DEG
    air_eps: float = 0.5

    # servos and limits
    tau_servo: float = 0.05
    limit_theta0: float = 20.0 * _DEG
    limit_theta1c: float = 20.0 * _DEG
    limit_theta1s: float = 20.0 * _DEG
    limit_thetaT: float = 45.0 * _DEG

    # integration / discretisation (static)
    dt: float = pytree.field(pytree_node=False, default=0.097)
    n_substeps: int = pytree.field(pytree_node=False, default=2)
    n_psi: int = pytree.field(pytree_node=False, default=8)
    n_r: int = pytree.field(pytree_node=False, default=6)
    tail_inflow_dynamic: bool = pytree.field(pytree_node=False, default=False)
