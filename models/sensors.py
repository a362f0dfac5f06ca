"""Sensor triads (conventions, paper eq. 2-4).

``output = diag(1 + dK) @ M @ input + B``.  M has unit diagonal and rows
exactly as written in the conventions (not normalised).  For increment logs
the same model holds for the integrals over a sample interval (B times dt).
"""
from __future__ import annotations

import numpy as np

from .params import SLICES

# (row, column, sign) of each misalignment parameter in M, in the order of
# the parameter table: alpha_z, alpha_y, beta_z, beta_x, gamma_y, gamma_x.
MISALIGNMENT_ENTRIES = ((0, 1, 1.0), (0, 2, -1.0), (1, 0, -1.0), (1, 2, 1.0), (2, 0, 1.0), (2, 1, -1.0))
MISALIGNMENT_TABLE = np.array(MISALIGNMENT_ENTRIES, dtype=np.float64)  # the same as a (6, 3) array, for numba


def misalignment_matrix(m: np.ndarray) -> np.ndarray:
    """M from the six misalignment angles (rad), ordered as in the table."""
    M = np.eye(3)
    for k, (i, j, s) in enumerate(MISALIGNMENT_ENTRIES):
        M[i, j] = s * m[k]
    return M


def triad(theta: np.ndarray, sensor: str):
    """(dK, B, M) of the ``"accel"`` or ``"gyro"`` triad from SI theta."""
    dK = theta[SLICES[f"{sensor}_scale"]]
    B = theta[SLICES[f"{sensor}_bias"]]
    M = misalignment_matrix(theta[SLICES[f"{sensor}_misalignment"]])
    return dK, B, M


def forward(theta: np.ndarray, sensor: str, x_in: np.ndarray, dt: np.ndarray | float | None = None) -> np.ndarray:
    """Sensor output of true input ``x_in`` (..., 3) in b.

    Rates (m/s^2 or rad/s) when ``dt`` is None; increments (m/s or rad over
    intervals ``dt`` s) otherwise.
    """
    dK, B, M = triad(theta, sensor)
    y = np.asarray(x_in) @ M.T * (1.0 + dK)
    if dt is None:
        return y + B
    return y + np.multiply.outer(np.asarray(dt, dtype=float), B)


def inverse(theta: np.ndarray, sensor: str, y_out: np.ndarray, dt: np.ndarray | float | None = None) -> np.ndarray:
    """Compensated input from sensor output: the exact inverse of :func:`forward`."""
    dK, B, M = triad(theta, sensor)
    y = np.asarray(y_out, dtype=float)
    y = y - (B if dt is None else np.multiply.outer(np.asarray(dt, dtype=float), B))
    return (y / (1.0 + dK)) @ np.linalg.inv(M).T


def forward_jacobian(theta: np.ndarray, sensor: str, x_in: np.ndarray) -> np.ndarray:
    """d output / d (dK, B, misalignments) for a rate input x_in (3,), shape (3, 12), SI."""
    dK, _, M = triad(theta, sensor)
    y = M @ x_in
    J = np.zeros((3, 12))
    for i in range(3):
        J[i, i] = y[i]
        J[i, 3 + i] = 1.0
    for k, (i, j, s) in enumerate(MISALIGNMENT_ENTRIES):
        J[i, 6 + k] = (1.0 + dK[i]) * s * x_in[j]
    return J
