"""Raw IMU logs: CSV readers and writers for both forms of the conventions.

Rates:      time,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z   (s, rad/s, m/s^2)
Increments: time,dtheta_x,dtheta_y,dtheta_z,dvel_x,dvel_y,dvel_z (s, rad, m/s)
Each row is the mean (rates) or integral (increments) over the sample
interval that ends at ``time``.  In memory a log is always increments.
"""
from __future__ import annotations

import mmap
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

from kfcal.errors import KfcalError

from .csvfast import BAD_COUNT, OK, max_rows, parse_rows
from .filehash import file_digest

HEADERS = {
    "rates": ("time", "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"),
    "increments": ("time", "dtheta_x", "dtheta_y", "dtheta_z", "dvel_x", "dvel_y", "dvel_z"),
}
GAP_FACTOR = 1.5  # a time step above 1.5 nominal intervals is a gap of missing samples
BRIDGE_MAX = 2  # gaps of up to this many missing samples are bridged by interpolation


@dataclass
class ImuLog:
    """Samples of a log as increments in the sensor frame (the model's ``output``).

    t: (N,) s, end of each sample interval; dt: nominal interval, s;
    dtheta: (N, 3) rad; dvel: (N, 3) m/s.
    """

    t: np.ndarray
    dt: float
    dtheta: np.ndarray
    dvel: np.ndarray
    form: str = "increments"
    path: str = "<memory>"
    digest: str = ""
    faults: dict = field(default_factory=dict)  # counts of handled faults
    gaps: list = field(default_factory=list)  # (index after gap, missing seconds)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.dt

    @property
    def gyro_rate(self) -> np.ndarray:
        return self.dtheta / self.dt

    @property
    def accel_rate(self) -> np.ndarray:
        return self.dvel / self.dt


def _fail(msg, path, line=None):
    raise KfcalError(msg, path=path, line=line)


READ_CHUNK = 16 << 20  # bytes parsed at a time: memory holds the samples, not the whole file


def _last_newline(buf: np.ndarray, n: int) -> int:
    """Index of the last newline in buf[:n], or -1."""
    lo = n
    while lo > 0:
        lo2 = max(0, lo - 65536)
        w = np.flatnonzero(buf[lo2:lo] == 10)
        if w.size:
            return lo2 + int(w[-1])
        lo = lo2
    return -1


def read_log(path: str | Path, strict: bool = False, max_bad_fraction: float = 0.01, digest=None) -> ImuLog:
    """Read a CSV log of either form (told apart by the header), chunk by chunk.

    Non-finite rows and exact duplicate rows are dropped and counted; a
    truncated last line is dropped and counted unless ``strict``; time
    running backwards, unknown columns or non-numeric cells raise KfcalError
    naming the file and line.  Each chunk is parsed straight into the one
    (N, 7) sample array and cleaned there, so peak memory is the samples
    (seven doubles each) plus one chunk.  ``digest``: a Future of the file's
    SHA-256 (:func:`file_digest`) when the caller started it early.
    """
    p = Path(path)
    spath = str(p)
    try:
        f = open(p, "rb")
        size = os.fstat(f.fileno()).st_size
    except FileNotFoundError:
        _fail("no such file", spath)
    except OSError as e:
        _fail(f"cannot read: {e.strerror}", spath)
    with f:
        if digest is None:
            digest = file_digest(p)
        buf = np.empty(READ_CHUNK, np.uint8)
        mv = memoryview(buf)
        fill = f.readinto(mv)
        head = bytes(mv[:min(fill, 1 << 16)])
        if not fill or re.search(rb"\S", head) is None and size <= len(head):
            _fail("the file is empty", spath)
        nl = head.find(b"\n")
        header = (head if nl < 0 else head[:nl]).decode("utf-8", "replace").strip().lstrip("\ufeff")
        cols = tuple(c.strip() for c in header.split(","))
        form = next((fm for fm, h in HEADERS.items() if cols == h), None)
        if form is None:
            if all(_is_number(c) for c in cols):
                _fail("no header row (expected " + ",".join(HEADERS["rates"]) + " or the increments header)", spath, 1)
            _fail(f"unknown columns {header!r} (expected " + " or ".join(",".join(h) for h in HEADERS.values())
                  + ")", spath, 1)
        cleaner = RowCleaner(spath, form, max_bad_fraction)
        nl_head = max(1, head.count(b"\n") - 1)
        rows_est = size / max(1.0, (len(head) - nl) / nl_head)
        # rows are only backed by memory when written: a generous estimate costs nothing
        out = SampleBuffer(int(rows_est * 1.1) + max_rows(READ_CHUNK))
        lines = 1  # lines taken so far (the header)
        keep = fill - (nl + 1)
        buf[:keep] = buf[nl + 1:fill].copy()
        fill, eof = keep, False
        while True:
            if not eof and fill < len(buf):
                r = f.readinto(mv[fill:])
                eof = r == 0
                fill += r
            last = _last_newline(buf, fill)
            if last < 0:
                if eof:
                    break
                if fill == len(buf):
                    _fail(f"a line longer than {READ_CHUNK >> 20} MB", spath, lines + 1)
                continue
            body = buf[:last + 1]
            dest = out.reserve(max_rows(len(body)))
            parsed, status, line, cell, _ = parse_rows(body, 7, dest, cleaner.parse_scale)
            nrows = len(parsed)
            if status != OK:
                bad_line = body.tobytes().split(b"\n", line)[line - 1].decode("utf-8", "replace").strip()
                if status == BAD_COUNT:
                    _fail(f"wrong number of cells: {len(bad_line.split(','))} where 7 are expected", spath,
                          lines + line)
                cells = bad_line.split(",")
                _fail(f"non-numeric cell {cell} {cells[cell - 1].strip() if cell - 1 < len(cells) else ''!r}",
                      spath, lines + line)
            if nrows:
                out.commit(cleaner.clean_into(dest[:nrows], lines + 1, out))
            lines += line
            keep = fill - (last + 1)
            buf[:keep] = buf[last + 1:fill].copy()
            fill = keep
            if eof and fill == 0:
                break
        if fill and bytes(mv[:fill]).strip():  # a last line without its newline may have been cut while written
            last_line = bytes(mv[:fill]).decode("utf-8", "replace")
            fields = last_line.split(",")
            if len(fields) == 7 and all(_is_number(x) for x in fields):
                dest = out.reserve(1)
                dest[0] = np.array([float(x) for x in fields]) * (1.0 if cleaner.parse_scale is None
                                                                   else cleaner.parse_scale)
                out.commit(cleaner.clean_into(dest[:1], lines + 1, out))
            elif strict:
                _fail(f"truncated last line {last_line!r}", spath, lines + 1)
            else:
                cleaner.faults["truncated_last_line"] = 1
        out.commit(cleaner.clean_into(out.reserve(0)[:0], lines + 1, out, final=True))
        try:
            sha = digest.result()
        except OSError as e:
            _fail(f"cannot read: {e.strerror}", spath)
    if out.n == 0:
        _fail("the file has a header but no samples", spath, 2)
    if out.n < 2:
        _fail("fewer than two valid samples", spath)
    t, g, a = out.arrays()
    return ImuLog(t, cleaner.dt, g, a, form, spath, sha, cleaner.faults, cleaner.gaps)


class SampleBuffer:
    """The samples as one growing (cap, 7) array [t, dtheta, dvel] (rows parsed in place; doubled if short).

    ``reserve(k)`` gives the free rows for k more (growing if needed), ``commit(k)`` takes k of them;
    ``arrays()`` gives (t, dtheta, dvel) as views of the rows (no copy).  The rows live in an
    anonymous memory map, so that ``release(i0, i1)`` can hand rows no longer needed back to the
    system (a followed log drops its finished rests) while every index stays valid.
    """

    def __init__(self, cap: int):
        self.n, self.released = 0, []  # released: sorted [i0, i1) ranges
        self._mm, self.rows = self._new(max(cap, 16))

    @staticmethod
    def _new(cap: int):
        # pages are only backed once written: a generous capacity costs no memory
        mm = mmap.mmap(-1, cap * 56)
        return mm, np.frombuffer(mm, dtype=np.float64).reshape(cap, 7)

    def reserve(self, k: int) -> np.ndarray:
        if self.n + k > len(self.rows):
            mm, new = self._new(2 * (self.n + k))
            for a, b in self._kept(0, self.n):  # released rows are not copied (nor touched)
                new[a:b] = self.rows[a:b]
            self._mm, self.rows = mm, new
        return self.rows[self.n:self.n + k]

    def _kept(self, i0: int, i1: int):
        a = i0
        for r0, r1 in self.released:
            if r0 > a:
                yield a, min(r0, i1)
            a = max(a, r1)
        if a < i1:
            yield a, i1

    def release(self, i0: int, i1: int) -> None:
        """Give the rows [i0, i1) back (whole pages inside the range); they must not be read again."""
        page = mmap.PAGESIZE
        b0, b1 = -(-i0 * 56 // page) * page, (i1 * 56 // page) * page
        if b1 <= b0 or not hasattr(mmap, "MADV_DONTNEED"):
            return
        self._mm.madvise(mmap.MADV_DONTNEED, b0, b1 - b0)
        self.released.append((i0, i1))
        self.released.sort()

    def commit(self, k: int) -> None:
        self.n += k

    def kept(self) -> int:
        """Rows held in memory (not released)."""
        return self.n - sum(b - a for a, b in self.released)

    def add(self, t, g, a):
        dest = self.reserve(len(t))
        dest[:, 0], dest[:, 1:4], dest[:, 4:7] = t, g, a
        self.n += len(t)

    def arrays(self):
        r = self.rows[:self.n]
        return r[:, 0], r[:, 1:4], r[:, 4:7]


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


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

    def __init__(self, path: str, form: str, max_bad_fraction: float = 0.01):
        self.path, self.form, self.max_bad = path, form, max_bad_fraction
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
            if first and self.form == "rates":  # parsed before dt was known: scale them (and the last row)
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


def write_log(path: str | Path, log: ImuLog, form: str | None = None) -> None:
    """Write a log as CSV in ``form`` ("rates" or "increments"), full double precision."""
    form = form or log.form
    g, a = log.dtheta, log.dvel
    if form == "rates":
        g, a = g / log.dt, a / log.dt
    data = np.column_stack([log.t, g, a])
    header = ",".join(HEADERS[form])
    tmp = Path(str(path) + ".part")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(header + "\n")
        np.savetxt(f, data, fmt="%.17g", delimiter=",")
    tmp.replace(path)


SPIKE_K = 20.0  # a sample this many robust sigmas off its neighbours' fit is a glitch
SPIKE_STAT_SAMPLES = 20000  # the robust sigma of the spike test comes from the log's first samples


def spike_limits(log: ImuLog) -> tuple[np.ndarray, np.ndarray]:
    """The spike test's limits (gyro, accel increments): SPIKE_K robust sigmas of the cubic-fit residual,
    from the first SPIKE_STAT_SAMPLES samples (so a followed log gets the same as the whole file)."""
    out = []
    for x in (log.dtheta[:SPIKE_STAT_SAMPLES], log.dvel[:SPIKE_STAT_SAMPLES]):
        r = x[2:-2] - (-x[:-4] + 4 * x[1:-3] + 4 * x[3:-1] - x[4:]) / 6.0
        sig = np.median(np.abs(r), axis=0) * 1.4826 if len(r) else np.zeros(3)
        out.append(np.where(sig > 0, sig, np.finfo(float).tiny) * SPIKE_K)
    return out[0], out[1]


def repair_spikes(log: ImuLog, i0: int = 0, i1: int | None = None, limits=None) -> int:
    """Replace isolated one-sample glitches of the outputs by the cubic fit of their neighbours.

    A sample is a glitch when, on some channel, its deviation from the cubic
    through samples k-2, k-1, k+1, k+2 exceeds SPIKE_K robust sigmas (of that
    deviation) and four times the local curvature on either side, and its
    second differences have a spike's +1, -2, +1 pattern (so it is not
    motion: a tumble is smooth at the sample rate, a rate ramp that stops
    makes a kink with one second difference, a real knock rings over
    several samples).  A glitch corrupts the whole
    row, so all six channels of that sample are replaced.  Samples
    [i0, i1) are examined (each needs three neighbours on either side).
    Returns the number of samples repaired (counted in the result).
    """
    n = len(log)
    i1 = n if i1 is None else i1
    lo, hi = max(3, i0), min(n - 3, i1)
    if hi <= lo:
        return 0
    limits = limits or spike_limits(log)
    k = _flag(log.dtheta, log.dvel, limits[0], limits[1], lo, hi)
    for x in (log.dtheta, log.dvel):
        x[k] = (-x[k - 2] + 4 * x[k - 1] + 4 * x[k + 1] - x[k + 2]) / 6.0
    return int(k.size)


@numba.njit(cache=True, nogil=True)
def _flag(g, a, lim_g, lim_a, lo, hi):
    """Indices in [lo, hi) of samples that are glitches on some channel of g or a (see repair_spikes).
    Both triads in one pass: the samples are read once (this is memory-bound)."""
    hit = np.empty(16, np.int64)
    nh = 0
    for k in range(lo, hi):
        glitch = False
        for j in range(3):
            glitch = _glitch(g, k, j, lim_g[j]) or glitch
            glitch = _glitch(a, k, j, lim_a[j]) or glitch
        if glitch:
            if nh == hit.shape[0]:
                hit = doubled(hit)
            hit[nh] = k
            nh += 1
    return hit[:nh]


@numba.njit(cache=True, nogil=True, inline="always")
def _glitch(x, k, j, lim):
    """Is x[k, j] a one-sample glitch: off the cubic through its neighbours by more than lim, four
    times the curvature either side, with a spike's second differences?"""
    r = abs(x[k, j] - (-x[k - 2, j] + 4.0 * x[k - 1, j] + 4.0 * x[k + 1, j] - x[k + 2, j]) / 6.0)
    if r <= lim:
        return False
    c1 = abs(x[k - 3, j] - 2.0 * x[k - 2, j] + x[k - 1, j])
    c2 = abs(x[k + 1, j] - 2.0 * x[k + 2, j] + x[k + 3, j])
    # a spike's second differences go +1, -2, +1 around it; a kink of the motion (a rate ramp that
    # ends) has one second difference only.  (A spike s: r = s, second differences s, -2s, s.)
    d0 = x[k - 1, j] - 2.0 * x[k, j] + x[k + 1, j]
    dm = x[k - 2, j] - 2.0 * x[k - 1, j] + x[k, j]
    dp = x[k, j] - 2.0 * x[k + 1, j] + x[k + 2, j]
    pattern = dm * d0 < 0.0 and dp * d0 < 0.0 and abs(d0) > r and min(abs(dm), abs(dp)) > 0.5 * r
    return r > 4.0 * max(c1, c2) and pattern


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


@numba.njit(cache=True, nogil=True)
def doubled(a):
    """a copied into an array twice as long (the numba kernels that collect indices or runs)."""
    out = np.empty(2 * a.shape[0], a.dtype)
    out[:a.shape[0]] = a
    return out
