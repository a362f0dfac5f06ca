"""The rest update of the fast engine in numba: accelerometer and gyro means at once, Joseph form.

The same maths as :class:`kfcal.measurements.RestMeasurement` through
:meth:`kfcal.filter.FastEngine.update` (a test checks they agree), with the
sparsity of H used: each row touches the attitude and its own triad's 12
parameters only.
"""
from __future__ import annotations

import numba
import numpy as np

from kfcal.models import params
from kfcal.models.sensors import MISALIGNMENT_TABLE



@numba.njit(cache=True, nogil=True)
def _triad_rows(H, h, r0, col0, C, theta, t0, ref, unit, mis, ppm, arcsec):
    """Rows r0..r0+2 of H and h for one triad (parameters theta[t0:t0+12]); state column col0 = its dK_x."""
    dK = theta[t0:t0 + 3]
    B = theta[t0 + 3:t0 + 6]
    M = np.eye(3)
    for k in range(6):
        M[int(mis[k, 0]), int(mis[k, 1])] = mis[k, 2] * theta[t0 + 6 + k]
    f = C.T @ ref
    y = M @ f
    # d/d phi: (1+dK) M C^T [ref x]
    Sk = np.array([[0.0, -ref[2], ref[1]], [ref[2], 0.0, -ref[0]], [-ref[1], ref[0], 0.0]])
    A = M @ (C.T @ Sk)
    for i in range(3):
        h[r0 + i] = ((1.0 + dK[i]) * y[i] + B[i]) / unit
        for j in range(3):
            H[r0 + i, j] = (1.0 + dK[i]) * A[i, j] * arcsec / unit
        H[r0 + i, col0 + i] = y[i] * ppm / unit
        H[r0 + i, col0 + 3 + i] = 1.0
    for k in range(6):
        i, j, s = int(mis[k, 0]), int(mis[k, 1]), mis[k, 2]
        H[r0 + i, col0 + 6 + k] = (1.0 + dK[i]) * s * f[j] * arcsec / unit


@numba.njit(cache=True, nogil=True)
def rest_update(x, P, C, theta, g_n, w_ie, z, Rdiag, gate, mis, ug, degh, ppm, arcsec, bias_scale):
    """In place on x, P if accepted. Returns (nis, nis_accel, nis_gyro, accepted).

    z: [accel mean / ug, gyro mean / (deg/h)]; Rdiag: their variances (same units);
    bias_scale: (accel bias unit / ug, gyro bias unit / (deg/h)) = (1, 1).
    """
    n = x.shape[0]
    H = np.zeros((6, n))
    h = np.zeros(6)
    _triad_rows(H, h, 0, 3, C, theta, 0, g_n, ug, mis, ppm, arcsec)
    _triad_rows(H, h, 3, 15, C, theta, 12, w_ie, degh, mis, ppm, arcsec)
    cols = np.array([0, 1, 2] + list(range(3, 27)))
    y = z - h - H[:, cols] @ x[cols]
    Hc = H[:, cols]
    PHt = P[:, cols] @ Hc.T  # (n, 6)
    S = Hc @ PHt[cols, :]
    for i in range(6):
        S[i, i] += Rdiag[i]
    S = 0.5 * (S + S.T)
    L = np.linalg.cholesky(S)
    v = np.linalg.solve(L, y)
    nis = v @ v
    ya, yg = y[:3], y[3:]
    nis_a = ya @ np.linalg.solve(S[:3, :3], ya)
    nis_g = yg @ np.linalg.solve(S[3:, 3:], yg)
    if nis > gate:
        return nis, nis_a, nis_g, False
    _joseph(x, P, Hc, cols, y, S, PHt)
    return nis, nis_a, nis_g, True


@numba.njit(cache=True, nogil=True)
def _joseph(x, P, Hc, cols, y, S, PHt):
    """x += K y; P = (I - K H) P (I - K H)^T + K R K^T in place, H nonzero on ``cols`` only (Hc),
    S = H P H^T + R, PHt = P H^T (R enters through S only).

    With P symmetric, H P = PHt^T and the Joseph form is exactly
    P - K PHt^T - D K^T with D = PHt - K S (zero but for round-off: the term that keeps the form
    robust), computed in one fused loop."""
    n, m = x.shape[0], y.shape[0]
    K = np.linalg.solve(S, PHt.T).T  # (n, m)
    D = PHt - K @ S
    for i in range(n):
        acc = 0.0
        for k in range(m):
            acc += K[i, k] * y[k]
        x[i] += acc
    for i in range(n):
        for j in range(i + 1):
            acc = 0.0
            for k in range(m):
                acc += K[i, k] * PHt[j, k] + D[i, k] * K[j, k] + K[j, k] * PHt[i, k] + D[j, k] * K[i, k]
            v = P[i, j] - 0.5 * acc  # the mean of (i, j) and (j, i): the result symmetric
            P[i, j] = v
            P[j, i] = v


@numba.njit(cache=True, nogil=True)
def update_with_S(x, P, Hc, cols, y, S):
    """The Joseph-form update, in place on x and P, of a measurement with innovation y, innovation
    covariance S = H P H^T + R (symmetric) and H nonzero on ``cols`` only (Hc = H[:, cols])."""
    _joseph(x, P, Hc, cols, y, S, P[:, cols] @ Hc.T)


def sparse_update(x, P, Hc, cols, y, Rdiag):
    """:func:`update_with_S` for R = diag(Rdiag); returns S."""
    Pc = np.ascontiguousarray(P[np.ix_(cols, cols)])
    S = Hc @ Pc @ Hc.T + np.diag(Rdiag)
    S = 0.5 * (S + S.T)
    update_with_S(x, P, Hc, cols, y, S)
    return S


def rest_update_args():
    """The constant arguments (misalignment table and unit factors)."""
    return MISALIGNMENT_TABLE, params.UG, params.DEG_PER_H, params.PPM, params.ARCSEC, np.ones(2)
