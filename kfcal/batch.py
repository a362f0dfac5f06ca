"""The batch solver: the same measurement model by least squares (scipy).

Unknowns: the free parameters (display units) and, per position, the
placement error eps_p (arcsec; C_b^n true = Exp(eps_p) C_contact(theta)).
Residuals, whitened: the prior of each parameter, the placement prior, the
static blocks (accelerometer and gyro means, as the filter uses them) and,
between consecutive positions, the rotation the integrated gyros predict
against the one the geometry gives.  Its covariance (J^T J)^-1 at the
solution is the Cramer-Rao bound of the log under the model.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import solve_triangular
from scipy.optimize import least_squares

from kfcal.models import params
from kfcal.models.contact import position_attitude_jacobian
from kfcal.models.earth import omega_ie_n
from kfcal.models.rotations import exp_so3, jac_left, jac_left_inv, jac_right_inv, log_so3

from . import state
from .filter import PLACEMENT_FLOOR_ARCSEC
from .measurements import StaticMeasurement
from kfcal.models.attitude import compose, prefetch

ARC = params.ARCSEC


class BatchProblem:
    def __init__(self, prep, theta0, sigma0, fixed, prior_cov=None):
        self.prep, self.theta0, self.sigma0, self.fixed = prep, theta0, sigma0, fixed
        self.free = np.flatnonzero(~fixed)
        # the prior's whitening (display units): diag(1/sigma0), or L^-1 of a full prior covariance L L^T
        if prior_cov is None:
            self.prior_white = np.diag(1.0 / sigma0[self.free])
        else:
            L = np.linalg.cholesky(np.asarray(prior_cov)[np.ix_(self.free, self.free)])
            self.prior_white = solve_triangular(L, np.eye(len(self.free)), lower=True)
        self.P = len(prep.seq.positions)
        self.nf = len(self.free)
        self.n = self.nf + 3 * self.P
        site = prep.seq.site
        self.w_ie = omega_ie_n(site.latitude_rad)
        self.g_n = np.array([0.0, 0.0, site.gravity_mps2])
        self.place = max(prep.noise.placement_arcsec, PLACEMENT_FLOOR_ARCSEC)
        ev = prep.plan.events
        self.blocks = [e[1] for e in ev if e[0] == "static"]
        self.moves = [(e[1], e[2], e[3]) for e in ev if e[0] == "move"]

    def theta_of(self, u):
        th = self.theta0.copy()
        th[self.free] = params.to_si(np.zeros(params.N_PARAMS))[self.free] + u[:self.nf] * params.SCALE[self.free]
        th[self.fixed] = self.theta0[self.fixed]
        return th

    def residuals_and_jacobian(self, u):
        prep, nf, P = self.prep, self.nf, self.P
        th = self.theta_of(u)
        eps = u[nf:].reshape(P, 3)
        site = prep.seq.site
        rows_r, rows_J = [], []
        # prior on free parameters
        J = np.zeros((nf, self.n))
        J[:, :nf] = self.prior_white
        rows_r.append(self.prior_white @ params.from_si(th - self.theta0)[self.free])
        rows_J.append(J)
        # placement prior
        J = np.zeros((3 * P, self.n))
        J[np.arange(3 * P), nf + np.arange(3 * P)] = 1.0 / self.place
        rows_r.append(eps.ravel() / self.place)
        rows_J.append(J)
        # attitude of each position and d(attitude) as a left perturbation (arcsec) per unknown
        C, dC = [], []
        scale_par = params.SCALE[self.free] / ARC
        for p, (a, b) in enumerate(prep.seq.positions):
            Cc, Gamma = position_attitude_jacobian(th, site.heading_rad, a, b)
            E = exp_so3(eps[p] * ARC)
            C.append(E @ Cc)
            D = np.zeros((3, self.n))
            D[:, :nf] = E @ Gamma[:, self.free] * scale_par
            D[:, nf + 3 * p:nf + 3 * p + 3] = jac_left(eps[p] * ARC)
            dC.append(D)
        # static blocks
        dt = prep.log.dt
        for blk in self.blocks:
            T = blk.n * dt
            for sensor, ref, z, psd in (("accel", self.g_n, blk.accel_mean, prep.noise.accel_psd),
                                        ("gyro", self.w_ie, blk.gyro_mean, prep.noise.gyro_psd)):
                m = StaticMeasurement(sensor, ref, C[blk.position], th, z, np.diag(psd / T))
                x0 = np.zeros(state.N)
                w = 1.0 / np.sqrt(np.diag(m.R))
                H = m.H(x0)
                Jb = H[:, state.ATT] @ dC[blk.position]
                Jb[:, :nf] += H[:, state.PAR][:, self.free]
                rows_r.append((m.h(x0) - m.z) * w)
                rows_J.append(Jb * w[:, None])
        # moves: integrated gyro against the geometry
        scale_g = params.SCALE[params.GYRO_TRIAD] / ARC
        col_of = {int(j): k for k, j in enumerate(self.free)}
        ahead = prefetch([(i0, i1, prep.log.dtheta[i0:i1]) for i0, i1, _ in self.moves], dt, th,
                         prep.noise.gyro_psd)
        for i0, i1, p in self.moves:
            C_end, A, G, Q = compose(ahead[i0, i1].result(), i1 - i0, dt, C[p - 1], self.w_ie)
            r = log_so3(C[p] @ C_end.T) / ARC
            Jm = jac_left_inv(r * ARC) @ dC[p] - jac_right_inv(r * ARC) @ (A @ dC[p - 1])
            Gs = G * scale_g
            for k, j in enumerate(range(params.GYRO_TRIAD.start, params.GYRO_TRIAD.stop)):
                if j in col_of:
                    Jm[:, col_of[j]] -= jac_right_inv(r * ARC) @ Gs[:, k]
            L = np.linalg.cholesky(np.linalg.inv(Q / ARC**2))  # whitening: L^T r
            rows_r.append(L.T @ r)
            rows_J.append(L.T @ Jm)
        return np.concatenate(rows_r), np.vstack(rows_J)


def solve_batch(prep, theta0, sigma0, fixed, u0_theta=None, prior_cov=None):
    """Least-squares solution. Returns (theta SI, covariance display (36x36), info dict).

    ``prior_cov``: the parameters' prior covariance (display units) where it is not diagonal."""
    prob = BatchProblem(prep, theta0, sigma0, fixed, prior_cov)
    cache = {}

    def both(u):
        key = u.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = prob.residuals_and_jacobian(u)
        return cache[key]

    u0 = np.zeros(prob.n)
    if u0_theta is not None:
        u0[:prob.nf] = params.from_si(u0_theta)[prob.free]
    sol = least_squares(lambda u: both(u)[0], u0, jac=lambda u: both(u)[1], method="lm", xtol=1e-15, ftol=1e-15,
                        gtol=1e-15, max_nfev=200)
    r, J = both(sol.x)
    cov_u = np.linalg.inv(J.T @ J)
    cov = np.zeros((params.N_PARAMS, params.N_PARAMS))
    cov[np.ix_(prob.free, prob.free)] = cov_u[:prob.nf, :prob.nf]
    info = {"cost": float(r @ r), "residuals": int(len(r)), "unknowns": int(prob.n), "nfev": int(sol.nfev),
            "status": int(sol.status)}
    return prob.theta_of(sol.x), cov, info
