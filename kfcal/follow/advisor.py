"""The next-position advisor and the covariance predictions of the operator's guidance.

All of them project the filter's current covariance through the same model
updates the filter runs (a move's attitude transition, the contact, a
rest's accelerometer and gyro means), with no data: what the next positions
would give, not what they gave.
"""
from __future__ import annotations

import numpy as np

from kfcal.models.attitude import compose, gravity_increments, move_sums
from kfcal.models.earth import omega_ie_n
from kfcal.models.rotations import exp_so3_batch, log_so3
from kfcal.models.sensors import forward
from kfcal.sequences.seqfile import Sequence

from ..events import Model, RestBlock
from ..filter import PLACEMENT_FLOOR_ARCSEC, move_blocks, transition
from ..measurements import ContactMeasurement
from ..plan import Noise
from ..runner import OnlineFilter


MOVE_STEPS = 64  # gyro increments of a predicted move (a constant-rate rotation: G and Q converge by far)
# Rest lengths the guidance compares, s: from 5 s (above the detector's shortest rest, 3 s and its two
# 0.5 s trims) to 5 min (longer than any procedure's rest on a cube)
REST_GRID_S = (5.0, 10.0, 15.0, 20.0, 30.0, 45.0, 60.0, 90.0, 120.0, 180.0, 300.0)


def _update(P: np.ndarray, H: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The covariance after a measurement of Jacobian H and noise R."""
    S = H @ P @ H.T + R
    K = np.linalg.solve(S, H @ P).T
    P = P - K @ H @ P
    return 0.5 * (P + P.T)


def _HR(m):
    return m.H(np.zeros(m.layout.N)), m.R


def _model(layout, seq: Sequence) -> Model:
    site = seq.site
    return Model(layout, seq.fixture(layout.params), np.array([0.0, 0.0, site.gravity_mps2]),
                 omega_ie_n(site.latitude_rad))


def _contact(model: Model, theta, noise: Noise, q):
    """(H, R) of position q's contact, linearised at theta."""
    C = model.fixture.attitude(theta, q)
    return _HR(ContactMeasurement(model.layout, model.fixture, C, theta, q,
                                  max(noise.placement_arcsec, PLACEMENT_FLOOR_ARCSEC)))


def _rest(model: Model, theta, noise: Noise, q, rest_s: float):
    """(H, R) of a rest of ``rest_s`` seconds at q: its accelerometer and gyro means (``noise.rest_var``,
    as the filter's rest updates)."""
    C = model.fixture.attitude(theta, q)
    return _HR(RestBlock(-1, 0, 0, 0.0, 0, np.zeros(3), np.zeros(3)).measurement(model, C, theta,
                                                                                  *noise.rest_var(rest_s)))


def _move(model: Model, theta, noise: Noise, q_from, q_to, move_s: float):
    """The transition of the move from q_from to q_to in the filter's state units (:func:`move_blocks`,
    as :meth:`FastEngine.propagate` applies them): a constant-rate rotation about the axis of the
    nominal relative attitude, in ``move_s`` seconds."""
    C0, C1 = model.fixture.attitude(theta, q_from), model.fixture.attitude(theta, q_to)
    dt = move_s / MOVE_STEPS
    step = log_so3(C0.T @ C1) / MOVE_STEPS
    dtheta = np.tile(step, (MOVE_STEPS, 1))  # body-frame increments, rad
    ps = model.layout.params
    dvel = None
    if ps.has("gyro_g_sensitivity"):  # what the accelerometers output along the turn: gravity seen turning
        C = C0 @ exp_so3_batch(np.arange(MOVE_STEPS)[:, None] * step)
        dvel = forward(theta, "accel", gravity_increments(C, model.g_n, dt), dt, ps.triad("accel"), ps.terms_index())
    sums = move_sums(dtheta, dt, theta, noise.move_psd, dvel=dvel, pset=ps)
    _, A, G, Q = compose(sums, MOVE_STEPS, dt, C0, model.omega_ie_n, noise.move_end_var)  # as FastEngine.propagate
    return move_blocks(model.layout, A, G, Q)


def _propagate(P, move) -> np.ndarray:
    P = P.copy()
    transition(np.zeros(P.shape[0]), P, *move)
    return P


def advise(of: OnlineFilter, seq: Sequence, done: int, open_states: list, rest_s: float = 30.0) -> list:
    """Rank the positions still to do by the information a rest there would add to the open states.

    The expected gain of a rest at q: the sum over the open states of
    log(sigma before / sigma after) from the current covariance (the rest's
    accelerometer and gyro means for ``rest_s`` and its contact geometry; the
    turn that leads there is not counted), computed by the design's engine
    (:func:`kfcal.design.rest_gain`).  Returns [(gain, index, position)], best first; none but for the
    cube (a turntable's program is fixed, a hand placement's next attitude unknown).
    """
    if seq.fixture_name != "hexahedron":
        return []
    from ..design import rest_gain  # the plan's engine: loaded only when positions are ranked (an early stop)

    idx = [of.layout.index[n] for n in open_states]
    if not idx:
        return []
    out = []
    seen = set()
    for j in range(done, len(seq.positions)):
        q = tuple(seq.positions[j])
        if q in seen:
            continue
        seen.add(q)
        out.append((rest_gain(of.eng, seq.site, of.noise, q, rest_s, idx), j, q))
    return sorted(out, reverse=True)


class Ahead:
    """The positions still to do, from the filter's state now: their moves', contacts' and rests' model
    updates, linearised once at the current estimate (they do not depend on the rests' lengths).

    ``done``: positions finished (0-based index of the next one); ``resting``: position ``done`` has
    begun its rest (its contact is in the covariance, none of its rest); ``move_s``: each move's
    duration, s.  :meth:`run` projects the covariance through them for a given rest length.
    """

    def __init__(self, eng, noise: Noise, seq: Sequence, done: int, move_s: float, resting: bool = False):
        theta = eng.theta
        self.P0, self.seq, self.done, self.move_s, self.noise, self.theta = eng.P, seq, done, move_s, noise, theta
        self.layout = eng.layout
        t, t0 = getattr(eng, "t", None), getattr(eng, "t0", None)  # the drifting biases' span so far, s
        self.span0 = 0.0 if t is None or t0 is None else t - t0
        self.model = m = _model(eng.layout, seq)
        self.steps = []  # per position j >= done: (move (A, G, Q) and contact (H, R), or None; rest H)
        moves, contacts, rests = {}, {}, {}  # a sequence comes back to the same positions and moves
        for j in range(done, len(seq.positions)):
            p, q = tuple(seq.positions[j - 1]), tuple(seq.positions[j])
            arrive = None
            if j > 0 and not (resting and j == done):
                if (p, q) not in moves:
                    moves[p, q] = _move(m, theta, noise, p, q, move_s)
                if q not in contacts:
                    contacts[q] = _contact(m, theta, noise, q)
                arrive = (moves[p, q], contacts[q])
            if q not in rests:
                rests[q] = _rest(m, theta, noise, q, 1.0)[0]  # H (its R depends on the rest's length)
            self.steps.append((q, arrive, rests[q]))

    def project(self, rest_s: float):
        """The positions still to do with rests of ``rest_s`` s: yields (position, its time from now, s,
        the parameters' sigmas after it, display units) for each in turn."""
        P, t = self.P0, 0.0
        # a rest's R (display units) depends on its length, not on the position
        R = _rest(self.model, self.theta, self.noise, self.steps[0][0], rest_s)[1] if self.steps else None
        L = self.layout
        for q, arrive, H in self.steps:
            if arrive is not None:  # drifting biases drift over the move and the rest (the rest's mean at its end)
                P = _update(_propagate(L.propagate_drift(P, self.move_s), arrive[0]), *arrive[1])
                t += self.move_s
            P = _update(L.propagate_drift(P, rest_s), H, R)
            t += rest_s
            yield q, t, L.reported_sigma(P, self.span0 + t)

    def run(self, rule, history: list, fixed: np.ndarray, rest_s: float, give_up_s: float = np.inf) -> dict | None:
        """When ``rule`` would be met with rests of ``rest_s`` s; ``history``: the sigmas (display units)
        after each finished position.  Returns {"positions": positions to finish until then (counting
        the current one), or None if not within the sequence; "seconds": log time until then (or to the
        sequence's end) from now (from the rest's start when resting); "at": the 1-based position that
        meets it, or None; "excess": the sum over the states still open then of log(sigma / target)};
        None once more than ``give_up_s`` would pass first."""
        hist, t, st = list(history), 0.0, None
        faces = {self.seq.positions[i][0] for i in range(self.done)}
        for k, (q, t, sigma) in enumerate(self.project(rest_s)):
            if t > give_up_s:
                return None
            hist.append(sigma)
            faces.add(q[0])
            st = rule.status(hist, fixed, faces)
            if st["stop"]:
                return {"positions": k + 1, "seconds": t, "at": self.done + k + 1, "excess": 0.0}
        tgt = rule.state_targets()
        idx = [self.layout.params.index[n] for n in (st["open"] if st else [])]
        excess = float(np.sum(np.log(hist[-1][idx] / tgt[idx]))) if idx else 0.0
        return {"positions": None, "seconds": t, "at": None, "excess": excess}


def best_rest(ahead: Ahead, rule, history: list, fixed: np.ndarray, grid=REST_GRID_S) -> tuple[float, dict]:
    """The rest length (one for every position still to do, from ``grid``, s) that reaches the early
    stop soonest in log time; if none reaches it within the sequence, the one that leaves the open
    states nearest their targets at its end (ties: the shortest).  Returns (rest s, its prediction)."""
    best, runs = None, []
    for T in sorted(grid):  # a run that would take longer than the best so far is cut short
        r = ahead.run(rule, history, fixed, T, give_up_s=best[1]["seconds"] if best else np.inf)
        if r is None:
            continue
        runs.append((T, r))
        if r["positions"] is not None and (best is None or r["seconds"] < best[1]["seconds"]):
            best = (T, r)
    return best or min(runs, key=lambda x: (round(x[1]["excess"], 6), x[0]))
