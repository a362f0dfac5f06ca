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

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from kfcal.models import params
from kfcal.models.earth import omega_ie_n
from kfcal.models.rotations import exp_so3, jac_left, jac_left_inv, jac_right_inv, log_so3

from .events import Move, RestBlock
from .filter import PLACEMENT_FLOOR_ARCSEC
from .measurements import StaticMeasurement
from .plan import merge_rests
from kfcal.models.attitude import compose, move_sums, prefetch

ARC = params.ARCSEC


class BatchProblem:
    """``outliers`` (:class:`kfcal.filter.Outliers`): the filter's decisions, taken here too: its rest
    blocks are left out, and a position whose contact is an outlier has no placement prior (its
    attitude is then free, as the filter's is without that contact).  ``prior_cov``: the parameters'
    prior covariance (display units) where it is not diagonal."""

    def __init__(self, prep, theta0, sigma0, fixed, outliers=None, prior_cov=None, theta_nom=None):
        """``theta_nom`` (SI): where the attitudes of positions that the fixture does not tie (no fixture:
        every rest but the first) are first carried by the gyros, as the filter's nominal (default
        ``theta0``); their placement unknowns are free."""
        self.prep, self.theta0, self.sigma0, self.fixed = prep, theta0, sigma0, fixed
        self.theta_nom = theta0 if theta_nom is None else np.asarray(theta_nom, dtype=float)
        self.layout = prep.layout
        self.fixture = prep.seq.fixture(self.layout.params)
        self.free = np.flatnonzero(~fixed)
        # the prior's whitening (display units): diag(1/sigma0), or L^-1 of a full prior covariance L L^T
        if prior_cov is None:
            self.prior_white = np.diag(1.0 / sigma0[self.free])
        else:
            L = np.linalg.cholesky(np.asarray(prior_cov)[np.ix_(self.free, self.free)])
            self.prior_white = np.linalg.inv(L)  # L^-1 (lower triangular, 36 x 36 at most)
        self.P = len(prep.seq.positions)
        self.nf = len(self.free)
        self.n = self.nf + 3 * self.P
        site = prep.seq.site
        self.w_ie = omega_ie_n(site.latitude_rad)
        self.g_n = np.array([0.0, 0.0, site.gravity_mps2])
        self.place = max(prep.noise.placement_arcsec, PLACEMENT_FLOOR_ARCSEC)
        ev = prep.plan.events
        rejected = outliers.blocks if outliers is not None else set()
        # each position's rest as one block, as the filter's final passes take it: the same information
        # for white noise, and the right one for a bounded (quantization, dither) part, which enters a
        # rest at its two ends, not at every block's
        self.blocks = [e for e in merge_rests(ev, rejected) if isinstance(e, RestBlock)]
        fx = self.fixture
        self.tied = np.array([p == 0 or fx.ties(q) for p, q in enumerate(fx.positions)], bool)  # the first: its anchor
        self.placed = self.tied.copy()  # positions whose placement prior holds
        if outliers is not None:
            self.placed[list(outliers.contacts)] = False
        self.place_sigma = np.array([fx.contact_sigma_arcsec(self.place) for _ in fx.positions])  # (P, 3) arcsec
        self.moves = [(e.i0, e.i1, e.position) for e in ev if isinstance(e, Move)]
        self._carried = None  # the untied positions' nominal attitudes (carried_attitudes)

    def carried_attitudes(self) -> dict:
        """C_b^n of each position the fixture does not tie, carried by the gyros (at theta_nom) from the one
        before it, as the filter propagates: the nominal its free placement unknown perturbs."""
        if self._carried is None:
            dt, th, out = self.prep.log.dt, self.theta_nom, {}
            gyro = self.layout.params.triad("gyro")
            for i0, i1, p in self.moves:
                if self.tied[p]:
                    continue
                C0 = out.get(p - 1)
                if C0 is None:
                    C0 = self.fixture.attitude(th, self.fixture.positions[p - 1])
                sums = move_sums(self.prep.log.dtheta[i0:i1], dt, th, self.prep.noise.move_psd, gyro)
                out[p] = compose(sums, i1 - i0, dt, C0, self.w_ie)[0]
            self._carried = out
        return self._carried

    def theta_of(self, u):
        th = self.theta0.copy()
        th[self.free] = u[:self.nf] * self.layout.params.scale[self.free]
        th[self.fixed] = self.theta0[self.fixed]
        return th

    def groups(self) -> list:
        """The residual rows that belong together, for the outlier tests: ("rest", block, rows) for each
        rest block's 6 rows and ("contact", position, rows) for each placement prior's 3 rows."""
        out, i = [], self.nf
        for p in np.flatnonzero(self.placed):
            out.append(("contact", int(p), slice(i, i + 3)))
            i += 3
        for blk in self.blocks:
            out.append(("rest", blk, slice(i, i + 6)))
            i += 6
        return out

    def residuals_by_kind(self, r: np.ndarray) -> dict:
        """The whitened residuals at the solution as mean squares per 3-vector, like the filter's mean
        NIS: the accelerometer and gyro means of the rest blocks, and the contacts (the moves' rotations
        with the placement priors, less the 3 unknowns of each position's placement they determine)."""
        nb, P, npl = len(self.blocks), self.P, 3 * int(self.placed.sum())
        i = self.nf
        place = r[i:i + npl]
        i += npl
        blocks = r[i:i + 6 * nb].reshape(nb, 2, 3) if nb else np.zeros((0, 2, 3))
        moves = r[i + 6 * nb:]
        n_c = max(1, (len(moves) + len(place)) // 3 - P)  # residual 3-vectors left by the placement unknowns
        return {"accel": {"count": nb, "dof": 3, "mean_nis": float(np.sum(blocks[:, 0] ** 2) / max(nb, 1))},
                "gyro": {"count": nb, "dof": 3, "mean_nis": float(np.sum(blocks[:, 1] ** 2) / max(nb, 1))},
                "contact": {"count": n_c, "dof": 3, "mean_nis": float((moves @ moves + place @ place) / n_c)}}

    def residuals_and_jacobian(self, u):
        prep, nf, P = self.prep, self.nf, self.P
        th = self.theta_of(u)
        eps = u[nf:].reshape(P, 3)
        rows_r, rows_J = [], []
        # prior on free parameters
        J = np.zeros((nf, self.n))
        J[:, :nf] = self.prior_white
        rows_r.append(self.prior_white @ self.layout.params.from_si(th - self.theta0)[self.free])
        rows_J.append(J)
        # placement prior, at the positions whose contact is not an outlier
        k = np.flatnonzero(np.repeat(self.placed, 3))
        J = np.zeros((len(k), self.n))
        sig = self.place_sigma.ravel()[k]
        J[np.arange(len(k)), nf + k] = 1.0 / sig
        rows_r.append(eps.ravel()[k] / sig)
        rows_J.append(J)
        # attitude of each position and d(attitude) as a left perturbation (arcsec) per unknown
        C, dC = [], []
        L = self.layout
        scale_par = L.params.scale[self.free] / ARC
        carried = self.carried_attitudes() if not self.tied.all() else {}
        for p, q in enumerate(self.fixture.positions):
            if self.tied[p]:
                Cc, Gamma = self.fixture.attitude_jacobian(th, q)
            else:
                Cc, Gamma = carried[p], np.zeros((3, th.shape[0]))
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
            var_a, var_g = prep.noise.rest_var(T)
            for sensor, ref, z, var in (("accel", self.g_n, blk.accel_mean, var_a),
                                        ("gyro", self.w_ie, blk.gyro_mean, var_g)):
                m = StaticMeasurement(L, sensor, ref, C[blk.position], th, z, np.diag(var))
                w = 1.0 / np.sqrt(np.diag(m.R))
                h, H = m.linearize()  # at the block's attitude and th (x = 0)
                Jb = H[:, L.att] @ dC[blk.position]
                Jb[:, :nf] += H[:, L.par][:, self.free]
                rows_r.append((h - m.z) * w)
                rows_J.append(Jb * w[:, None])
        # moves: integrated gyro against the geometry
        gyro = L.params.triad("gyro")
        scale_g = L.params.scale[gyro] / ARC
        col_of = {int(j): k for k, j in enumerate(self.free)}
        ahead = prefetch([(i0, i1, prep.log.dtheta[i0:i1]) for i0, i1, _ in self.moves], dt, th,
                         prep.noise.move_psd, gyro)
        for i0, i1, p in self.moves:
            C_end, A, G, Q = compose(ahead[i0, i1].result(), i1 - i0, dt, C[p - 1], self.w_ie,
                                     prep.noise.gyro_angle_var)  # as the filter's moves
            r = log_so3(C[p] @ C_end.T) / ARC
            Jm = jac_left_inv(r * ARC) @ dC[p] - jac_right_inv(r * ARC) @ (A @ dC[p - 1])
            Gs = G * scale_g
            for k, j in enumerate(gyro):
                if j in col_of:
                    Jm[:, col_of[j]] -= jac_right_inv(r * ARC) @ Gs[:, k]
            L = np.linalg.cholesky(np.linalg.inv(Q / ARC**2))  # whitening: L^T r
            rows_r.append(L.T @ r)
            rows_J.append(L.T @ Jm)
        return np.concatenate(rows_r), np.vstack(rows_J)


def solve_batch(prep, theta0, sigma0, fixed, u0_theta=None, outliers=None, prior_cov=None):
    """Least-squares solution. Returns (theta SI, covariance display (36x36), info dict).

    ``u0_theta``: where to start (SI); ``outliers``: the updates to leave out, ``prior_cov``: a full
    prior covariance (see BatchProblem)."""
    sol = batch_solution(prep, theta0, sigma0, fixed, u0_theta, outliers, prior_cov=prior_cov)
    return sol.theta, sol.cov, sol.info


@dataclass
class BatchSolution:
    theta: np.ndarray  # SI
    cov: np.ndarray  # of the parameters, display units (36 x 36)
    info: dict
    r: np.ndarray  # whitened residuals at the solution
    J: np.ndarray  # their Jacobian
    cov_u: np.ndarray  # of all unknowns (free parameters, then placements)
    problem: BatchProblem


def gauss_newton_step(J: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The least-squares step -(J^T J)^-1 J^T r, by the normal equations with the columns scaled to unit
    norm (numpy's lstsq, an SVD, takes ten times as long; the covariance inverts J^T J anyway)."""
    JtJ = J.T @ J
    d = 1.0 / np.sqrt(np.diag(JtJ))
    return -d * np.linalg.solve(JtJ * np.outer(d, d), d * (J.T @ r))


def batch_solution(prep, theta0, sigma0, fixed, u0_theta=None, outliers=None, steps: int | None = None,
                   prior_cov=None) -> BatchSolution:
    """:func:`solve_batch` with the residuals and Jacobian at the solution (for the outlier tests).

    ``steps``: take that many Gauss-Newton steps from ``u0_theta`` instead of iterating to the solver's
    tolerance (from the filter's converged estimate, one step gives the placements and the residuals
    to second order, at a fraction of the cost)."""
    prob = BatchProblem(prep, theta0, sigma0, fixed, outliers, prior_cov, theta_nom=u0_theta)
    cache = {}

    def both(u):
        key = u.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = prob.residuals_and_jacobian(u)
        return cache[key]

    u0 = np.zeros(prob.n)
    if u0_theta is not None:
        u0[:prob.nf] = prob.layout.params.from_si(u0_theta)[prob.free]
    if steps is not None:  # the residuals after the last step from its linearisation: second order
        x = u0
        for _ in range(steps):
            r, J = both(x)
            dx = gauss_newton_step(J, r)
            x, r = x + dx, r + J @ dx
        sol = SimpleNamespace(x=x, nfev=steps, status=1, success=True, message=f"{steps} Gauss-Newton step(s)")
    else:
        from scipy.optimize import least_squares  # imported here: a run that needs no batch solve skips it (0.3 s)

        sol = least_squares(lambda u: both(u)[0], u0, jac=lambda u: both(u)[1], method="lm", xtol=1e-15,
                            ftol=1e-15, gtol=1e-15, max_nfev=200)
        r, J = both(sol.x)
    cov_u = np.linalg.inv(J.T @ J)
    cov = np.zeros((prob.layout.params.n,) * 2)
    cov[np.ix_(prob.free, prob.free)] = cov_u[:prob.nf, :prob.nf]
    info = {"cost": float(r @ r), "residuals": int(len(r)), "unknowns": int(prob.n), "nfev": int(sol.nfev),
            "status": int(sol.status), "success": bool(sol.success), "solver_message": str(sol.message),
            "residuals_by_kind": prob.residuals_by_kind(r)}
    return BatchSolution(prob.theta_of(sol.x), cov, info, r, J, cov_u, prob)
