"""The fault policy of the rows of a log: NaN rows, duplicates, lost samples, gaps, time running back."""
from __future__ import annotations

import numba
import numpy as np

from kfcal.models.errors import KfcalError

from .imulog import SampleBuffer

GAP_FACTOR = 1.5  # a time step above 1.5 nominal intervals is a gap of missing samples
BRIDGE_MAX = 2  # gaps of up to this many missing samples are bridged by interpolation


DT_STEPS = 1000  # the nominal interval is the median of the first time steps (a followed log has no more)


class RowCleaner:
    """Turns parsed rows [time, 3 gyro, 3 accel] into samples, chunk by chunk, handling faults.

    NaN or infinite rows are dropped and counted (above ``max_bad_fraction``
    of the rows, an error); exact duplicates are dropped and counted; one or
    two lost samples are bridged by interpolation; longer gaps are recorded
    (a gap while moving restarts the attitude chain); time running backwards
    or a duplicate time with other values is an error naming the line.  The
    same object serves a whole file and a followed, growing one.
    """

    def __init__(self, path: str, form: str, max_bad_fraction: float = 0.01, raw: bool = False):
        """``raw``: keep every row as it is, in the file's units (NaN rows, duplicates, gaps: nothing
        dropped, nothing inserted, rates not made increments), for compensating a log row for row;
        only the sample interval is found."""
        self.path, self.form, self.max_bad, self.raw = path, form, max_bad_fraction, raw
        self.dt: float | None = None
        self.prev: np.ndarray | None = None  # last valid row
        self.n_out = 0  # samples emitted
        self.n_in = 0  # rows seen
        self.n_bad = 0
        self.faults: dict = {}
        self.gaps: list = []  # (sample index after the gap, missing seconds)
        self.first_bad_line: int | None = None
        self.pending: list = []  # (rows, first line) held by push() until the sample interval is known
        self.parse_scale = None  # once dt is known, rates are scaled to increments as they are parsed

    def set_dt(self, data: np.ndarray) -> None:
        t = data[np.isfinite(data).all(axis=1), 0][:DT_STEPS + 1]
        d = np.diff(t)
        d = d[d > 0]
        if not d.size:
            raise KfcalError("cannot find the sample interval from the time column", path=self.path)
        self.dt = float(np.median(d))

    def _add(self, key, n=1):
        self.faults[key] = self.faults.get(key, 0) + n

    def feed(self, data: np.ndarray, first_line: int) -> np.ndarray:
        """Clean rows whose first is file line ``first_line``; returns the sample rows (time, 6 values):
        ``data`` itself when it has no fault (the common case: no copy), else a new array."""
        if self.dt is None:
            self.set_dt(data)
        dt, path = self.dt, self.path
        n = len(data)
        if self.raw:
            self.n_in += n
            self.n_out += n
            return data
        if n:  # the common case in one pass: all finite, time steps within (0, GAP_FACTOR dt]
            finite_all, smin, smax = _scan(data, np.nan if self.prev is None else self.prev[0])
            if finite_all and smin > 0 and smax <= GAP_FACTOR * dt:
                self.n_in += n
                if smin <= smax:  # at least one step
                    self._jitter(smin, smax)
                self.prev = data[-1].copy()
                self.n_out += n
                return data
        self.n_in += n
        finite = np.isfinite(data).all(axis=1)
        n_bad = int(n - np.count_nonzero(finite))
        line = None  # file line of each row, built only when a fault needs it
        if n_bad:
            line = first_line + np.flatnonzero(finite)
            if self.first_bad_line is None:
                self.first_bad_line = int(first_line + np.flatnonzero(~finite)[0])
            self.n_bad += n_bad
            self._add("non_finite_rows", n_bad)
            data = data[finite]
        if self.n_bad > self.max_bad * max(self.n_in, 1000):
            raise KfcalError(f"{self.n_bad} of {self.n_in} rows hold NaN or infinite values (more than "
                             f"{self.max_bad:.0%}); first at this line", path=path, line=self.first_bad_line)
        if not len(data):
            return data
        if line is None:
            line = first_line + np.arange(len(data))
        ext = data if self.prev is None else np.vstack([self.prev, data])
        t = ext[:, 0]
        d = np.diff(t)
        off = 0 if self.prev is None else 1  # ext row i is data row i - off
        back = np.flatnonzero(d < 0)
        if back.size:
            k = back[0] + 1
            raise KfcalError(f"time runs backwards ({t[k - 1]!r} then {t[k]!r})", path=path, line=int(line[k - off]))
        dup = np.flatnonzero(d == 0) + 1
        if dup.size:
            same = np.all(ext[dup] == ext[dup - 1], axis=1)
            if not same.all():
                k = dup[~same][0]
                raise KfcalError("two rows with the same time but different values", path=path,
                                 line=int(line[k - off]))
            self._add("duplicate_rows", int(dup.size))
            keep = np.ones(len(ext), bool)
            keep[dup] = False
            ext = ext[keep]
            d = np.diff(ext[:, 0])
        gap_idx = np.flatnonzero(d > GAP_FACTOR * dt) + 1
        missing = np.rint(d[gap_idx - 1] / dt).astype(int) - 1
        short = (missing >= 1) & (missing <= BRIDGE_MAX)
        if short.any():
            # one or two lost samples (a dropped NaN row, a lost packet) are bridged by interpolation:
            # far better than restarting the attitude chain if the cube moves (counted, reported)
            at, vals = [], []
            for k, m in zip(gap_idx[short], missing[short]):
                for j in range(1, m + 1):
                    w = j / (m + 1)
                    at.append(k)
                    vals.append((1 - w) * ext[k - 1] + w * ext[k])
            ext = np.insert(ext, at, np.array(vals), axis=0)
            self._add("bridged_samples", int(missing[short].sum()))
            d = np.diff(ext[:, 0])
            gap_idx = np.flatnonzero(d > GAP_FACTOR * dt) + 1
        base = self.n_out - off  # global sample index of ext row 0
        for k in gap_idx:
            self.gaps.append((int(base + k), float(d[k - 1] - dt)))
        if self.gaps:
            self.faults["gaps"] = len(self.gaps)
            self.faults["missing_samples"] = int(round(sum(g for _, g in self.gaps) / dt))
        steps = d[d <= GAP_FACTOR * dt]
        if steps.size:
            self._jitter(float(steps.min()), float(steps.max()))
        out = ext[off:]
        if len(out):
            self.prev = out[-1].copy()
            self.n_out += len(out)
        return out

    def _jitter(self, smin: float, smax: float) -> None:
        """Record the largest deviation of the time steps (smallest smin, largest smax) from the nominal
        interval, when above 0.1 %."""
        jit = max(abs(smax - self.dt), abs(smin - self.dt))
        if jit > 1e-3 * self.dt:
            self.faults["timestamp_jitter_max_s"] = max(self.faults.get("timestamp_jitter_max_s", 0.0), jit)

    def clean_into(self, rows: np.ndarray, first_line: int, buf: "SampleBuffer", final: bool = False) -> int:
        """Clean rows parsed in place at the end of ``buf`` and make them increments there.

        Returns how many rows to commit (faults may drop rows or bridge lost ones)."""
        k = 0
        if len(rows):
            first = self.dt is None
            if first:
                self.set_dt(rows)
            clean = self.feed(rows, first_line)
            k = len(clean)
            if clean is not rows:  # a fault changed the rows: write them back (a bridge may need room)
                buf.reserve(k)[:] = clean
            if first and self.form == "rates" and not self.raw:  # parsed before dt was known: scale them
                buf.rows[buf.n:buf.n + k, 1:] *= self.dt
                if self.prev is not None:
                    self.prev[1:] *= self.dt
                self.parse_scale = np.array([1.0] + [self.dt] * 6)
        if final and self.dt is None:
            raise KfcalError("cannot find the sample interval from the time column", path=self.path)
        return k

    def push(self, rows: np.ndarray, first_line: int, final: bool = False) -> list:
        """Rows as they come: held until the sample interval is known (the first DT_STEPS steps, or
        all there is when ``final``), then cleaned.  Returns [(t, dtheta, dvel), ...] ready to append."""
        self.pending.append((rows, first_line))
        if self.dt is None:
            if sum(len(r) for r, _ in self.pending) <= DT_STEPS and not final:
                return []
            data = np.vstack([r for r, _ in self.pending])
            if not len(data):
                return []
            self.set_dt(data)
        out = [self.to_increments(self.feed(r, fl)) for r, fl in self.pending if len(r)]
        self.pending = []
        return out

    def to_increments(self, rows: np.ndarray):
        """(t, dtheta, dvel) of cleaned rows."""
        if self.form == "rates":
            return rows[:, 0].copy(), rows[:, 1:4] * self.dt, rows[:, 4:7] * self.dt
        return rows[:, 0].copy(), np.ascontiguousarray(rows[:, 1:4]), np.ascontiguousarray(rows[:, 4:7])


@numba.njit(cache=True, nogil=True)
def _scan(rows, prev_t):
    """(all cells finite, smallest and largest time step) of parsed rows in one pass; prev_t: the time
    before the first row (NaN if none).  A single row with no previous one has steps (inf, -inf)."""
    finite = True
    smin, smax = np.inf, -np.inf
    last = prev_t
    for i in range(rows.shape[0]):
        for j in range(rows.shape[1]):
            if not np.isfinite(rows[i, j]):
                finite = False
        t = rows[i, 0]
        if not np.isnan(last):
            d = t - last
            smin = min(smin, d)
            smax = max(smax, d)
        last = t
    return finite, smin, smax
