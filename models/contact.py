"""The attitude a position of the cube gives: C_b^n = C_s^n C_b^s (conventions "Contact")."""
from __future__ import annotations

import numpy as np

from .cube import contact_C_b_s
from .params import SLICES
from .slab import C_s_n, C_s_n_left_jacobian


def contact_attitude(face_errors: np.ndarray, psi: np.ndarray, heading_rad: float, face_on_slab: int,
                     face_on_block: int) -> np.ndarray:
    """C_b^n of the cube lying on ``face_on_slab`` against the block with ``face_on_block``; the nine
    face errors and the slab angles psi = [dth_x0, dth_y0, dgamma0] in rad, heading in rad."""
    return C_s_n(psi, heading_rad) @ contact_C_b_s(face_errors, face_on_slab, face_on_block)


def contact_attitude_jacobian(face_errors: np.ndarray, psi: np.ndarray, heading_rad: float, face_on_slab: int,
                              face_on_block: int):
    """(C_b^n, Gamma) with Gamma (3, 12): a change d of [face errors, slab angles] (rad) turns C_b^n by
    Exp(Gamma d) C_b^n (in n)."""
    C_sn = C_s_n(psi, heading_rad)
    C_bs, dC_bs = contact_C_b_s(face_errors, face_on_slab, face_on_block, with_jacobian=True)
    Gamma = np.empty((3, 12))
    M = dC_bs @ C_bs.T  # (9, 3, 3): each face error's left perturbation in s, rotated into n below (vee of each)
    Gamma[:, :9] = C_sn @ (0.5 * np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0],
                                           M[:, 1, 0] - M[:, 0, 1]]))
    Gamma[:, 9:] = C_s_n_left_jacobian(psi, heading_rad)
    return C_sn @ C_bs, Gamma


def position_attitude(theta: np.ndarray, heading_rad: float, face_on_slab: int, face_on_block: int) -> np.ndarray:
    """:func:`contact_attitude` of the paper's 36-parameter vector ``theta`` (SI)."""
    return contact_attitude(theta[SLICES["faces"]], theta[SLICES["slab"]], heading_rad, face_on_slab, face_on_block)


def position_attitude_jacobian(theta: np.ndarray, heading_rad: float, face_on_slab: int, face_on_block: int):
    """(C_b^n, Gamma) of the paper's 36-parameter ``theta``, Gamma (3, 36)."""
    C, G = contact_attitude_jacobian(theta[SLICES["faces"]], theta[SLICES["slab"]], heading_rad, face_on_slab,
                                     face_on_block)
    Gamma = np.zeros((3, theta.shape[0]))
    Gamma[:, SLICES["faces"]], Gamma[:, SLICES["slab"]] = G[:, :9], G[:, 9:]
    return C, Gamma
