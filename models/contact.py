"""The attitude a position gives: C_b^n = C_s^n C_b^s (conventions "Contact")."""
from __future__ import annotations

import numpy as np

from .cube import contact_C_b_s
from .params import FACE_SLICE, N_PARAMS, SLICES
from .slab import C_s_n, C_s_n_left_jacobian


def position_attitude(theta: np.ndarray, heading_rad: float, face_on_slab: int, face_on_block: int) -> np.ndarray:
    """C_b^n of the cube lying on ``face_on_slab`` against the block with ``face_on_block``."""
    return C_s_n(theta, heading_rad) @ contact_C_b_s(theta, face_on_slab, face_on_block)


def position_attitude_jacobian(theta: np.ndarray, heading_rad: float, face_on_slab: int, face_on_block: int):
    """(C_b^n, Gamma) with Gamma (3, 36): d theta turns C_b^n by Exp(Gamma d theta) C_b^n (in n)."""
    C_sn = C_s_n(theta, heading_rad)
    C_bs, dC_bs = contact_C_b_s(theta, face_on_slab, face_on_block, with_jacobian=True)
    Gamma = np.zeros((3, N_PARAMS))
    M = dC_bs @ C_bs.T  # (9, 3, 3): each face error's left perturbation in s, rotated into n below (vee of each)
    Gamma[:, FACE_SLICE] = C_sn @ (0.5 * np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0],
                                                   M[:, 1, 0] - M[:, 0, 1]]))
    Gamma[:, SLICES["slab"]] = C_s_n_left_jacobian(theta, heading_rad)
    return C_sn @ C_bs, Gamma
