"""The slab (conventions, paper eq. 5-7): C_s^n = Rz(-heading) Exp([dth_x0, dth_y0, dgamma0])."""
from __future__ import annotations

import numpy as np

from .params import SLICES
from .rotations import exp_so3, jac_right, rot_z


def slab_angles(theta: np.ndarray) -> np.ndarray:
    """[dth_x0, dth_y0, dgamma0] in rad."""
    return theta[SLICES["slab"]]


def C_s_n(theta: np.ndarray, heading_rad: float) -> np.ndarray:
    """Slab-to-n rotation; heading is the azimuth of the slab's y axis from north, clockwise (rad)."""
    return rot_z(-heading_rad) @ exp_so3(slab_angles(theta))


def C_s_n_left_jacobian(theta: np.ndarray, heading_rad: float) -> np.ndarray:
    """Gamma (3, 3): a change d of the slab angles turns C_s^n by Exp(Gamma d) C_s^n (in n)."""
    psi = slab_angles(theta)
    return C_s_n(theta, heading_rad) @ jac_right(psi)
