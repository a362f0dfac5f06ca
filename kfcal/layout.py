"""The filter's state layout: where each state lives.

The state is an error state in display units (arcsec, ppm, ug, deg/h), so that the covariance stays
well conditioned: the attitude error phi (n frame, arcsec; C_b^n true = Exp(phi) C_b^n nominal), then
the model's parameters (a :class:`kfcal.models.params.ParameterSet`, in its order).  Everything that
indexes the state asks its layout (columns by group key), so that another fixture's groups, extra
error terms or drift states change this object only.  :mod:`kfcal.state` builds it for a model.
"""
from __future__ import annotations

import numpy as np

from kfcal.models import params
from kfcal.models.drift import initial_covariance, transition

ATTITUDE_NAMES = ("phi_e", "phi_n", "phi_u")


class Layout:
    """The state vector of one model: ``att`` (3 attitude columns), ``par`` (the parameters), then the
    drifting biases' states (``drift``: per triad a :class:`kfcal.models.drift.ChannelDrift` for each of
    its three channels; a channel's states [gm, rw, s], named e.g. ``gm_Bax``, ``s_Bax``)."""

    def __init__(self, pset: params.ParameterSet, drift: tuple = ()):
        """``drift``: ((sensor, ChannelDrift), ...) for the triads whose biases drift."""
        self.params = pset
        names, units, scale = list(ATTITUDE_NAMES + pset.names), ["arcsec"] * 3 + list(pset.units), \
            [params.ARCSEC] * 3 + list(pset.scale)
        self.par = slice(3, len(names))
        self.drift = tuple(drift)
        self.channels = []  # (sensor, axis, ChannelDrift, state columns of its parts)
        for sensor, ch in self.drift:
            tix = pset.triad(sensor)[3:6]  # the bias parameters
            for axis in range(3):
                b = pset.names[tix[axis]]
                cols = []
                for part in ch.parts:
                    cols.append(len(names))
                    names.append(f"{part}_{b}")
                    units.append(pset.units[tix[axis]] + ("*s" if part == "s" else ""))
                    scale.append(pset.scale[tix[axis]])
                self.channels.append((sensor, axis, ch, np.array(cols, dtype=np.int64)))
        self.names, self.units = tuple(names), tuple(units)
        self.N = len(self.names)
        self.att = slice(0, 3)
        self.index = {n: i for i, n in enumerate(self.names)}
        self.scale = np.array(scale)  # SI per state unit
        self._terms = {s: [(axis, int(c)) for s_, axis, ch, cols in self.channels if s_ == s for c in cols[:-1]]
                       for s in ("accel", "gyro")}  # asked for at every rest block: computed once
        self._hash = hash(self.names)
        self._transitions: dict = {}  # dt -> drift_transition(dt)

    def __eq__(self, other) -> bool:
        return isinstance(other, Layout) and self.names == other.names

    def __hash__(self) -> int:
        return self._hash

    def cols(self, key: str) -> slice:
        """The state columns of parameter group ``key``."""
        s = self.params.slices[key]
        return slice(s.start + 3, s.stop + 3)

    @property
    def move_cols(self) -> np.ndarray:
        """The state columns a move's attitude depends on (:meth:`kfcal.models.params.ParameterSet.move_index`)."""
        return self.params.move_index() + 3

    def triad_cols(self, sensor: str) -> np.ndarray:
        """The state columns of a triad's 12 parameters (scale, bias, misalignments)."""
        return self.params.triad(sensor) + 3

    @property
    def rest_cols(self) -> np.ndarray:
        """The columns a rest's H touches: the attitude, the accelerometer and gyro triads, the extra terms
        the model has (K2, Sg: :meth:`kfcal.models.params.ParameterSet.terms_index`), then the drift
        states that add to a channel's output (:attr:`drift_rows` gives their rows)."""
        xix = self.params.terms_index()
        return np.concatenate([np.arange(3), self.triad_cols("accel"), self.triad_cols("gyro"), xix[xix >= 0] + 3,
                               [c for _, _, ch, cols in self.channels for c in cols[:-1]]]).astype(np.int64)

    @property
    def drift_rows(self) -> np.ndarray:
        """The row (0..5: accel x, y, z, gyro x, y, z) of a rest's update each drift column of
        :attr:`rest_cols` adds to."""
        return np.array([3 * (sensor == "gyro") + axis for sensor, axis, ch, cols in self.channels
                         for _ in cols[:-1]], dtype=np.int64)

    def drift_terms(self, sensor: str) -> list:
        """(axis, column) of each drift state that adds to the ``sensor`` triad's output on that axis."""
        return self._terms[sensor]

    @property
    def drift_cols(self) -> np.ndarray:
        """Every drift state's column, in order."""
        return np.array([c for *_, cols in self.channels for c in cols], dtype=np.int64)

    def drift_transition(self, dt: float):
        """(F, Q) over ``dt`` seconds on :attr:`drift_cols` (block diagonal by channel; read-only arrays,
        kept per dt: a log's rest blocks are mostly of one length, and the filter asks at every event)."""
        hit = self._transitions.get(dt)
        if hit is None:
            if len(self._transitions) >= 4096:
                self._transitions.clear()
            hit = self._transitions[dt] = self._drift_transition(dt)
            for a in hit:
                a.flags.writeable = False
        return hit

    def _drift_transition(self, dt: float):
        n = len(self.drift_cols)
        F, Q, i = np.eye(n), np.zeros((n, n)), 0
        for *_, ch, cols in self.channels:
            f, q = transition(ch, dt)
            k = len(cols)
            F[i:i + k, i:i + k], Q[i:i + k, i:i + k] = f, q
            i += k
        return F, Q

    def drift_initial(self) -> np.ndarray:
        """The drift states' covariance at the start, on :attr:`drift_cols`."""
        n = len(self.drift_cols)
        P, i = np.zeros((n, n)), 0
        for *_, ch, cols in self.channels:
            k = len(cols)
            P[i:i + k, i:i + k] = initial_covariance(ch)
            i += k
        return P

    def mean_bias(self, T: float) -> np.ndarray:
        """The map (n params x N) from the state to the parameters with each drifting bias its mean over
        a log of T seconds (B + s / T), the other parameters as they are."""
        Lm = np.zeros((self.params.n, self.N))
        Lm[np.arange(self.params.n), np.arange(self.params.n) + 3] = 1.0
        for sensor, axis, ch, cols in self.channels:
            Lm[self.params.triad(sensor)[3 + axis], cols[-1]] = 1.0 / T
        return Lm

    def reported_sigma(self, P: np.ndarray, span_s: float | None) -> np.ndarray:
        """The parameters' one-sigma as a result reports them (display units), from the state covariance
        ``P``: each drifting bias as its mean over the ``span_s`` seconds so far (B + s / T).  Not the
        constant B's alone, which the early-stop rule would misjudge: a walk's B is the bias at the start
        (its sigma settles above what the mean's reaches), a Gauss-Markov's falls as 1 / sqrt(T).
        Without drift states (or before any time has passed): the parameters' own, as they were."""
        if not self.channels or span_s is None or span_s <= 0:
            return np.sqrt(np.maximum(np.diag(P)[self.par], 0.0))
        Lm = self.mean_bias(span_s)
        return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", Lm, P, Lm), 0.0))

    def propagate_drift(self, P: np.ndarray, dt: float) -> np.ndarray:
        """``P`` with the drift states carried over ``dt`` seconds (their exact transition; the identity
        elsewhere, as the filter's); ``P`` itself when there are none."""
        if not self.channels or dt <= 0:
            return P
        F, Q = self.drift_transition(dt)
        g = self.drift_cols
        P = P.copy()
        P[g, :] = F @ P[g, :]
        P[:, g] = P[:, g] @ F.T
        P[np.ix_(g, g)] += Q
        return 0.5 * (P + P.T)

    def display(self, sensor_cols: np.ndarray) -> np.ndarray:
        """SI per state unit of ``sensor_cols``, over an arcsec (rad -> arcsec of the attitude rows)."""
        return self.scale[sensor_cols] / params.ARCSEC

    def to_data(self) -> list:
        return list(self.names)
