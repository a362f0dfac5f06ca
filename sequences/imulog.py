"""The log type: samples of a raw IMU log as increments in the sensor frame, in one growing array.

Logs come in two forms (conventions, "Files"): rates, the mean over each sample interval, and
increments, the integral over it.  In memory a log is always increments.
"""
from __future__ import annotations

import mmap
from dataclasses import dataclass, field

import numpy as np

HEADERS = {
    "rates": ("time", "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"),
    "increments": ("time", "dtheta_x", "dtheta_y", "dtheta_z", "dvel_x", "dvel_y", "dvel_z"),
}


@dataclass
class ImuLog:
    """Samples of a log as increments in the sensor frame (the model's ``output``).

    t: (N,) s, end of each sample interval; dt: the interval, s (a fit of the stamps over the whole log,
    or the given rate: ``time_base`` says which and what the clock showed); dtheta: (N, 3) rad;
    dvel: (N, 3) m/s; temperature: (N,) degC or None; form: "rates", "increments" (what the file
    held) or "mixed".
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
    temperature: np.ndarray | None = None
    time_base: dict = field(default_factory=dict)
    temps: object = None  # a TemperatureTrack (per-position means that outlive released samples)
    quanta: np.ndarray | None = None  # (6,) output quanta [gyro, accel] in increments, 0: none (spikes.py)
    log_format: str = ""  # where the format came from
    pauses: list = field(default_factory=list)  # (t0 s, t1 s, deg from the nearest position): rests in moves
    short_rests: list = field(default_factory=list)  # (t0 s, t1 s): rests too short to be positions (static.py)
    digest_future: object = field(default=None, repr=False, compare=False)  # the hash still running (filehash)

    def __post_init__(self):
        if self.temperature is not None and self.temps is None:  # a log made in memory
            from .clean import TemperatureTrack

            self.temps = TemperatureTrack()
            self.temps.add(0, np.asarray(self.temperature, dtype=float))

    def __len__(self) -> int:
        return len(self.t)

    def sha256(self) -> str:
        """The file's SHA-256 (hex; "" for a log made in memory), waiting for its hash if that is still
        running: it runs beside the filter, at low priority (:func:`kfcal.sequences.filehash.file_digest`)."""
        if self.digest_future is not None:
            try:
                self.digest = self.digest_future.result()
            except OSError as e:
                from kfcal.models.errors import KfcalError

                raise KfcalError(f"cannot read: {e.strerror}", path=self.path) from None
            self.digest_future = None
        return self.digest

    def __getstate__(self):  # a Future does not pickle: its digest does
        self.sha256()
        return self.__dict__

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.dt

    @property
    def gyro_rate(self) -> np.ndarray:
        return self.dtheta / self.dt

    @property
    def accel_rate(self) -> np.ndarray:
        return self.dvel / self.dt

    def temperature_of(self, i0: int, i1: int) -> float | None:
        """Mean temperature over samples [i0, i1), degC (None without a temperature column)."""
        return None if self.temps is None else self.temps.mean(i0, i1)

    def temperature_range(self) -> dict | None:
        """{"min", "mean", "max"} of the run, degC (None without a temperature column)."""
        return None if self.temps is None else self.temps.run()

    @classmethod
    def from_arrays(cls, t=None, gyro=None, accel=None, *, gyro_unit: str, accel_unit: str,
                    rate_hz: float | None = None, temperature=None, time_unit: str = "s",
                    max_bad_fraction: float = 0.01, name: str = "<arrays>") -> "ImuLog":
        """A log from arrays, for a user with their own reader: ``gyro``, ``accel`` (N, 3) in the sensor
        axes, in the [log] table's units (conventions: the unit says rates or increments, e.g.
        "deg/s", "arcsec", "g", "m/s"); ``t`` (N,) stamps in ``time_unit`` (None: the sample count over
        ``rate_hz``); ``rate_hz``: the rate (required without t; with t it overrides the stamps' fit,
        which is still reported); ``temperature`` (N,) degC.  The rows go through the same fault policy
        and time base as a file's (NaN rows, duplicates, gaps; the fit of the stamps)."""
        from kfcal.models.errors import KfcalError

        from .clean import RowCleaner
        from .formats import TIME_UNITS, parse_log_table

        g = np.asarray(gyro, dtype=float)
        a = np.asarray(accel, dtype=float)
        if g.ndim != 2 or g.shape[1] != 3 or a.shape != g.shape:
            raise KfcalError(f"gyro and accel must both be (N, 3) arrays, got {g.shape} and {a.shape}", path=name)
        n = len(g)
        if n < 2:
            raise KfcalError("fewer than two samples", path=name)
        tbl = {"gyro": {"columns": [1, 2, 3], "unit": gyro_unit}, "accel": {"columns": [4, 5, 6], "unit": accel_unit},
               "header": False}
        if rate_hz is not None:
            tbl["rate_hz"] = rate_hz
        if t is not None:
            tbl["time"] = {"column": 7, "unit": time_unit}
        fmt = parse_log_table(tbl, name, source="arrays")
        width = 8 if temperature is not None else 7
        rows = np.empty((n, width))
        if t is not None:
            tt = np.asarray(t, dtype=float)
            if tt.shape != (n,):
                raise KfcalError(f"t must be ({n},), got {tt.shape}", path=name)
            rows[:, 0] = tt * TIME_UNITS[time_unit]
        else:
            rows[:, 0] = np.arange(1, n + 1) / rate_hz
        rows[:, 1:4] = g * (fmt.gyro.factor * fmt.gyro.scale)
        rows[:, 4:7] = a * (fmt.accel.factor * fmt.accel.scale)
        if temperature is not None:
            tc = np.asarray(temperature, dtype=float)
            if tc.shape != (n,):
                raise KfcalError(f"temperature must be ({n},), got {tc.shape}", path=name)
            rows[:, 7] = tc
        mask = [fmt.gyro.is_rate] * 3 + [fmt.accel.is_rate] * 3
        cleaner = RowCleaner(name, mask, max_bad_fraction, rate_hz, t is not None, width)
        buf = SampleBuffer(n + 16, width)
        buf.reserve(n)[:] = rows
        buf.commit(cleaner.clean_into(buf.rows[:n], 1, buf, final=True))
        buf.rescale(cleaner.finish(), mask)
        return buf.log(cleaner, fmt.form, name, "", "arrays")
class SampleBuffer:
    """The samples as one growing (cap, width) array [t, dtheta, dvel(, temperature)] (rows parsed in place;
    doubled if short).

    ``reserve(k)`` gives the free rows for k more (growing if needed), ``commit(k)`` takes k of them;
    ``arrays()`` gives (t, dtheta, dvel) as views of the rows (no copy).  The rows live in an
    anonymous memory map, so that ``release(i0, i1)`` can hand rows no longer needed back to the
    system (a followed log drops its finished rests) while every index stays valid.
    """

    def __init__(self, cap: int, width: int = 7):
        self.n, self.released, self.width = 0, [], width
        self._mm, self.rows = self._new(max(cap, 16))

    def _new(self, cap: int):
        # pages are only backed once written: a generous capacity costs no memory
        mm = mmap.mmap(-1, cap * 8 * self.width)
        return mm, np.frombuffer(mm, dtype=np.float64).reshape(cap, self.width)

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
        page, row = mmap.PAGESIZE, 8 * self.width
        b0, b1 = -(-i0 * row // page) * page, (i1 * row // page) * page
        if b1 <= b0 or not hasattr(mmap, "MADV_DONTNEED"):
            return
        self._mm.madvise(mmap.MADV_DONTNEED, b0, b1 - b0)
        self.released.append((i0, i1))
        self.released.sort()

    def rescale(self, rho: float, rate_mask) -> None:
        """The final time base: rate columns (made increments with the preliminary interval) times rho,
        in the rows still held (released rows are not touched)."""
        if rho == 1.0:
            return
        cols = np.flatnonzero(np.asarray(rate_mask, bool)) + 1
        for a, b in self._kept(0, self.n):
            for c in cols:
                self.rows[a:b, c] *= rho

    def commit(self, k: int) -> None:
        self.n += k

    def kept(self) -> int:
        """Rows held in memory (not released)."""
        return self.n - sum(b - a for a, b in self.released)

    def add(self, t, g, a, temp=None):
        dest = self.reserve(len(t))
        dest[:, 0], dest[:, 1:4], dest[:, 4:7] = t, g, a
        if self.width > 7:
            dest[:, 7] = np.nan if temp is None else temp
        self.n += len(t)

    def arrays(self):
        r = self.rows[:self.n]
        return r[:, 0], r[:, 1:4], r[:, 4:7]

    def log(self, cleaner, form: str, path: str, digest, source: str = "") -> ImuLog:
        """An ImuLog of the rows (views), with what the cleaner knows of them; ``digest``: the file's
        SHA-256 (hex) or a Future of it."""
        t, g, a = self.arrays()
        done = isinstance(digest, str)
        return ImuLog(t, cleaner.dt, g, a, form, path, digest if done else "", cleaner.faults, cleaner.gaps,
                      self.rows[:self.n, 7] if self.width > 7 else None, cleaner.time_base, cleaner.temps,
                      getattr(cleaner, "quanta", None), source, digest_future=None if done else digest)
