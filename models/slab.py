"""The slab (conventions, paper eq. 5-7): C_s^n = Rz(-heading) Exp([dth_x0, dth_y0, dgamma0])."""
from __future__ import annotations

import numpy as np

from .rotations import exp_so3, jac_right, rot_z


def C_s_n(psi: np.ndarray, heading_rad: float) -> np.ndarray:
    """Slab-to-n rotation of the slab angles psi = [dth_x0, dth_y0, dgamma0] (rad); heading is the
    azimuth of the slab's y axis from north, clockwise (rad)."""
    return rot_z(-heading_rad) @ exp_so3(psi)


def C_s_n_left_jacobian(psi: np.ndarray, heading_rad: float) -> np.ndarray:
    """Gamma (3, 3): a change d of the slab angles psi (rad) turns C_s^n by Exp(Gamma d) C_s^n (in n)."""
    return C_s_n(psi, heading_rad) @ jac_right(psi)
