"""The fast engine's updates in numba: the rest update (accelerometer and gyro means at once) and the
general sparse update, both in Joseph form.

The same maths as :class:`kfcal.measurements.RestMeasurement` through
:meth:`kfcal.filter.FastEngine.update` (a test checks they agree), with the
sparsity of H used: each row touches the attitude and its own triad's 12
parameters only.

Written as plain loops, with a small Cholesky factorisation of S instead of
np.linalg and no array expressions: numba compiles such code in a fraction
of the time np.linalg and slicing cost it (together about 10 s on a first
run), and it runs as fast for these sizes (m <= 6 rows).
"""
from __future__ import annotations

import numpy as np
from numpy.linalg import LinAlgError

from kfcal.models import params
from kfcal.models.jit import helper, kernel
from kfcal.models.sensors import G0, MISALIGNMENT_TABLE, g_sensitivity_rows, quadratic_rows, triad_rows

# the triad model and its extra terms (kfcal.models.sensors), inlined
_triad = helper(triad_rows, cache=True, inline="always")
_quadratic = helper(quadratic_rows, cache=True, inline="always")
_g_sensitivity = helper(g_sensitivity_rows, cache=True, inline="always")

REST_PARTS = np.array([[0, 6], [0, 3], [3, 3]])  # (first row, rows) of a rest's update, its accel and gyro means


@kernel("f8[::1] f8[:, ::1] f8[::1] f8[:, ::1] f8[:, ::1] f8 i8[:, ::1]", cache=True, nogil=True)
def kalman_update(x, P, y, S, PHt, gate, parts):
    """The Joseph-form update of x, P (in place) by a measurement of innovation y (m), innovation
    covariance S = H P H^T + R (m, m, symmetric) and PHt = P H^T (n, m), unless its NIS exceeds ``gate``.
    Returns (NIS, accepted, the NIS of each part (first row, rows) in ``parts``), parts[0] the whole (0, m).

    K = PHt S^-1 through the Cholesky factor of S; with P symmetric, H P = PHt^T and the Joseph form
    (I - K H) P (I - K H)^T + K R K^T is exactly P - K PHt^T - D K^T with D = PHt - K S (zero but for
    round-off: the term that keeps the form robust), computed in one fused loop."""
    n, m = x.shape[0], y.shape[0]
    L = np.zeros((m, m))
    v = np.zeros(m)
    part_nis = np.zeros(parts.shape[0])
    for p in range(parts.shape[0] - 1, -1, -1):  # the whole last: L is its factor
        r0, mp = parts[p, 0], parts[p, 1]
        acc = 0.0
        for j in range(mp):  # L[:mp, :mp]: the Cholesky factor of S[r0:r0+mp, r0:r0+mp]; v = L^-1 y[r0:r0+mp]
            d = S[r0 + j, r0 + j]
            for k in range(j):
                d -= L[j, k] * L[j, k]
            if not d > 0.0:
                raise LinAlgError("the innovation covariance is not positive definite")
            d = np.sqrt(d)
            L[j, j] = d
            for i in range(j + 1, mp):
                s = S[r0 + i, r0 + j]
                for k in range(j):
                    s -= L[i, k] * L[j, k]
                L[i, j] = s / d
            s = y[r0 + j]
            for k in range(j):
                s -= L[j, k] * v[k]
            v[j] = s / d
            acc += v[j] * v[j]
        part_nis[p] = acc
    nis = part_nis[0]
    if nis > gate:
        return nis, False, part_nis
    K = np.zeros((n, m))
    for i in range(n):  # row i of K: L^-T L^-1 PHt[i]
        for r in range(m):
            s = PHt[i, r]
            for k in range(r):
                s -= L[r, k] * v[k]
            v[r] = s / L[r, r]
        for r in range(m - 1, -1, -1):
            s = v[r]
            for k in range(r + 1, m):
                s -= L[k, r] * K[i, k]
            K[i, r] = s / L[r, r]
    D = np.zeros((n, m))
    for i in range(n):
        acc = 0.0
        for k in range(m):
            acc += K[i, k] * y[k]
            d = PHt[i, k]
            for r in range(m):
                d -= K[i, r] * S[r, k]
            D[i, k] = d
        x[i] += acc
    for i in range(n):
        for j in range(i + 1):
            acc = 0.0
            for k in range(m):
                acc += K[i, k] * PHt[j, k] + D[i, k] * K[j, k] + K[j, k] * PHt[i, k] + D[j, k] * K[i, k]
            v_ij = P[i, j] - 0.5 * acc  # the mean of (i, j) and (j, i): the result symmetric
            P[i, j] = v_ij
            P[j, i] = v_ij
    return nis, True, part_nis


@kernel("f8[::1] f8[:, ::1] f8[:, ::1] f8[::1] f8[::1] f8[::1] f8[::1] f8[::1] f8 f8[:, ::1] f8 f8 f8 i8[:, ::1] "
        "i8[:, ::1] i8[::1] i8[::1] f8[::1] i8[::1]", cache=True, nogil=True)
def rest_update(x, P, C, theta, g_n, w_ie, z, Rdiag, gate, mis, ug, degh, arcsec, parts, tix, xix, cols, colscale,
                drows):
    """In place on x, P if accepted. Returns (nis, nis_accel, nis_gyro, accepted).

    z: [accel mean / ug, gyro mean / (deg/h)]; Rdiag: their variances (same units); C = C_b^n;
    g_n, w_ie: gravity and Earth rate (n frame); parts: REST_PARTS; the layout (:func:`rest_update_args`):
    tix (2, 12) the accelerometer and gyro triads' theta indices, xix (12,) the extra terms' (K2, Sg; -1
    where the model has none), cols the state columns a rest's H touches (the attitude's 3, the two
    triads' 12, the extra terms the model has, in xix's order, then drift states that add to one row's
    output), colscale their SI per state unit, drows the row (0..5) of each drift column.
    """
    nc = cols.shape[0]
    H = np.zeros((6, nc))  # H on the columns ``cols`` of the state: attitude, accel triad, gyro triad, ...
    h = np.zeros(6)
    f = np.zeros(3)
    A = np.zeros((3, 3))
    fa = np.zeros(3)  # the specific force in b and its d / d phi: the gyros' g-sensitivity sees them
    Aa = np.zeros((3, 3))
    M = np.zeros((3, 3))
    yt = np.zeros(3)
    J = np.zeros((3, 12))
    fac = np.ones(3)
    q2 = np.zeros(3)
    Sg = np.zeros((3, 3))
    for tr in range(2):  # the rows of a triad's mean output at rest, ref (n frame) seen through C
        r0 = 3 * tr
        ref, unit = (g_n, w_ie)[tr], (ug, degh)[tr]
        for i in range(3):  # f = C^T ref (body frame); A = C^T [ref x] = d f / d phi
            f[i] = C[0, i] * ref[0] + C[1, i] * ref[1] + C[2, i] * ref[2]
            A[i, 0] = C[1, i] * ref[2] - C[2, i] * ref[1]
            A[i, 1] = C[2, i] * ref[0] - C[0, i] * ref[2]
            A[i, 2] = C[0, i] * ref[1] - C[1, i] * ref[0]
        _triad(theta, tix[tr], mis, f, M, yt, J)
        if tr == 0:
            _quadratic(theta, xix, tix[0], yt, fac, q2)
            for i in range(3):
                fa[i] = f[i]
                for j in range(3):
                    Aa[i, j] = A[i, j]
        else:
            for i in range(3):
                fac[i] = 1.0
            _g_sensitivity(theta, xix, fa, yt, Sg)
        for i in range(3):
            s = 1.0 + theta[tix[tr, i]]  # 1 + dK_i
            h[r0 + i] = yt[i] / unit
            for j in range(3):  # d/d phi: (1+dK) M C^T [ref x], through K2's factor; the gyros' + Sg d f / d phi
                d = fac[i] * s * (M[i, 0] * A[0, j] + M[i, 1] * A[1, j] + M[i, 2] * A[2, j])
                if tr == 1:
                    d += Sg[i, 0] * Aa[0, j] + Sg[i, 1] * Aa[1, j] + Sg[i, 2] * Aa[2, j]
                H[r0 + i, j] = d * arcsec / unit
            for k in range(12):
                c = 3 + 12 * tr + k
                H[r0 + i, c] = J[i, k] * (1.0 if 3 <= k < 6 else fac[i]) * colscale[c] / unit
    c = 27
    for k in range(12):  # the extra terms' columns: K2_i on accel row i, Sg_ij on gyro row i
        if xix[k] >= 0:
            if k < 3:
                H[k, c] = q2[k] * colscale[c] / ug
            else:
                H[3 + (k - 3) // 3, c] = fa[(k - 3) % 3] / G0 * colscale[c] / degh
            c += 1
    for k in range(drows.shape[0]):  # a drifting bias adds to its channel's output
        r = drows[k]
        H[r, c + k] = colscale[c + k] / (ug if r < 3 else degh)
    y = np.zeros(6)
    for r in range(6):
        acc = z[r] - h[r]
        for k in range(nc):
            acc -= H[r, k] * x[cols[k]]
        y[r] = acc
    n = x.shape[0]
    PHt = np.zeros((n, 6))
    for i in range(n):
        for r in range(6):
            acc = 0.0
            for k in range(nc):
                acc += P[i, cols[k]] * H[r, k]
            PHt[i, r] = acc
    S = np.zeros((6, 6))
    for r in range(6):  # S symmetric: its lower triangle computed, copied up
        for c in range(r + 1):
            acc = 0.0
            for k in range(nc):
                acc += H[r, k] * PHt[cols[k], c]
            S[r, c] = acc
            S[c, r] = acc
        S[r, r] += Rdiag[r]
    nis, ok, part_nis = kalman_update(x, P, y, S, PHt, gate, parts)
    return nis, part_nis[1], part_nis[2], ok


def update_with_S(x, P, Hc, cols, y, S):
    """The Joseph-form update, in place on x and P, of a measurement with innovation y, innovation
    covariance S = H P H^T + R (symmetric) and H nonzero on ``cols`` only (Hc = H[:, cols])."""
    kalman_update(x, P, y, S, P[:, cols] @ Hc.T, np.inf, np.array([[0, y.shape[0]]]))


def sparse_update(x, P, Hc, cols, y, Rdiag):
    """:func:`update_with_S` for R = diag(Rdiag); returns S."""
    Pc = np.ascontiguousarray(P[np.ix_(cols, cols)])
    S = Hc @ Pc @ Hc.T + np.diag(Rdiag)
    S = 0.5 * (S + S.T)
    update_with_S(x, P, Hc, cols, y, S)
    return S


_ARGS: dict = {}  # layout -> its rest_update_args


def rest_update_args(layout):
    """The constant arguments of :func:`rest_update` for a state ``layout`` (:class:`kfcal.layout.Layout`):
    the misalignment table, the unit factors, the parts and the layout's columns."""
    hit = _ARGS.get(layout)
    if hit is None:
        hit = _ARGS[layout] = _rest_update_args(layout)
    return hit


def _rest_update_args(layout):
    ps = layout.params
    tix = np.ascontiguousarray(np.stack([ps.triad("accel"), ps.triad("gyro")]), dtype=np.int64)
    cols = layout.rest_cols
    return (MISALIGNMENT_TABLE, params.UG, params.DEG_PER_H, params.ARCSEC, REST_PARTS, tix,
            np.ascontiguousarray(ps.terms_index()), cols,
            np.ascontiguousarray(layout.scale[cols]), layout.drift_rows)
