"""Sensor triads (conventions, paper eq. 2-4).

``output = diag(1 + dK) @ M @ input + B``.  M has unit diagonal and rows
exactly as written in the conventions (not normalised).  For increment logs
the same model holds for the integrals over a sample interval (B times dt).
"""
from __future__ import annotations

import numpy as np

from .params import HEXAHEDRON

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


def triad_rows(theta, tix, mis, f, M, y, J):
    """The triad model, once: a triad's output and its Jacobian for the input ``f`` (3,) in b.

    ``theta``: SI parameters; ``tix`` (12,): the theta indices of the triad's scale factors, biases
    and misalignments, in that order (:meth:`kfcal.models.params.ParameterSet.triad`); ``mis``:
    :data:`MISALIGNMENT_TABLE`.  Fills, in place: M (3, 3), the misalignment matrix; y (3,), the output
    diag(1 + dK) M f + B; J (3, 12), d y / d (the 12 parameters), SI.  Plain loops, so that the numba
    kernels (through ``kfcal.models.jit.helper``) and the measurement objects run the same code; the indices are
    arguments, never globals, so that no compiled kernel can disagree with the layout.
    """
    for i in range(3):
        for j in range(3):
            M[i, j] = 1.0 if i == j else 0.0
    for k in range(6):
        M[int(mis[k, 0]), int(mis[k, 1])] = mis[k, 2] * theta[tix[6 + k]]
    for i in range(3):
        s = 1.0 + theta[tix[i]]  # 1 + dK_i
        yi = M[i, 0] * f[0] + M[i, 1] * f[1] + M[i, 2] * f[2]
        y[i] = s * yi + theta[tix[3 + i]]
        for k in range(12):
            J[i, k] = 0.0
        J[i, i] = yi
        J[i, 3 + i] = 1.0
    for k in range(6):
        i, j = int(mis[k, 0]), int(mis[k, 1])
        J[i, 6 + k] = (1.0 + theta[tix[i]]) * mis[k, 2] * f[j]


def triad_index(sensor: str, pset=HEXAHEDRON) -> np.ndarray:
    """The 12 theta indices of a triad in the parameter set ``pset`` (default: the paper's model)."""
    return pset.triad(sensor)


def triad(theta: np.ndarray, sensor: str, tix: np.ndarray | None = None):
    """(dK, B, M) of the ``"accel"`` or ``"gyro"`` triad from SI theta; ``tix``: its 12 theta indices
    (:func:`triad_index`; default: the paper's model)."""
    tix = triad_index(sensor) if tix is None else tix
    dK = theta[tix[:3]]
    B = theta[tix[3:6]]
    M = misalignment_matrix(theta[tix[6:]])
    return dK, B, M


def forward(theta: np.ndarray, sensor: str, x_in: np.ndarray, dt: np.ndarray | float | None = None,
            tix: np.ndarray | None = None) -> np.ndarray:
    """Sensor output of true input ``x_in`` (..., 3) in b.

    Rates (m/s^2 or rad/s) when ``dt`` is None; increments (m/s or rad over
    intervals ``dt`` s) otherwise.
    """
    dK, B, M = triad(theta, sensor, tix)
    y = np.asarray(x_in) @ M.T * (1.0 + dK)
    if dt is None:
        return y + B
    return y + np.multiply.outer(np.asarray(dt, dtype=float), B)


def inverse(theta: np.ndarray, sensor: str, y_out: np.ndarray, dt: np.ndarray | float | None = None,
            tix: np.ndarray | None = None) -> np.ndarray:
    """Compensated input from sensor output: the exact inverse of :func:`forward`."""
    dK, B, M = triad(theta, sensor, tix)
    y = np.asarray(y_out, dtype=float)
    y = y - (B if dt is None else np.multiply.outer(np.asarray(dt, dtype=float), B))
    return (y / (1.0 + dK)) @ np.linalg.inv(M).T


def forward_jacobian(theta: np.ndarray, sensor: str, x_in: np.ndarray, tix: np.ndarray | None = None) -> np.ndarray:
    """d output / d (dK, B, misalignments) for a rate input x_in (3,), shape (3, 12), SI."""
    tix = triad_index(sensor) if tix is None else tix
    M, y, J = np.empty((3, 3)), np.empty(3), np.empty((3, 12))
    triad_rows(np.asarray(theta, dtype=float), tix, MISALIGNMENT_TABLE, np.asarray(x_in, dtype=float), M, y, J)
    return J
