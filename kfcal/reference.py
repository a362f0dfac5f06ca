"""The readable reference engine: filterpy's ExtendedKalmanFilter, one predict per gyro sample.

It shares the measurement objects with the fast engine but not the
propagation: each sample builds its own 39 x 39 transition F_k and Q_k from
the per-sample model, straight from the definitions.  A test checks that
the fast engine (composed blocks, numba) matches it to 1e-9.
"""
from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from kfcal.models import params
from kfcal.models.attitude import end_angle_noise
from kfcal.models.rotations import exp_so3, jac_right
from kfcal.models.sensors import G0, MISALIGNMENT_ENTRIES, g_sensitivity, inverse, triad

from .filter import FastEngine, _nis


class ReferenceEngine(FastEngine):
    """Same state, nominal and updates as :class:`FastEngine`; filterpy does the maths."""

    composes_moves = False  # one filterpy predict a sample

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.kf = ExtendedKalmanFilter(dim_x=self.layout.N, dim_z=3)

    def propagate(self, dtheta, dt, omega_ie_n, gyro_psd, angle_var=None, dvel=None):
        kf = self.kf
        kf.x, kf.P = self.x.reshape(-1, 1).copy(), self.P.copy()
        L = self.layout
        gyro = L.move_cols  # the gyro triad's 12, then the g-sensitivity's 9 if the model has it
        dK, B, M = triad(self.theta_nom, "gyro", L.params.triad("gyro"))
        xix = L.params.terms_index()
        Sg = g_sensitivity(self.theta_nom, xix)  # / g0; zeros without the term
        has_g = L.params.has("gyro_g_sensitivity")
        dv = inverse(self.theta_nom, "accel", dvel, dt, L.params.triad("accel"), xix) if has_g else None
        Minv = np.linalg.inv(M)
        E = exp_so3(-omega_ie_n * dt)
        Ng = Minv @ np.diag(np.asarray(gyro_psd) * dt / (1.0 + dK) ** 2) @ Minv.T
        sc = L.display(gyro)
        C = self.C_nom
        F = np.eye(L.N)
        Q = np.zeros((L.N, L.N))
        terms = L.drift_terms("gyro")  # a drifting gyro bias turns the attitude as the bias does
        g = self.dcols
        if len(g) and self.t is not None:  # the drifting biases, sample by sample
            F[np.ix_(g, g)], Q[np.ix_(g, g)] = L.drift_transition(dt)
        for n, y in enumerate(dtheta):
            u = (y - B * dt - (Sg @ dv[n] if has_g else 0.0)) / (1.0 + dK)
            th = Minv @ u
            C = E @ C @ exp_so3(th)
            J = np.zeros((3, len(gyro)))  # d(compensated increment)/d(gyro parameters), SI
            for i in range(3):
                J[:, i] = -Minv[:, i] * u[i] / (1.0 + dK[i])
                J[:, 3 + i] = -Minv[:, i] * dt / (1.0 + dK[i])
                for j in range(3 if has_g else 0):  # Sg_ij: a bias of dv_j / g0 on gyro i
                    J[:, 12 + 3 * i + j] = -Minv[:, i] * dv[n, j] / (G0 * (1.0 + dK[i]))
            for k, (i, j, s) in enumerate(MISALIGNMENT_ENTRIES):
                J[:, 6 + k] = -s * Minv[:, i] * th[j]
            W = C @ jac_right(th)
            F[L.att, L.att] = E
            F[L.att, gyro] = W @ J * sc
            for axis, c in terms:
                F[L.att, c] = F[L.att, gyro[3 + axis]]
            Q[L.att, L.att] = W @ Ng @ W.T / params.ARCSEC**2
            kf.F, kf.Q = F, Q
            kf.predict()
        if angle_var is not None:
            kf.P[L.att, L.att] += end_angle_noise(self.C_nom, C, angle_var) / params.ARCSEC**2
        self.C_nom = C
        self.x, self.P = kf.x.ravel().copy(), kf.P.copy()
        if len(g) and self.t is not None:
            self.t += len(dtheta) * dt  # the drift went with the samples (the fast engine's advance finds no time left)

    def update(self, meas, gate):
        """Every measurement through its objects' h and H and filterpy (a rest's kernel is not used)."""
        H0 = meas.H(np.zeros(self.layout.N))
        h0 = meas.h(np.zeros(self.layout.N))
        y, _, S = self.innovation(meas)
        nis, parts = _nis(meas, y, S)
        if gate is not None and nis > gate:
            return nis, False, parts
        kf = self.kf
        kf.x, kf.P = self.x.reshape(-1, 1).copy(), self.P.copy()
        kf.dim_z = meas.dim
        kf.update(meas.z.reshape(-1, 1), lambda x: H0, lambda x: (h0 + H0 @ x.ravel()).reshape(-1, 1), R=meas.R)
        self.x, self.P = kf.x.ravel().copy(), 0.5 * (kf.P + kf.P.T)
        return nis, True, parts
