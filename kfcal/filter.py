"""The fast engine: an error-state Kalman filter over a plan, linearised about a fixed point.

The parameters' nominal stays at a linearisation point theta_lin (the
runner's current best estimate); the filter is then the exact linear Kalman
filter of the model linearised there, i.e. one Gauss-Newton step of the
whole log.  The runner (:mod:`kfcal.runner`) moves theta_lin and runs the
data again until the estimate stops moving, which removes the bias that
early, poor linearisation would leave in a single EKF pass.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from kfcal.models import params
from kfcal.models.attitude import compose, move_sums, prefetch
from kfcal.models.earth import omega_ie_n

from . import chi2, kernels
from .events import Anchor, Contact, Model, Move, time_of
from .plan import Noise, Plan
from .restupdate import update_with_S


def transition(x, P, A, Gs, Qd, gyro_cols):
    """In place: phi <- A phi + Gs x_gyro, P <- F P F^T + Q, F the identity but for the attitude rows
    [A on the attitude, Gs on the gyro triad's columns ``gyro_cols``] and Q = Qd on the attitude (the
    parameters have no process noise).  Once a move, in numpy (a kernel would cost more to compile than
    it saves: a few ms a run); the advisor projects the covariance with it too."""
    g = gyro_cols
    x[:3] = A @ x[:3] + Gs @ x[g]
    Pa = A @ P[:3] + Gs @ P[g]  # the attitude rows of F P
    Paa = Pa[:, :3] @ A.T + Pa[:, g] @ Gs.T + Qd  # (F P F^T)[att, att] + Q
    P[:3] = Pa
    P[:, :3] = Pa.T
    P[:3, :3] = 0.5 * (Paa + Paa.T)


def move_blocks(layout, A, G, Q):
    """A move's transition (:func:`kfcal.models.attitude.compose`: A, G over the gyro triad in SI, Q in
    rad^2) in the state's units: (A, G in arcsec per state unit, Q in arcsec^2, the gyro columns).  A
    drifting gyro bias enters the move as the bias does (its drift over a move of seconds, against a
    correlation time of minutes, is left out)."""
    gyro = layout.move_cols  # the gyro triad's, then the g-sensitivity's if the model has it
    Gs = G * layout.display(gyro)
    terms = layout.drift_terms("gyro")
    if terms:
        Gs = np.hstack([Gs, Gs[:, [3 + axis for axis, _ in terms]]])
        gyro = np.concatenate([gyro, [c for _, c in terms]]).astype(np.int64)
    return A, Gs, Q / params.ARCSEC**2, gyro


ANCHOR_SIGMA_ARCSEC = 3600.0 * 5  # attitude sigma before the first anchor (replaced by it)
PLACEMENT_FLOOR_ARCSEC = 0.01  # smallest placement repeatability used: keeps the covariance conditioned
GATE_PROBABILITY = 1e-6  # chi-square tail of a static block's innovation that counts as an outlier


def _nis(meas, y, S):
    """The normalised innovation squared, whole and per part (e.g. accel, gyro)."""
    nis = float(y @ np.linalg.solve(S, y))
    parts = getattr(meas, "parts", None)
    if not parts:
        return nis, {meas.kind: nis}
    return nis, {name: float(y[s] @ np.linalg.solve(S[s, s], y[s])) for name, s in parts}


class FastEngine:
    """Error-state EKF with composed propagation (see module doc)."""

    composes_moves = True  # propagate() takes a move's move_sums, which run_plan may compute ahead

    def __init__(self, layout, theta_prior: np.ndarray, prior_sigma: np.ndarray, fixed: np.ndarray,
                 theta_lin: np.ndarray, prior_cov: np.ndarray | None = None):
        """``layout``: the state's (:class:`kfcal.layout.Layout`); theta_prior, theta_lin: SI parameter
        vectors; prior_sigma: display units; fixed: held at the prior (e.g. the faces of the traditional
        model); ``prior_cov``: the parameters' prior covariance (display units) where it is not diagonal
        (a fixture certificate, :mod:`kfcal.fixture`)."""
        kernels.ready("update")  # a first run's helper may still be compiling the updates
        self.layout = L = layout
        self.theta_nom = np.array(theta_lin, dtype=float)
        self.x = np.zeros(L.N)
        self.x[L.par] = (theta_prior - self.theta_nom) / L.params.scale
        s = np.where(fixed, 0.0, prior_sigma)
        if np.any(fixed):
            self.theta_nom[fixed] = theta_prior[fixed]
            self.x[L.par][fixed] = 0.0
        self.P = np.diag(np.concatenate([[ANCHOR_SIGMA_ARCSEC] * 3, s, np.zeros(L.N - L.par.stop)]) ** 2)
        if prior_cov is not None:
            Pp = np.array(prior_cov, dtype=float)
            Pp[fixed, :] = 0.0
            Pp[:, fixed] = 0.0
            self.P[L.par, L.par] = 0.5 * (Pp + Pp.T)
        self.dcols = L.drift_cols
        if len(self.dcols):
            self.P[np.ix_(self.dcols, self.dcols)] = L.drift_initial()
        self.C_nom = np.eye(3)
        self.t0 = self.t = None  # the log time (s) of the chain's start and of the state (drifting biases)

    def advance(self, t: float | None) -> None:
        """The drifting biases from the state's time to ``t`` (s): their exact transition, the identity
        elsewhere (the parameters have no process noise).  Nothing without drift states."""
        if not len(self.dcols) or t is None:
            return
        if self.t is None:
            self.t0 = self.t = float(t)
            return
        dt = float(t) - self.t
        if dt > 0:
            F, Q = self.layout.drift_transition(dt)
            g = self.dcols
            self.x[g] = F @ self.x[g]
            rows = F @ self.P[g, :]  # the drift rows F P; their own block F P_gg F^T + Q, kept symmetric
            Pgg = rows[:, g] @ F.T + Q
            rows[:, g] = 0.5 * (Pgg + Pgg.T)
            self.P[g, :] = rows
            self.P[:, g] = rows.T  # P symmetric: the columns are the rows (the rest of P does not change)
            self.t = float(t)

    def estimate(self):
        """(theta SI, covariance of the parameters, display units): with drifting biases, each bias its mean
        over the chain's span (B + s / T) and the covariance of those means."""
        L = self.layout
        if not len(self.dcols) or self.t is None or self.t <= self.t0:
            return self.theta, self.P[L.par, L.par].copy()
        Lm = L.mean_bias(self.t - self.t0)
        return self.theta_nom + (Lm @ self.x) * L.params.scale, Lm @ self.P @ Lm.T

    # -- the three operations -------------------------------------------------
    def anchor(self, contact) -> None:
        """(Re)start the attitude chain from a position's contact geometry alone (a
        :class:`kfcal.measurements.ContactMeasurement`).

        With no prior on the attitude, the contact update's exact result is
        phi = H_theta x_theta + v: set it directly rather than collapsing a
        wide prior, which would cost ten digits of the covariance.
        """
        self.C_nom = contact.C_nom.copy()
        a, p = self.layout.att, self.layout.par
        Ht = contact.linearize()[1][:, p]  # H at x = 0 (the geometry remembered); H_phi = -I here
        self.x[a] = Ht @ self.x[p]
        self.P[a, :] = Ht @ self.P[p, :]
        self.P[:, a] = self.P[a, :].T
        self.P[a, a] = Ht @ self.P[p, p] @ Ht.T + contact.R
        self.P = 0.5 * (self.P + self.P.T)

    def propagate(self, dtheta: np.ndarray, dt: float, omega_ie_n: np.ndarray, gyro_psd: np.ndarray,
                  angle_var: np.ndarray | None = None, sums=None, dvel: np.ndarray | None = None) -> None:
        """Over a move's gyro increments dtheta (n, 3) rad with white noise of density gyro_psd (rad^2/s);
        ``angle_var``: the gyros' bounded angle noise, rad^2 per body axis (it enters the move's
        attitude at its two ends); ``sums``: the move's :func:`move_sums` at theta_nom, if computed ahead;
        ``dvel``: the same samples' accelerometer increments (n, 3) m/s (a model with g-sensitivity)."""
        if sums is None:
            sums = move_sums(dtheta, dt, self.theta_nom, gyro_psd, dvel=dvel, pset=self.layout.params)
        C_end, A, G, Q = compose(sums, dtheta.shape[0], dt, self.C_nom, omega_ie_n, angle_var)
        transition(self.x, self.P, *move_blocks(self.layout, A, G, Q))
        self.C_nom = C_end

    def innovation(self, meas):
        """(y, H, S) of ``meas`` (built on this engine's nominal) against the current state."""
        if hasattr(meas, "linearize"):
            h0, H = meas.linearize()
        else:
            x0 = np.zeros(self.layout.N)
            h0, H = meas.h(x0), meas.H(x0)
        y = meas.z - h0 - H @ self.x
        S = H @ self.P @ H.T + meas.R
        S = 0.5 * (S + S.T)
        self.last_innovation = (y, S)
        return y, H, S

    def update(self, meas, gate: float | None):
        """Joseph-form update. Returns (NIS, accepted, {part: NIS of that part}).  A measurement with its
        own kernel (``update_in_place``: a rest's, which knows its H's sparsity) runs that."""
        fast = getattr(meas, "update_in_place", None)
        if fast is not None:
            return fast(self.x, self.P, gate)
        y, H, S = self.innovation(meas)
        nis, parts = _nis(meas, y, S)
        if gate is not None and nis > gate:
            return nis, False, parts
        cols = np.flatnonzero(np.any(H != 0.0, axis=0))  # the numba update uses H's sparsity
        update_with_S(self.x, self.P, np.ascontiguousarray(H[:, cols]), cols, y, S)
        return nis, True, parts

    # -- as data (checkpoints) ------------------------------------------------
    def to_data(self) -> dict:
        return {"theta_nom": self.theta_nom.tolist(), "x": self.x.tolist(), "P": self.P.tolist(),
                "C_nom": self.C_nom.tolist(), "t": self.t, "t0": self.t0}

    def load_data(self, d: dict) -> None:
        self.theta_nom, self.x = np.array(d["theta_nom"], float), np.array(d["x"], float)
        self.P, self.C_nom = np.array(d["P"], float), np.array(d["C_nom"], float)
        self.t, self.t0 = d.get("t"), d.get("t0")  # the drifting biases' time (a checkpoint of before: none)
        n = self.layout.N
        if self.x.shape != (n,) or self.P.shape != (n, n) or self.C_nom.shape != (3, 3):
            raise ValueError("engine state of another layout")

    # -- read-outs ------------------------------------------------------------
    @property
    def theta(self) -> np.ndarray:
        """Current parameter estimate, SI."""
        return self.theta_nom + self.x[self.layout.par] * self.layout.params.scale

    @property
    def sigma(self) -> np.ndarray:
        """One-sigma of the parameters, display units."""
        return np.sqrt(np.maximum(np.diag(self.P)[self.layout.par], 0.0))


@dataclass
class Outliers:
    """Updates left out as outliers: rest blocks (by their first sample index) and contacts (by
    position), with what each failed by (``found``: kind, position, t, NIS, dof, gate)."""

    blocks: set = field(default_factory=set)
    contacts: set = field(default_factory=set)
    found: list = field(default_factory=list)
    # the rests' residuals of the batch solution the decisions were taken on (kfcal.batch.RestResiduals),
    # for the drift check; None until decided at the final linearisation
    rests: object = field(default=None, compare=False, repr=False)
    moves: object = field(default=None, compare=False, repr=False)  # its moves' (kfcal.batch.MoveResiduals)

    def copy(self) -> "Outliers":
        return Outliers(set(self.blocks), set(self.contacts), [dict(f) for f in self.found], self.rests, self.moves)

    def same_decisions(self, other: "Outliers") -> bool:
        return self.blocks == other.blocks and self.contacts == other.contacts

    def add(self, kind: str, position: int, t: float, nis: float, dof: int, gate: float, i0: int | None = None):
        (self.blocks if kind == "rest" else self.contacts).add(i0 if kind == "rest" else position)
        self.found.append({"kind": kind, "position": position + 1, "t": float(t), "nis": float(nis), "dof": dof,
                           "gate": float(gate)})


@dataclass
class RunStats:
    nis: dict = field(default_factory=dict)  # kind -> list of (t, NIS)
    outliers: Outliers = field(default_factory=Outliers)
    stopped_at: int | None = None  # index of the first event not run, when asked to stop
    contacts: list = field(default_factory=list)  # (innovation, its predicted variances, position) arcsec

    def to_data(self) -> dict:
        o = self.outliers
        return {"nis": {k: [[None if t is None else float(t), float(v)] for t, v in lst] for k, lst in self.nis.items()},
                "outliers": {"blocks": sorted(int(b) for b in o.blocks), "contacts": sorted(int(c) for c in o.contacts),
                             "found": o.found},
                "contacts": [[y.tolist(), v.tolist(), int(p)] for y, v, p in self.contacts]}

    @classmethod
    def from_data(cls, d: dict) -> "RunStats":
        o = d["outliers"]
        return cls(nis={k: [(t, v) for t, v in lst] for k, lst in d["nis"].items()},
                   outliers=Outliers(set(o["blocks"]), set(o["contacts"]), list(o["found"])),
                   contacts=[(np.array(y, float), np.array(v, float), int(p)) for y, v, p in d["contacts"]])

    @property
    def rejected(self) -> dict:
        """Counts of updates left out, by kind."""
        out: dict = {}
        for f in self.outliers.found:
            out[f["kind"]] = out.get(f["kind"], 0) + 1
        return out


@lru_cache(maxsize=None)  # a bisection: once per dimension, not at every update
def _gate(dim: int) -> float:
    """The chi-square gate of a measurement of ``dim`` rows (GATE_PROBABILITY)."""
    return chi2.isf(GATE_PROBABILITY, dim)


def _account(stats, parts, t):
    for name, v in parts.items():
        stats.nis.setdefault(name, []).append((t, v))


GATES = ("rest", "contact")  # the kinds of update a gated pass may reject


def run_plan(engine, plan: Plan, log, seq, noise: Noise, on_update=None, stats: RunStats | None = None,
             gates: tuple = GATES, should_stop=None, fixture=None) -> RunStats:
    """Run ``engine`` through ``plan``.

    ``on_update(t, position, engine, kind, {part: NIS}, accepted, gate)`` is
    called after each update.  Updates of the kinds in ``gates`` ("rest",
    "contact") whose innovation fails the chi-square gate (GATE_PROBABILITY,
    with the measurement's dimension) are left out and recorded in
    ``stats.outliers``; a plan replayed with decisions already taken has them
    applied to its events (``gates=()``).  ``fixture``: the sequence's
    (:func:`kfcal.models.fixtures.make_fixture`; default: built from ``seq``).
    """
    site = seq.site
    model = Model(engine.layout, fixture if fixture is not None else seq.fixture(engine.layout.params),
                  np.array([0.0, 0.0, site.gravity_mps2]), omega_ie_n(site.latitude_rad))
    stats = stats or RunStats()
    placement = max(noise.placement_arcsec, PLACEMENT_FLOOR_ARCSEC)
    stats.stopped_at = None
    ahead = {}
    if engine.composes_moves:
        # about a fixed point the moves do not depend on the filter: compute them ahead, in threads
        moves = [(ev.i0, ev.i1, log.dtheta[ev.i0:ev.i1]) for ev in plan.events if isinstance(ev, Move)]
        if len(moves) > 1:
            ahead = prefetch(moves, log.dt, engine.theta_nom, noise.move_psd, dvel=log.dvel, pset=engine.layout.params)
    for k, ev in enumerate(plan.events):
        if should_stop is not None and should_stop():
            stats.stopped_at = k  # between events: the engine is consistent
            break
        if isinstance(ev, Move):
            args = (log.dtheta[ev.i0:ev.i1], log.dt, model.omega_ie_n, noise.move_psd, noise.move_end_var)
            f = ahead.get((ev.i0, ev.i1))
            if f is None or f.cancel():  # not started yet: this thread computes it rather than wait
                engine.propagate(*args, dvel=log.dvel[ev.i0:ev.i1])
            else:
                engine.propagate(*args, sums=f.result())
            engine.advance(time_of(ev, log.t))
            continue
        engine.advance(time_of(ev, log.t))  # drifting biases to the event's time
        if isinstance(ev, Anchor):
            engine.anchor(ev.measurement(model, engine.theta_nom, placement))
            continue
        if isinstance(ev, Contact):
            m, t = ev.measurement(model, engine.C_nom, engine.theta_nom, placement), ev.t
        else:  # a rest block
            m, t = ev.measurement(model, engine.C_nom, engine.theta_nom, *noise.rest_var(ev.n * log.dt)), ev.t_end
        gate = _gate(m.dim) if m.kind in gates else None
        nis, ok, parts = engine.update(m, gate)
        if isinstance(ev, Contact):
            y, S = engine.last_innovation
            stats.contacts.append((y.copy(), np.diag(S).copy(), ev.position))
        if ok:
            _account(stats, parts, t)
        else:
            stats.outliers.add(m.kind, ev.position, t, nis, m.dim, gate, getattr(ev, "i0", None))
        if on_update is not None:
            on_update(t, ev.position, engine, m.kind, parts, ok, gate)
    return stats
