"""UH-60-class helicopter parameters as a frozen pytree.

Units: ft, slug, s, rad (US customary, as the paper). Sources are in
``shared/reference/helicopter-model.md`` section 2 (G = J-GenHel constants,
P = the paper, D = derived).

OWNER NOTE (construction in progress): the rigid-body fields below are fixed
and other modules rely on their names; rotor, tail, airframe and servo fields
are added by the truth-model work.
"""
from __future__ import annotations

from flax import struct

G_FTPS2 = 32.174  # standard gravity, ft/s^2


@struct.dataclass
class HelicopterParams:
    """Frozen parameter set; every field is a float (pytree leaf) unless marked static.

    Rigid body (source P, the paper; inertias in slug ft^2, whole aircraft):
      mass: 16308 lb weight / g = 506.9 slug.
      Ixx, Iyy, Izz: roll, pitch, yaw moments of inertia.
      Ixz: product of inertia in the convention J = [[Ixx, 0, -Ixz], [0, Iyy, 0],
        [-Ixz, 0, Izz]], i.e. Ixz = +integral(x z dm). The paper prints -1478
        (tensor-element convention); here +1478 (helicopter-model.md, pitfall 2).
      g: gravity, ft/s^2.
    """

    mass: float = 16308.0 / G_FTPS2
    Ixx: float = 9969.0
    Iyy: float = 44493.0
    Izz: float = 44265.0
    Ixz: float = 1478.0
    g: float = G_FTPS2
