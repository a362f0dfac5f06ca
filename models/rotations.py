"""Rotations as small pure functions.

``C_a_b`` maps coordinates in frame a to frame b.  ``exp_so3(phi)`` is the
rotation matrix of the rotation vector ``phi`` (rad); ``log_so3`` its inverse.
"""
from __future__ import annotations

import math

import numpy as np

_SMALL = 1e-4  # below this angle (rad) the series forms are exact to 1e-17


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix: skew(a) @ b == a x b."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def vee(S: np.ndarray) -> np.ndarray:
    """Inverse of :func:`skew` (takes the antisymmetric part)."""
    return 0.5 * np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]])


SERIES_TH2 = 1e-4  # t^2 below which the series of so3_coeffs are used: their error, t^6/5040, is < 2e-16,
# where the closed forms lose eps/t^2 to cancellation


def so3_coeffs(th2: float):
    """a = sin(t)/t, b = (1-cos t)/t^2, c = (t - sin t)/t^3 for t^2 = th2 (a scalar; plain arithmetic and
    ``math``, which numba types faster than numpy's ufuncs: the kernel of kfcal.models.attitude compiles
    this same function)."""
    if th2 < SERIES_TH2:
        a = 1.0 - th2 / 6.0 + th2 * th2 / 120.0
        b = 0.5 - th2 / 24.0 + th2 * th2 / 720.0
        c = 1.0 / 6.0 - th2 / 120.0 + th2 * th2 / 5040.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
        c = (th - math.sin(th)) / (th2 * th)
    return a, b, c


I3 = np.eye(3)  # read-only: the identity where one is added (np.eye costs more than the sum)
I3.flags.writeable = False


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix of rotation vector phi (rad), Rodrigues' formula."""
    phi = np.asarray(phi, dtype=float)
    a, b, _ = so3_coeffs(float(phi @ phi))
    K = skew(phi)
    return I3 + a * K + b * (K @ K)


def log_so3(C: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of rotation matrix C; valid up to and at pi."""
    cos_t = np.clip(0.5 * (np.trace(C) - 1.0), -1.0, 1.0)
    w = vee(C)  # = sin(t) * axis
    sin_t = np.linalg.norm(w)
    t = np.arctan2(sin_t, cos_t)
    if t < _SMALL:
        return w * (1.0 + t * t / 6.0)
    if np.pi - t > 1e-6:
        return w * (t / sin_t)
    # near pi: axis from the symmetric part (C + I)/2 = axis axis^T (approx.)
    B = 0.5 * (C + I3)
    k = int(np.argmax(np.diag(B)))
    axis = B[:, k] / np.sqrt(max(B[k, k], 1e-300))
    if axis @ w < 0.0:
        axis = -axis
    return axis * t


def jac_left(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3): exp(phi + d) = exp(J_l d) exp(phi) to first order."""
    phi = np.asarray(phi, dtype=float)
    _, b, c = so3_coeffs(float(phi @ phi))
    K = skew(phi)
    return I3 + b * K + c * (K @ K)


def jac_right(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian: exp(phi + d) = exp(phi) exp(J_r d) to first order."""
    return jac_left(-np.asarray(phi, dtype=float))


def jac_left_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse of :func:`jac_left`."""
    phi = np.asarray(phi, dtype=float)
    th2 = float(phi @ phi)
    K = skew(phi)
    if th2 < _SMALL**2:
        d = 1.0 / 12.0 + th2 / 720.0
    else:
        th = np.sqrt(th2)
        d = (1.0 - th * np.sin(th) / (2.0 * (1.0 - np.cos(th)))) / th2
    return I3 - 0.5 * K + d * (K @ K)


def jac_right_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse of :func:`jac_right`."""
    return jac_left_inv(-np.asarray(phi, dtype=float))


def rot_z(angle: float) -> np.ndarray:
    """Rz(angle): turns by ``angle`` (rad) about up, counter-clockwise seen from above."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def orthonormalize(C: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (polar decomposition), to remove round-off drift."""
    U, _, Vt = np.linalg.svd(C)
    R = U @ Vt
    if np.linalg.det(R) < 0:  # pragma: no cover - only for a reflection input
        U[:, -1] = -U[:, -1]
        R = U @ Vt
    return R


def exp_so3_batch(phi: np.ndarray) -> np.ndarray:
    """exp_so3 for an (N, 3) array of rotation vectors (rad) -> (N, 3, 3)."""
    phi = np.asarray(phi, dtype=float)
    th2 = np.einsum("ij,ij->i", phi, phi)
    th = np.sqrt(th2)
    small = th < _SMALL
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0 + th2**2 / 120.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24.0 + th2**2 / 720.0, (1.0 - np.cos(safe)) / safe**2)
    K = np.zeros((len(phi), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = phi[:, 2], -phi[:, 1], phi[:, 0]
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def log_so3_batch(C: np.ndarray) -> np.ndarray:
    """log_so3 for (N, 3, 3) rotations of angle below pi - 1e-6 -> (N, 3)."""
    w = 0.5 * np.stack([C[:, 2, 1] - C[:, 1, 2], C[:, 0, 2] - C[:, 2, 0], C[:, 1, 0] - C[:, 0, 1]], axis=1)
    s = np.linalg.norm(w, axis=1)
    c = np.clip(0.5 * (np.trace(C, axis1=1, axis2=2) - 1.0), -1.0, 1.0)
    t = np.arctan2(s, c)
    small = t < _SMALL
    f = np.where(small, 1.0 + t * t / 6.0, t / np.where(small, 1.0, s))
    return w * f[:, None]
