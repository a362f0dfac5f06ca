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
from .measurements import TriadRestMeasurement
from .plan import merge_rests
from kfcal.models.attitude import compose, move_sums, prefetch
from kfcal.models.drift import interval_mean_covariance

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
        self._drift_unknowns()

    def _drift_unknowns(self) -> None:
        """Drifting biases (the layout's drift channels): per channel its mean over each rest block and over
        the whole span (first rest's start to last rest's end), unknowns after the placements, with their
        exact joint prior (:func:`kfcal.models.drift.interval_mean_covariance`), whitened by its Cholesky
        factor.  A rest's mean then has B + its drift mean; the result's bias is B + the span's mean, as
        the filter's (B + s / T)."""
        self.nd, self.drift = 0, []  # (sensor, axis, first unknown, L^-1 of its prior)
        chans = self.layout.channels
        if not chans or not self.blocks:
            return
        t = self.prep.log.t
        t0 = self.prep.intervals[0].t0 if self.prep.intervals else float(t[self.blocks[0].i0])
        a = np.array([float(t[b.i0]) for b in self.blocks] + [t0]) - t0
        b = np.array([float(b.t_end) for b in self.blocks] + [float(self.blocks[-1].t_end)]) - t0
        a[:-1] = np.maximum(a[:-1], 0.0)
        nb = len(self.blocks)
        for sensor, axis, ch, _ in chans:
            K = interval_mean_covariance(ch, a, b)
            Li = np.linalg.inv(np.linalg.cholesky(K + 1e-12 * np.trace(K) / len(K) * np.eye(len(K))))
            self.drift.append((sensor, axis, self.nf + 3 * self.P + self.nd, Li))
            self.nd += nb + 1
        self.n += self.nd

    def reported(self) -> np.ndarray:
        """The map (n params x unknowns) to the reported parameters: the free ones, each drifting bias plus
        its span's mean drift (display units; the held ones are not unknowns)."""
        T = np.zeros((self.layout.params.n, self.n))
        T[self.free, np.arange(self.nf)] = 1.0
        nb = len(self.blocks)
        for sensor, axis, k0, _ in self.drift:
            T[self.layout.params.triad(sensor)[3 + axis], k0 + nb] = 1.0
        return T

    def carried_attitudes(self) -> dict:
        """C_b^n of each position the fixture does not tie, carried by the gyros (at theta_nom) from the one
        before it, as the filter propagates: the nominal its free placement unknown perturbs."""
        if self._carried is None:
            dt, th, out = self.prep.log.dt, self.theta_nom, {}
            log, ps = self.prep.log, self.layout.params
            for i0, i1, p in self.moves:
                if self.tied[p]:
                    continue
                C0 = out.get(p - 1)
                if C0 is None:
                    C0 = self.fixture.attitude(th, self.fixture.positions[p - 1])
                sums = move_sums(log.dtheta[i0:i1], dt, th, self.prep.noise.move_psd, dvel=log.dvel[i0:i1], pset=ps)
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
        moves = r[i + 6 * nb:i + 6 * nb + 3 * len(self.moves)]
        n_c = max(1, (len(moves) + len(place)) // 3 - P)  # residual 3-vectors left by the placement unknowns
        return {"accel": {"count": nb, "dof": 3, "mean_nis": float(np.sum(blocks[:, 0] ** 2) / max(nb, 1))},
                "gyro": {"count": nb, "dof": 3, "mean_nis": float(np.sum(blocks[:, 1] ** 2) / max(nb, 1))},
                "contact": {"count": n_c, "dof": 3, "mean_nis": float((moves @ moves + place @ place) / n_c)}}

    def rest_residuals(self, r: np.ndarray, J: np.ndarray, cov_u: np.ndarray) -> "RestResiduals":
        """The rests' whitened residuals in time order, per channel (accel x, y, z, gyro x, y, z), with the
        covariance the model predicts for them: I - H over their rows (H = J cov_u J^T, the hat matrix),
        the whitened noise being white.  A noise model with drift (correlated rests) gives its own."""
        rows = [rr for kind, _, rr in self.groups() if kind == "rest"]
        idx = np.array([np.arange(s.start, s.stop) for s in rows], int).reshape(-1, 6)  # (rests, 6)
        t = np.array([self.prep.log.t[(b.i0 + b.i1 - 1) // 2] for b in self.blocks], float)
        span = np.array([(self.prep.log.t[b.i0], b.t_end) for b in self.blocks], float).reshape(-1, 2)
        dt = self.prep.log.dt
        sigma = np.array([np.sqrt(np.concatenate(self.prep.noise.rest_var(b.n * dt))) for b in self.blocks])
        cov = np.empty((6, len(rows), len(rows)))
        for c in range(6):
            Jc = J[idx[:, c]]
            cov[c] = np.eye(len(rows)) - Jc @ cov_u @ Jc.T
        f_b = np.array([b.accel_mean for b in self.blocks], float).reshape(-1, 3)
        return RestResiduals(t, r[idx] if len(rows) else np.zeros((0, 6)), sigma.reshape(-1, 6), cov, span, f_b)

    def move_residuals(self, r: np.ndarray, J: np.ndarray, cov_u: np.ndarray) -> "MoveResiduals":
        """Each move's whitened residual square |r_m|^2 with what the model expects of it, 3 - tr(H_mm)
        (H = J cov_u J^T, the hat matrix), and its predicted variance per axis (arcsec^2)."""
        nb, npl = len(self.blocks), 3 * int(self.placed.sum())
        i0 = self.nf + npl + 6 * nb
        sq, expect = [], []
        for m in range(len(self.moves)):
            rows = slice(i0 + 3 * m, i0 + 3 * m + 3)
            Jm = J[rows]
            sq.append(float(r[rows] @ r[rows]))
            expect.append(float(3.0 - np.einsum("ij,jk,ik->", Jm, cov_u, Jm)))
        return MoveResiduals(np.array(sq), np.array(expect), np.array(self.move_var))

    def residuals_and_jacobian(self, u):
        self.move_var = []
        prep, nf, P = self.prep, self.nf, self.P
        th = self.theta_of(u)
        eps = u[nf:nf + 3 * P].reshape(P, 3)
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
        drift_of = {}  # sensor -> [(axis, first unknown of its rest means)]
        for sensor, axis, k0, _ in self.drift:
            drift_of.setdefault(sensor, []).append((axis, k0))
        block_at = {blk.position: bi for bi, blk in enumerate(self.blocks)}
        for bi, blk in enumerate(self.blocks):
            T = blk.n * dt
            var_a, var_g = prep.noise.rest_var(T)
            for sensor, ref, z, var in (("accel", self.g_n, blk.accel_mean, var_a),
                                        ("gyro", self.w_ie, blk.gyro_mean, var_g)):
                m = TriadRestMeasurement(L, sensor, ref, C[blk.position], th, z, np.diag(var), g_n=self.g_n)
                w = 1.0 / np.sqrt(np.diag(m.R))
                h, H = m.linearize()  # at the block's attitude and th (x = 0)
                Jb = H[:, L.att] @ dC[blk.position]
                Jb[:, :nf] += H[:, L.par][:, self.free]
                for axis, k0 in drift_of.get(sensor, ()):  # the rest's mean drift (display units, as h)
                    h = h.copy()
                    h[axis] += u[k0 + bi]
                    Jb[axis, k0 + bi] = 1.0
                rows_r.append((h - m.z) * w)
                rows_J.append(Jb * w[:, None])
        # moves: integrated gyro against the geometry
        gyro = L.params.move_index()  # the gyro triad's, then the g-sensitivity's if the model has it
        scale_g = L.params.scale[gyro] / ARC
        col_of = {int(j): k for k, j in enumerate(self.free)}
        ahead = prefetch([(i0, i1, prep.log.dtheta[i0:i1]) for i0, i1, _ in self.moves], dt, th,
                         prep.noise.move_psd, dvel=prep.log.dvel, pset=L.params)
        for i0, i1, p in self.moves:
            C_end, A, G, Q = compose(ahead[i0, i1].result(), i1 - i0, dt, C[p - 1], self.w_ie,
                                     prep.noise.move_end_var)  # as the filter's moves
            r = log_so3(C[p] @ C_end.T) / ARC
            Jm = jac_left_inv(r * ARC) @ dC[p] - jac_right_inv(r * ARC) @ (A @ dC[p - 1])
            Gs = G * scale_g
            Jr = jac_right_inv(r * ARC)
            for k, j in enumerate(gyro):
                if j in col_of:
                    Jm[:, col_of[j]] -= Jr @ Gs[:, k]
            b_prev = block_at.get(p - 1)
            for axis, k0 in drift_of.get("gyro", ()) if b_prev is not None else ():
                # a drifting gyro bias turns the move as the bias does (the previous rest's mean drift;
                # the filter's: the drift at the move's start), to first order
                r = r - Jr @ Gs[:, 3 + axis] * u[k0 + b_prev]
                Jm[:, k0 + b_prev] -= Jr @ Gs[:, 3 + axis]
            self.move_var.append(float(np.trace(Q)) / 3.0 / ARC**2)  # its mean variance per axis, arcsec^2
            Lw = np.linalg.cholesky(np.linalg.inv(Q / ARC**2))  # whitening: L^T r
            rows_r.append(Lw.T @ r)
            rows_J.append(Lw.T @ Jm)
        for _, _, k0, Li in self.drift:  # the drift means' joint prior, last (groups() and the kinds index before)
            n = Li.shape[0]
            J = np.zeros((n, self.n))
            J[:, k0:k0 + n] = Li
            rows_r.append(Li @ u[k0:k0 + n])
            rows_J.append(J)
        return np.concatenate(rows_r), np.vstack(rows_J)


def solve_batch(prep, theta0, sigma0, fixed, u0_theta=None, outliers=None, prior_cov=None):
    """Least-squares solution. Returns (theta SI, covariance display (36x36), info dict).

    ``u0_theta``: where to start (SI); ``outliers``: the updates to leave out, ``prior_cov``: a full
    prior covariance (see BatchProblem)."""
    sol = batch_solution(prep, theta0, sigma0, fixed, u0_theta, outliers, prior_cov=prior_cov)
    return sol.theta, sol.cov, sol.info


@dataclass
class RestResiduals:
    """The rests' whitened residuals (h - z) / sigma in time order, as :func:`kfcal.health.drift_check`
    takes them.  ``cov[c]``: the covariance of channel c's residuals (rests x rests) under the noise
    model: today I - H (white noise, constant biases); a model that carries a drift passes the
    covariance it predicts, so that the drift it models is not flagged."""

    t: np.ndarray  # (rests,) the middle of each rest, s of the log
    r: np.ndarray  # (rests, 6) accel x, y, z, gyro x, y, z
    sigma: np.ndarray  # (rests, 6) the whitening: the sigma of each rest's mean output, SI (m/s^2, rad/s)
    cov: np.ndarray  # (6, rests, rests)
    span: np.ndarray | None = None  # (rests, 2) each rest's start and end, s of the log
    f_b: np.ndarray | None = None  # (rests, 3) each rest's mean specific force output, m/s^2 (its attitude)


@dataclass
class MoveResiduals:
    """The moves' whitened residual squares (the moves' rotations against the attitudes the rests and the
    fixture give), what the model expects of each (3 - its leverage) and its predicted variance per axis
    (arcsec^2): the move noise's estimate (:meth:`kfcal.runner.OnlineFilter._noise_from_residuals`)."""

    sq: np.ndarray
    expected: np.ndarray
    var_arcsec2: np.ndarray


@dataclass
class BatchSolution:
    theta: np.ndarray  # SI
    cov: np.ndarray  # of the parameters, display units (36 x 36)
    info: dict
    r: np.ndarray  # whitened residuals at the solution
    J: np.ndarray  # their Jacobian
    cov_u: np.ndarray  # of all unknowns (free parameters, then placements)
    problem: BatchProblem

    def moves(self) -> MoveResiduals:
        return self.problem.move_residuals(self.r, self.J, self.cov_u)

    def rests(self) -> RestResiduals:
        """The rests' residuals in time order with their predicted covariance (the drift check's input)."""
        return self.problem.rest_residuals(self.r, self.J, self.cov_u)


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
    Tm = prob.reported()  # the free parameters, each drifting bias as its mean over the span
    cov = Tm @ cov_u @ Tm.T
    theta = prob.theta_of(sol.x) + (Tm @ sol.x - Tm[:, :prob.nf] @ sol.x[:prob.nf]) * prob.layout.params.scale
    info = {"cost": float(r @ r), "residuals": int(len(r)), "unknowns": int(prob.n), "nfev": int(sol.nfev),
            "status": int(sol.status), "success": bool(sol.success), "solver_message": str(sol.message),
            "residuals_by_kind": prob.residuals_by_kind(r)}
    return BatchSolution(theta, cov, info, r, J, cov_u, prob)
