"""Attitude integration of gyro increments over a block of samples, composed exactly (the hot loop).

Used by the filter (kfcal.filter) and by the matching of positions (kfcal.sequences.matching).

Over a moving block the parameters have no process noise, so the
transition is the identity but for the attitude rows:
    phi_end = A phi_0 + G dtheta_params + w,   w ~ N(0, Q)
with A = Exp(-omega_ie^n T).  The kernel accumulates, at O(1) cost a sample, the body-frame
G (3 x 12, gyro parameters; 3 x 21 with the gyros' g-sensitivity, whose columns come from the
sums of the specific force's increments) and Q (3 x 3), which do not depend on the attitude before the move;
composing them with it (:func:`compose`) is a few 3 x 3 products.
"""
from __future__ import annotations

import numpy as np

from .jit import helper, kernel
from .rotations import exp_so3, so3_coeffs
from .params import HEXAHEDRON
from .sensors import G0, MISALIGNMENT_TABLE, g_sensitivity, inverse, triad

_coeffs = helper(so3_coeffs, cache=True, inline="always")  # the same series as models.rotations


@kernel("f8[:, :] f8 f8[::1] f8[::1] f8[:, ::1] f8[:, ::1] f8[:, ::1] f8[:, :] f8[:, ::1]", cache=True,
        fastmath=False, nogil=True)
def _kernel(dtheta, dt, dK, B, Minv, Nl, mis, dv, Sg):
    """Integrate compensated increments; return (R, Gb, Qa, Gs), all in the body frame at the block's start.

    R = C_{b,end}^{b,start}, the body's rotation over the block; with W_k = R_k J_l(th_k) (R_k the
    rotation before sample k), Gb = d(phi_end)/d(gyro scale, bias, misalignment) before the
    rotation to n (from the sums S_l = sum u_l W, V_j = sum th_j W, T = sum W), Qa = sum W Nl Nl^T W^T.
    ``dv`` (n, 3): the specific force's increments in b (m/s) when the model has the gyros'
    g-sensitivity ``Sg`` (3, 3, Sg / g0), else (0, 3); Gs (3, 9) = d(phi_end)/d(Sg_ij) (SI), from
    D_j = sum dv_j W (zeros without it).
    """
    has_g = dv.shape[0] > 0
    R = np.zeros((3, 3))
    R[0, 0] = R[1, 1] = R[2, 2] = 1.0
    S = np.zeros((9, 3))  # S[3 l + i, j] = (S_l)[i, j]: 2-d (a 3-d array costs a compile of its own)
    V = np.zeros((9, 3))
    T = np.zeros((3, 3))
    Qa = np.zeros((3, 3))
    u = np.zeros(3)
    th = np.zeros(3)
    E = np.zeros((3, 3))
    Jl = np.zeros((3, 3))
    W = np.zeros((3, 3))
    X = np.zeros((3, 3))
    Rn = np.zeros((3, 3))
    D = np.zeros((9, 3))  # D[3 j + i, :] = (D_j)[i, :]
    for k in range(dtheta.shape[0]):
        for i in range(3):
            g = 0.0
            if has_g:
                g = Sg[i, 0] * dv[k, 0] + Sg[i, 1] * dv[k, 1] + Sg[i, 2] * dv[k, 2]
            u[i] = (dtheta[k, i] - B[i] * dt - g) / (1.0 + dK[i])
        for i in range(3):
            th[i] = Minv[i, 0] * u[0] + Minv[i, 1] * u[1] + Minv[i, 2] * u[2]
        t2 = th[0] * th[0] + th[1] * th[1] + th[2] * th[2]
        a, b, c = _coeffs(t2)
        # E = Exp(th) = I + a K + b K^2 and Jl = I + b K + c K^2, with K = [th x] and K^2 = th th^T - t2 I
        for i in range(3):
            for j in range(3):
                d = 1.0 if i == j else 0.0
                kij = 0.0 if i == j else (-th[3 - i - j] if (j - i) % 3 == 1 else th[3 - i - j])
                k2ij = th[i] * th[j] - t2 * d
                E[i, j] = d + a * kij + b * k2ij
                Jl[i, j] = d + b * kij + c * k2ij
        for i in range(3):
            for j in range(3):
                W[i, j] = R[i, 0] * Jl[0, j] + R[i, 1] * Jl[1, j] + R[i, 2] * Jl[2, j]
                Rn[i, j] = R[i, 0] * E[0, j] + R[i, 1] * E[1, j] + R[i, 2] * E[2, j]
        for i in range(3):
            for j in range(3):
                R[i, j] = Rn[i, j]
                X[i, j] = W[i, 0] * Nl[0, j] + W[i, 1] * Nl[1, j] + W[i, 2] * Nl[2, j]
        for i in range(3):
            for j in range(3):
                w = W[i, j]
                T[i, j] += w
                for l in range(3):
                    S[3 * l + i, j] += u[l] * w
                    V[3 * l + i, j] += th[l] * w
                if has_g:
                    for l in range(3):
                        D[3 * l + i, j] += dv[k, l] * w
                Qa[i, j] += X[i, 0] * X[j, 0] + X[i, 1] * X[j, 1] + X[i, 2] * X[j, 2]
    # Gb[:, i] = -S_i Minv[:, i] / (1 + dK_i) (scale), Gb[:, 3+i] = -T Minv[:, i] dt / (1 + dK_i) (bias),
    # Gb[:, 6+k] = -s_k V_j Minv[:, i] (misalignment k: row i, column j, sign s_k of M)
    Gb = np.zeros((3, 12))
    for c in range(3):
        for i in range(3):
            x = 0.0
            y = 0.0
            for d in range(3):
                x += S[3 * i + c, d] * Minv[d, i]
                y += T[c, d] * Minv[d, i]
            Gb[c, i] = -x / (1.0 + dK[i])
            Gb[c, 3 + i] = -y * dt / (1.0 + dK[i])
        for k in range(6):
            i, j = int(mis[k, 0]), int(mis[k, 1])
            z = 0.0
            for d in range(3):
                z += V[3 * j + c, d] * Minv[d, i]
            Gb[c, 6 + k] = -mis[k, 2] * z
    # Gs[:, 3 i + j] = -D_j Minv[:, i] / ((1 + dK_i) g0) (Sg_ij enters as a bias of dv_j / g0 per sample);
    # g0 is folded into Sg: its columns are returned per unit of Sg / g0 and rescaled by the caller
    Gs = np.zeros((3, 9))
    if has_g:
        for c in range(3):
            for i in range(3):
                for j in range(3):
                    x = 0.0
                    for d in range(3):
                        x += D[3 * j + c, d] * Minv[d, i]
                    Gs[c, 3 * i + j] = -x / (1.0 + dK[i])
    return R, Gb, Qa, Gs


_NO_DV, _NO_SG = np.zeros((0, 3)), np.zeros((3, 3))


def move_sums(dtheta: np.ndarray, dt: float, theta: np.ndarray, gyro_psd: np.ndarray,
              dvel: np.ndarray | None = None, pset=HEXAHEDRON) -> tuple:
    """The kernel's results (R, G, Qa) over gyro increments ``dtheta`` (n, 3) rad at interval dt s,
    compensated with the SI parameters ``theta`` (gyro psd rad^2/s) of the parameter set ``pset``; G's
    columns are ``pset.move_index()`` (the gyro triad's 12, then Sg's 9 if the model has it).  A model
    with the gyros' g-sensitivity needs the
    accelerometers' increments ``dvel`` (n, 3) m/s of the same samples: compensated, they are the
    specific force it multiplies.  The results do not depend on the attitude before the move, so the
    moves of a pass about a fixed linearisation point can be computed ahead, in threads (:func:`prefetch`)."""
    dK, B, M = triad(theta, "gyro", pset.triad("gyro"))
    Minv = np.linalg.inv(M)
    Nl = Minv * (np.sqrt(np.asarray(gyro_psd) * dt) / (1.0 + dK))  # Minv diag(sigma/(1+dK))
    dv, Sg = _NO_DV, _NO_SG
    if pset.has("gyro_g_sensitivity"):
        if dvel is None or len(dvel) != len(dtheta):
            raise ValueError("a model with the gyros' g-sensitivity needs the accelerometers' increments")
        xix = pset.terms_index()
        dv = inverse(theta, "accel", np.asarray(dvel, dtype=np.float64), dt, pset.triad("accel"), xix)
        Sg = g_sensitivity(theta, xix)
    R, Gb, Qa, Gs = _kernel(np.asarray(dtheta, dtype=np.float64), float(dt), dK.copy(), B.copy(), Minv, Nl,
                            MISALIGNMENT_TABLE, dv, Sg)
    if dv.shape[0]:
        Gb = np.hstack([Gb, Gs / G0])
    return R, Gb, Qa


def gravity_increments(C_b_n: np.ndarray, g_n: np.ndarray, dt: float) -> np.ndarray:
    """The specific force's increments (n, 3) m/s in b of a unit turning about its centre through the
    attitudes ``C_b_n`` (n, 3, 3): gravity ``g_n`` (n frame, m/s^2) seen from the body over ``dt`` s each."""
    return np.einsum("kji,j->ki", C_b_n, g_n) * dt


def end_angle_noise(C0: np.ndarray, C_end: np.ndarray, angle_var: np.ndarray) -> np.ndarray:
    """The attitude noise (rad^2, in n) that the gyros' bounded angle noise (a dither residual,
    quantization: ``angle_var`` rad^2 per body axis) adds to a move whatever its length: it enters at
    the move's two ends, C_b^n = C0 at the start and C_end at the end."""
    return (C0 * angle_var) @ C0.T + (C_end * angle_var) @ C_end.T


def compose(sums: tuple, n: int, dt: float, C0: np.ndarray, omega_ie_n: np.ndarray,
            angle_var: np.ndarray | None = None):
    """(C_end, A, G, Q) of a move of n samples from :func:`move_sums`, starting at C_b^n = C0:
    A = Exp(-omega_ie^n T); L = A C0 maps the kernel's body-frame results into n at the move's end.
    ``angle_var``: the gyros' bounded angle noise, rad^2 per body axis (:func:`end_angle_noise`), if any."""
    R, Gb, Qa = sums
    A = exp_so3(-np.asarray(omega_ie_n, dtype=float) * (n * dt))
    L = A @ np.asarray(C0, dtype=float)
    C_end = L @ R
    Q = L @ Qa @ L.T
    if angle_var is not None:
        Q = Q + end_angle_noise(C0, C_end, angle_var)
    return C_end, A, L @ Gb, 0.5 * (Q + Q.T)


def propagate_block(dtheta: np.ndarray, dt: float, theta: np.ndarray, C0: np.ndarray, omega_ie_n: np.ndarray,
                    gyro_psd: np.ndarray, dvel: np.ndarray | None = None, pset=HEXAHEDRON):
    """Propagate C_b^n over gyro increments ``dtheta`` (n, 3) rad, sample interval dt s.

    theta: SI parameters used for compensation; C0: C_b^n before the block;
    gyro_psd: white-noise density of the gyro outputs per axis, rad^2/s.
    Returns (C_end, A, G, Q): C_b^n after the block; A (3, 3); G (3, 12) the
    derivative of phi_end by the gyro triad's SI parameters (scale, bias,
    misalignment), with Sg's 9 after them for a ``pset`` that has it (:func:`move_sums`); Q (3, 3) rad^2.
    """
    return compose(move_sums(dtheta, dt, theta, gyro_psd, dvel=dvel, pset=pset), dtheta.shape[0], dt, C0, omega_ie_n)


_POOL = None


def prefetch(moves: list, dt: float, theta: np.ndarray, gyro_psd: np.ndarray, dvel: np.ndarray | None = None,
             pset=HEXAHEDRON) -> dict:
    """Start :func:`move_sums` of each (i0, i1, dtheta) in ``moves`` on two threads (the kernel
    releases the GIL, so they run beside the filter's updates); ``dvel``: the whole log's accelerometer
    increments (sliced as dtheta is) for a ``pset`` with the gyros' g-sensitivity.  Returns {(i0, i1): Future}."""
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(2, thread_name_prefix="kfcal-moves")
    theta, gyro_psd = np.array(theta, dtype=float), np.array(gyro_psd, dtype=float)
    return {(i0, i1): _POOL.submit(move_sums, d, dt, theta, gyro_psd, None if dvel is None else dvel[i0:i1], pset)
            for i0, i1, d in moves}
