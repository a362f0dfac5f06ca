"""Sensor triads (conventions, paper eq. 2-4, and "More error terms").

``output = diag(1 + dK) @ M @ input + B``.  M has unit diagonal and rows
exactly as written in the conventions (not normalised).  For increment logs
the same model holds for the integrals over a sample interval (B times dt).

The extra terms, where the model has them (``xix``: :meth:`kfcal.models.params.ParameterSet.terms_index`,
-1 for a term it has not): accelerometer i's output gains K2_i (u_i / g0)^2, u_i = (diag(1 + dK) M f)_i;
gyro i's gains sum_j Sg_ij f_j / g0, f the specific force in b (m/s^2).  K2 and Sg are in SI (m/s^2 and
rad/s, per g^2 and per g).
"""
from __future__ import annotations

import numpy as np

from .earth import G0_STANDARD
from .params import HEXAHEDRON

G0 = G0_STANDARD  # the g of the extra terms' units (conventions: g0 = 9.80665)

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


def quadratic_rows(theta, xix, tix, y, fac, q2):
    """The accelerometers' quadratic term, in place on the output ``y`` (3,) of :func:`triad_rows` for the
    accelerometer triad (``tix`` its indices): y_i += K2_i q_i^2 with q_i = u_i / g0; ``fac`` (3,) gets
    d y_i / d u_i = 1 + 2 K2_i u_i / g0^2 (the factor of the scale, misalignment and attitude
    derivatives), ``q2`` (3,) d y_i / d K2_i = q_i^2.  Axes without the term: fac 1, q2 0."""
    for i in range(3):
        fac[i] = 1.0
        q2[i] = 0.0
        if xix[i] >= 0:
            u = y[i] - theta[tix[3 + i]]
            k2 = theta[xix[i]]
            q2[i] = (u / G0) * (u / G0)
            y[i] += k2 * q2[i]
            fac[i] = 1.0 + 2.0 * k2 * u / (G0 * G0)


def g_sensitivity_rows(theta, xix, f, y, Sg):
    """The gyros' g-sensitivity, in place on the gyro output ``y`` (3,): y_i += sum_j Sg_ij f_j / g0 for
    the specific force ``f`` (3,) in b, m/s^2; ``Sg`` (3, 3) gets Sg / g0 (zeros where the model has no
    term), so that d y / d f = Sg and d y_i / d Sg_ij = f_j / g0."""
    for i in range(3):
        for j in range(3):
            k = xix[3 + 3 * i + j]
            Sg[i, j] = theta[k] / G0 if k >= 0 else 0.0
            y[i] += Sg[i, j] * f[j]


def g_sensitivity(theta: np.ndarray, xix: np.ndarray) -> np.ndarray:
    """Sg / g0 (3, 3), rad/s per m/s^2, from SI theta (zeros without the term)."""
    Sg = np.empty((3, 3))
    g_sensitivity_rows(np.asarray(theta, dtype=float), xix, np.zeros(3), np.zeros(3), Sg)
    return Sg


def quadratic(theta: np.ndarray, xix: np.ndarray) -> np.ndarray:
    """K2 (3,), m/s^2 per g^2, from SI theta (zeros without the term)."""
    return np.array([theta[k] if k >= 0 else 0.0 for k in xix[:3]])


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


def _per_interval(dt, n_dims: int):
    return 1.0 if dt is None else np.asarray(dt, dtype=float).reshape(np.shape(dt) + (1,) * (n_dims - np.ndim(dt)))


def forward(theta: np.ndarray, sensor: str, x_in: np.ndarray, dt: np.ndarray | float | None = None,
            tix: np.ndarray | None = None, xix: np.ndarray | None = None, f_in: np.ndarray | None = None) -> np.ndarray:
    """Sensor output of true input ``x_in`` (..., 3) in b.

    Rates (m/s^2 or rad/s) when ``dt`` is None; increments (m/s or rad over
    intervals ``dt`` s) otherwise.  ``xix``: the model's extra terms (module doc; none if None); the
    gyros' g-sensitivity needs the specific force ``f_in`` (..., 3) in b, as ``x_in`` (rates or increments).
    """
    dK, B, M = triad(theta, sensor, tix)
    y = np.asarray(x_in) @ M.T * (1.0 + dK)
    if xix is not None and sensor == "accel":  # K2 u^2 on rates; on increments u dt^-1 squared, times dt
        w = _per_interval(dt, y.ndim)
        y = y + quadratic(theta, xix) * (y / w / G0) ** 2 * w
    if xix is not None and sensor == "gyro" and (xix[3:] >= 0).any():
        if f_in is None:
            raise ValueError("the gyros' g-sensitivity needs the specific force f_in")
        y = y + np.asarray(f_in) @ g_sensitivity(theta, xix).T
    if dt is None:
        return y + B
    return y + np.multiply.outer(np.asarray(dt, dtype=float), B)


def inverse(theta: np.ndarray, sensor: str, y_out: np.ndarray, dt: np.ndarray | float | None = None,
            tix: np.ndarray | None = None, xix: np.ndarray | None = None, f_in: np.ndarray | None = None) -> np.ndarray:
    """Compensated input from sensor output: the exact inverse of :func:`forward` (the same ``xix``; the
    gyros' g-sensitivity takes the specific force ``f_in`` in b, e.g. the compensated accelerometers)."""
    dK, B, M = triad(theta, sensor, tix)
    y = np.asarray(y_out, dtype=float)
    y = y - (B if dt is None else np.multiply.outer(np.asarray(dt, dtype=float), B))
    if xix is not None and sensor == "accel":  # u + a u^2 = y, a = K2 / g0^2 (per interval): the stable root
        w = _per_interval(dt, y.ndim)
        a = quadratic(theta, xix) / G0**2 / w
        y = 2.0 * y / (1.0 + np.sqrt(1.0 + 4.0 * a * y))
    if xix is not None and sensor == "gyro" and (xix[3:] >= 0).any():
        if f_in is None:
            raise ValueError("the gyros' g-sensitivity needs the specific force f_in")
        y = y - np.asarray(f_in) @ g_sensitivity(theta, xix).T
    return (y / (1.0 + dK)) @ np.linalg.inv(M).T


def forward_jacobian(theta: np.ndarray, sensor: str, x_in: np.ndarray, tix: np.ndarray | None = None) -> np.ndarray:
    """d output / d (dK, B, misalignments) for a rate input x_in (3,), shape (3, 12), SI."""
    tix = triad_index(sensor) if tix is None else tix
    M, y, J = np.empty((3, 3)), np.empty(3), np.empty((3, 12))
    triad_rows(np.asarray(theta, dtype=float), tix, MISALIGNMENT_TABLE, np.asarray(x_in, dtype=float), M, y, J)
    return J
