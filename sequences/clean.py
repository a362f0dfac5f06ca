"""The fault policy of the rows of a log (NaN rows, duplicates, lost samples, gaps, time running back)
and its time base (the sample interval from a fit of the stamps against the sample count).

The time base (conventions, "Logs in other formats"): a preliminary interval from the first
``DT_ROWS`` rows (the fault rules and the scaling of rates need one at once), then the least-squares
fit of every stamp against its sample index, each run between gaps with its own offset, accumulated as
the rows come (a followed log gives its samples back, not its fit).  Its slope is the interval; what
the stamps show of the clock (its resolution, the jitter about the fit, equal stamps) is reported.
"""
from __future__ import annotations

import math

import numpy as np

from kfcal.models.errors import KfcalError
from kfcal.models.jit import helper, kernel

from .samples import SampleBuffer

GAP_FACTOR = 1.5  # a time step above 1.5 intervals (plus the clock's rounding) is a gap of missing samples
BRIDGE_MAX = 2  # gaps of up to this many missing samples are bridged by interpolation
DT_ROWS = 2000  # rows of the preliminary interval (a followed log needs one before it has more)
TICK_DIVISORS = 32  # the clock's resolution is sought down to the smallest step / 32
TICK_TOLERANCE = 0.02  # every step within 2 % of the resolution of a whole multiple of it
COARSE_TICK = 0.5  # a clock this coarse (resolution / interval) cannot separate consecutive samples:
# equal consecutive stamps are then expected and accepted
JITTER_REPORT = 1e-3  # time-step deviations above 0.1 % of the interval (beyond the clock's rounding) are reported
RESCALE_TOL = 1e-12  # the final fit's interval within this of the preliminary one: the rates are not rescaled
RATE_GIVEN_TOL = 1e-3  # a given rate_hz this far from the stamps' fit is reported


def clock_tick(steps: np.ndarray) -> float:
    """The clock's resolution seen in positive time steps: the largest fraction (1 .. 1/TICK_DIVISORS) of
    the smallest step of which every step is a whole multiple, or 0 when none is (jittered stamps).
    A regular clock (every step the same) shows its interval."""
    s = steps[steps > 0]
    if not s.size:
        return 0.0
    smin = float(s.min())
    for j in range(1, TICK_DIVISORS + 1):
        k = s / (smin / j)
        if np.all(np.abs(k - np.rint(k)) < TICK_TOLERANCE):
            return smin / j
    return 0.0


class ClockFit:
    """The least-squares fit of the stamps against the sample index, one offset per run between gaps and
    one slope (the interval), accumulated chunk by chunk (residuals against a fixed reference interval
    keep the sums small and exact)."""

    def __init__(self, dt_ref: float):
        self.dt_ref = dt_ref
        self.open = np.zeros(6)
        self.closed = np.zeros(5)
        self.t0 = np.nan

    def scan(self, rows: np.ndarray, prev_t: float, breaks=None):
        """:func:`_scan` of parsed rows with their stamps taken into the fit (``breaks``: see there).
        Returns (finite, smallest step, largest step); :meth:`commit` keeps the fit's new state (rows
        that are not emitted as they are are not committed, and their clean output is scanned again)."""
        self._trial = (self.open.copy(), self.closed.copy())
        finite, smin, smax, t0 = _scan(rows, prev_t, np.zeros(0, np.int64) if breaks is None else breaks,
                                       self.dt_ref, self._trial[0], self._trial[1], self.t0)
        self._trial += (t0,)
        return finite, smin, smax

    def commit(self) -> None:
        self.open, self.closed, self.t0 = self._trial

    def add(self, rows: np.ndarray, breaks) -> None:
        """Clean rows (emitted, consecutive but for the gaps before the indices in ``breaks``) into the fit."""
        if len(rows):
            self.scan(rows, np.nan, np.asarray(breaks, np.int64))
            self.commit()

    def result(self):
        """(interval s, rms residual s, samples, runs); the interval is None with too few samples."""
        s = self.closed.copy()
        _close_run(self.open, s)  # the open run closed into a copy
        s_nn, s_nr, s_rr, n, runs = s
        if s_nn <= 0 or n < runs + 2:
            return None, None, int(n), int(runs)
        b = s_nr / s_nn
        rss = max(s_rr - s_nr * b, 0.0)
        dof = n - runs - 1
        return self.dt_ref + b, float(np.sqrt(rss / dof)) if dof > 0 else 0.0, int(n), int(runs)


class TemperatureTrack:
    """The temperature column reduced to sums over bins of BIN samples (by sample index), so that a
    followed log that gives its samples back still knows each position's mean and the run's range."""

    BIN = 64

    def __init__(self):
        self.sums = np.zeros(0)
        self.counts = np.zeros(0)
        self.lo, self.hi = np.inf, -np.inf

    def add(self, i0: int, temp: np.ndarray) -> None:
        ok = np.isfinite(temp)
        if not ok.any():
            return
        b = (i0 + np.flatnonzero(ok)) // self.BIN
        v = temp[ok]
        need = int(b[-1]) + 1
        if need > len(self.sums):
            grow = max(need, 2 * len(self.sums))
            self.sums = np.concatenate([self.sums, np.zeros(grow - len(self.sums))])
            self.counts = np.concatenate([self.counts, np.zeros(grow - len(self.counts))])
        b0 = int(b[0])
        self.sums[b0:need] += np.bincount(b - b0, weights=v)
        self.counts[b0:need] += np.bincount(b - b0)
        self.lo, self.hi = min(self.lo, float(v.min())), max(self.hi, float(v.max()))

    def mean(self, i0: int, i1: int) -> float | None:
        """Mean over samples [i0, i1) (bins that overlap them)."""
        a, b = i0 // self.BIN, min(len(self.sums), (max(i1, i0 + 1) - 1) // self.BIN + 1)
        c = self.counts[a:b].sum()
        return float(self.sums[a:b].sum() / c) if c else None

    def run(self) -> dict | None:
        c = self.counts.sum()
        if not c:
            return None
        return {"min": self.lo, "mean": float(self.sums.sum() / c), "max": self.hi}


class RowCleaner:
    """Turns parsed rows [time, 3 gyro, 3 accel (, temperature)] into samples, chunk by chunk, handling
    faults, and fits the time base.

    NaN or infinite rows are dropped and counted (above ``max_bad_fraction``
    of the rows, an error; a missing temperature alone does not drop a row);
    exact duplicates are dropped and counted (but on a clock coarser than the
    interval, where equal stamps are routine: samples); one or two lost samples are
    bridged by interpolation; longer gaps are recorded (a gap while moving
    restarts the attitude chain); time running backwards is an error naming
    the line; equal consecutive stamps with different values are consecutive
    samples on a clock too coarse to tell them apart (resolution at least half
    the interval), else an error.  The same object serves a whole file and a
    followed, growing one.

    ``rate_mask``: which of the six sensor columns hold rates (made increments by dt); ``rate_hz``: the
    [log] table's rate (overrides the stamps' fit, which is still made and reported).
    """

    def __init__(self, path: str, rate_mask=(True,) * 6, max_bad_fraction: float = 0.01,
                 rate_hz: float | None = None, has_time: bool = True, width: int = 7, raw: bool = False):
        """``raw``: keep every row as it is (NaN rows, duplicates, gaps: nothing dropped, nothing inserted),
        for compensating a log row for row; only the (preliminary) sample interval is found."""
        self.path, self.max_bad, self.raw = path, max_bad_fraction, raw
        self.rate_mask = np.asarray(rate_mask, bool)
        self.rate_given, self.has_time, self.width = rate_hz, has_time, width
        self.dt: float | None = None  # the interval the samples are scaled with (preliminary, then final)
        self.prev: np.ndarray | None = None  # last valid row
        self.n_out = 0  # samples emitted
        self.n_in = 0  # rows seen
        self.n_bad = 0
        self.faults: dict = {}
        self.gaps: list = []  # (sample index after the gap, missing seconds)
        self.first_bad_line: int | None = None
        self.pending: list = []  # (rows, first line) held by push() until the sample interval is known
        self.tick = 0.0  # the clock's resolution (0: none seen)
        self.spread = 0.0  # the largest deviation of the first steps from the interval (the clock's rounding)
        self.coarse = False  # equal consecutive stamps accepted
        self.equal_stamps = 0
        self.routine = False  # equal stamps expected (a clock coarser than the interval)
        self.equal_rows_kept = 0  # identical rows on such a clock: samples
        self.step_range = [np.inf, -np.inf]  # of the steps that are not gaps
        self.clock: ClockFit | None = None
        self.temps = TemperatureTrack() if width > 7 else None
        self.time_base: dict = {}
        self.quanta: np.ndarray | None = None  # the outputs' quanta (spikes.output_quanta), once known

    # -- the preliminary interval ----------------------------------------------------------------
    def set_dt(self, data: np.ndarray) -> None:
        """The interval from the first rows: their mean step with gaps left out (iterated: a gap is a step
        above GAP_FACTOR intervals), or the given rate; the clock's resolution and rounding."""
        rows = data[np.isfinite(data[:, :7]).all(axis=1)][:DT_ROWS + 1]
        if len(rows) > 1:  # exact duplicates are not samples
            rows = rows[np.concatenate([[True], np.any(rows[1:] != rows[:-1], axis=1)])]
        d = np.diff(rows[:, 0])
        d = d[d >= 0]  # time running backwards is the cleaner's error, with its line
        if not d.size or (d.max() <= 0 and not self.rate_given):
            raise KfcalError("cannot find the sample interval from the time column (fewer than two distinct "
                             "stamps at its start)", path=self.path)
        self.tick = clock_tick(d) if self.has_time else 0.0
        if self.rate_given:
            dt = 1.0 / self.rate_given
        else:
            dt = float(d.sum() / len(d))
            for _ in range(20):
                # a clock coarser than the interval steps by whole ticks (0 or 1 ms at 2 kHz): not gaps
                slack = self.tick if self.tick > (1 + TICK_TOLERANCE) * dt else 0.0
                keep = d <= GAP_FACTOR * dt + slack
                new = float(d[keep].sum() / keep.sum()) if keep.any() else dt
                if new == dt or new <= 0:
                    break
                dt = new
        self.dt = dt
        self.coarse = self.tick >= COARSE_TICK * dt
        # a clock coarser than the interval: equal stamps are routine, and identical rows (quantized outputs
        # at rest) are two samples as likely as one repeated, so they are kept: one sample lost or added
        # shifts every later stamp against the count, and the fit's rate by about 1.5 / N
        self.routine = self.tick > (1 + TICK_TOLERANCE) * dt
        slack = self.tick if self.routine else 0.0
        steps = d[(d > 0) & (d <= GAP_FACTOR * dt + slack)]
        self.spread = float(np.abs(steps - dt).max()) if steps.size and self.has_time else 0.0
        self.clock = ClockFit(dt)

    @property
    def gap_threshold(self) -> float:
        return GAP_FACTOR * self.dt + self.spread

    def _add(self, key, n=1):
        self.faults[key] = self.faults.get(key, 0) + n

    def _emitted(self, out: np.ndarray, breaks) -> None:
        """Clean rows leave: into the clock fit (unless scanned into it already) and the temperature track."""
        if breaks is None:
            self.clock.commit()
        else:
            self.clock.add(out, breaks)
        if self.temps is not None:
            self.temps.add(self.n_out, out[:, 7])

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
        if n:  # the common case in one pass: all finite, time steps within (0, gap threshold]
            finite_all, smin, smax = self.clock.scan(data, np.nan if self.prev is None else self.prev[0])
            if finite_all and smin > 0 and smax <= self.gap_threshold:
                self.n_in += n
                if smin <= smax:  # at least one step
                    self.step_range = [min(self.step_range[0], smin), max(self.step_range[1], smax)]
                self._emitted(data, None)
                self.prev = data[-1].copy()
                self.n_out += n
                return data
        self.n_in += n
        finite = np.isfinite(data[:, :7]).all(axis=1)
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
            if not same.all() and not self.coarse:
                k = dup[~same][0]
                raise KfcalError("two rows with the same time but different values (the clock resolves the "
                                 "interval, so this is not a coarse clock's rounding)", path=path,
                                 line=int(line[k - off]))
            if self.routine:
                self.equal_rows_kept += int(same.sum())
                same[:] = False
            self.equal_stamps += int((~same).sum())
            if same.any():
                self._add("duplicate_rows", int(same.sum()))
                keep = np.ones(len(ext), bool)
                keep[dup[same]] = False
                ext = ext[keep]
                d = np.diff(ext[:, 0])
        thr = self.gap_threshold
        gap_idx = np.flatnonzero(d > thr) + 1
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
            gap_idx = np.flatnonzero(d > thr) + 1
        base = self.n_out - off  # global sample index of ext row 0
        for k in gap_idx:
            self.gaps.append((int(base + k), float(d[k - 1] - dt)))
        if self.gaps:
            self.faults["gaps"] = len(self.gaps)
            self.faults["missing_samples"] = int(round(sum(g for _, g in self.gaps) / dt))
        steps = d[d <= thr]
        if steps.size:
            self.step_range = [min(self.step_range[0], float(steps.min())), max(self.step_range[1], float(steps.max()))]
        out = ext[off:]
        if len(out):
            self._emitted(out, gap_idx - off)
            self.prev = out[-1].copy()
            self.n_out += len(out)
        return out

    def clean_into(self, rows: np.ndarray, first_line: int, buf: SampleBuffer, final: bool = False) -> int:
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
            if first:  # parsed before dt was known: scale the rates (and the last row)
                for c in np.flatnonzero(self.rate_mask) + 1:
                    buf.rows[buf.n:buf.n + k, c] *= self.dt
                    if self.prev is not None:
                        self.prev[c] *= self.dt
        if final and self.dt is None:
            raise KfcalError("cannot find the sample interval from the time column", path=self.path)
        return k

    def scaled_factor(self, layout) -> np.ndarray | None:
        """The parser's factors once the interval is known (rates made increments as parsed)."""
        return None if self.dt is None else layout.scaled_factor(self.dt)

    def push(self, rows: np.ndarray, first_line: int, final: bool = False) -> list:
        """Rows as they come: held until the sample interval is known (the first DT_ROWS steps, or
        all there is when ``final``), then cleaned.  Returns [(t, dtheta, dvel, temperature), ...] ready
        to append."""
        self.pending.append((rows, first_line))
        if self.dt is None:
            if sum(len(r) for r, _ in self.pending) <= DT_ROWS and not final:
                return []
            data = np.vstack([r for r, _ in self.pending])
            if not len(data):
                return []
            self.set_dt(data)
        out = [self.to_increments(self.feed(r, fl)) for r, fl in self.pending if len(r)]
        self.pending = []
        return out

    def to_increments(self, rows: np.ndarray):
        """(t, dtheta, dvel, temperature or None) of cleaned rows."""
        v = rows[:, 1:7] * np.where(self.rate_mask, self.dt, 1.0)
        return (rows[:, 0].copy(), np.ascontiguousarray(v[:, :3]), np.ascontiguousarray(v[:, 3:]),
                rows[:, 7].copy() if rows.shape[1] > 7 else None)

    def refine(self, t: np.ndarray) -> float:
        """The interval refitted to the stamps ``t`` of the first samples (a followed log, before anything is
        derived from them: far closer to the final fit than the first rows' mean step on a coarse clock;
        the same samples however the log came in pieces, so that a resumed run gets the same).  Returns
        the factor the rate columns must be multiplied by (1.0: nothing to do)."""
        if not self.has_time or self.rate_given or self.clock is None:
            return 1.0
        fit = ClockFit(self.dt)
        rows = np.zeros((len(t), 7))
        rows[:, 0] = t
        fit.add(rows, [k for k, _ in self.gaps if k < len(t)])
        dt_fit = fit.result()[0]
        if not dt_fit or dt_fit <= 0:
            return 1.0
        rho = dt_fit / self.dt
        if abs(rho - 1.0) <= RESCALE_TOL:
            return 1.0
        self.dt = dt_fit
        return rho

    # -- the end: the time base ------------------------------------------------------------------
    def finish(self) -> float:
        """Fit the time base over all samples; returns the factor (final interval / the one the rates were
        scaled with) by which the rate columns must be multiplied (1.0: nothing to do).  Sets ``dt``,
        ``time_base`` and the jitter fault."""
        if self.clock is None:
            return 1.0
        used = self.dt
        dt_fit, rms, n, runs = self.clock.result()
        tb: dict = {}
        if not self.has_time:
            tb = {"source": "given", "rate_hz": self.rate_given, "time_column": False,
                  "note": "no time column: the sample times are the sample count over rate_hz"}
            self.time_base = tb
            return 1.0
        fit_rate = 1.0 / dt_fit if dt_fit else None
        if self.rate_given:
            dt = 1.0 / self.rate_given
            tb = {"source": "given", "rate_hz": self.rate_given, "rate_hz_fit": fit_rate}
            if fit_rate and abs(fit_rate * dt - 1.0) > RATE_GIVEN_TOL:
                tb["warning"] = (f"the stamps fit {fit_rate:.6g} Hz, [log] rate_hz says {self.rate_given:g} Hz "
                                 "(rate_hz is used)")
        else:
            dt = dt_fit if dt_fit else used
            tb = {"source": "fit" if dt_fit else "preliminary", "rate_hz": 1.0 / dt}
        visible = self.tick > 0 and abs(self.tick - dt) > TICK_TOLERANCE * dt  # steps vary by whole ticks
        tb.update({
            "fit_samples": n, "fit_runs": runs,
            "jitter_rms_s": rms,  # about the fit: the clock's rounding and any jitter
            "clock_resolution_s": self.tick if visible else None,
            "rounding_rms_s": self.tick / np.sqrt(12.0) if visible and self.tick < dt else None,
            "regular": bool(self.tick > 0 and not visible),  # every step of the first rows one interval
            "step_min_s": float(self.step_range[0]) if np.isfinite(self.step_range[0]) else None,
            "step_max_s": float(self.step_range[1]) if np.isfinite(self.step_range[1]) else None,
            "equal_stamps_accepted": bool(self.coarse),
            "equal_stamps": int(self.equal_stamps),
            "equal_rows_kept": int(self.equal_rows_kept),  # identical rows taken as samples (routine equal stamps)
        })
        if np.isfinite(self.step_range[0]):  # deviations of the steps beyond what the clock's rounding explains
            dev = max(abs(self.step_range[1] - dt), abs(self.step_range[0] - dt))
            if dev > (self.tick if visible else 0.0) + JITTER_REPORT * dt:
                self.faults["timestamp_jitter_max_s"] = float(dev)
        self.time_base = tb
        self.dt = dt
        rho = dt / used
        return 1.0 if abs(rho - 1.0) <= RESCALE_TOL else rho


def _close_run(open_, closed):
    """A run's end: its centred sums and its samples added to ``closed`` [S_nn, S_nr, S_rr, samples,
    runs] from ``open_`` [count, n, r, n^2, n r, r^2] (:func:`_scan`); nothing for a run of none."""
    c = open_[0]
    if c > 0:
        closed[0] += open_[3] - open_[1] * open_[1] / c
        closed[1] += open_[4] - open_[1] * open_[2] / c
        closed[2] += open_[5] - open_[2] * open_[2] / c
        closed[3] += c
        closed[4] += 1


_close_run_k = helper(_close_run, cache=True, nogil=True, inline="always")  # _scan's (compiled into it)


@kernel("f8[:, ::1] f8 i8[::1] f8 f8[::1] f8[::1] f8", cache=True, nogil=True)
def _scan(rows, prev_t, breaks, dt_ref, open_, closed, t0):
    """One pass over parsed rows [t, 6 outputs, ...]: are the seven cells all finite, the smallest and
    largest time step (prev_t: the time before the first row, NaN if none; a single row with no previous
    one has steps (inf, -inf)), and the stamps accumulated into the clock fit as consecutive samples, a
    new run starting at each index in ``breaks`` (a gap before it).  A run's sums [count, n, r, n^2,
    n r, r^2] (n its sample index, r = t - t0 - n dt_ref) stay open across calls; a finished run adds
    its centred sums to ``closed`` [S_nn, S_nr, S_rr, samples, runs].  Returns (finite, smin, smax, the
    open run's t0)."""
    finite = True
    smin, smax = np.inf, -np.inf
    last = prev_t
    nb = 0
    for i in range(rows.shape[0]):
        for j in range(7):
            if not math.isfinite(rows[i, j]):
                finite = False
        t = rows[i, 0]
        if not math.isnan(last):
            d = t - last
            smin = min(smin, d)
            smax = max(smax, d)
        last = t
        new = math.isnan(t0)
        if nb < breaks.shape[0] and breaks[nb] == i:
            nb += 1
            new = True
        if new:
            _close_run_k(open_, closed)
            for k in range(6):
                open_[k] = 0.0
            t0 = t
        n = open_[0]
        r = t - t0 - n * dt_ref
        open_[0] += 1.0
        open_[1] += n
        open_[2] += r
        open_[3] += n * n
        open_[4] += n * r
        open_[5] += r * r
    return finite, smin, smax, t0
