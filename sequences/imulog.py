"""The log type: samples of a raw IMU log as increments in the sensor frame, in one growing array.

Logs come in two forms (conventions, "Files"): rates, the mean over each sample interval, and
increments, the integral over it.  In memory a log is always increments.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kfcal.models.errors import KfcalError

from .clean import RowCleaner, TemperatureTrack
from .formats import TIME_UNITS, parse_log_table
from .samples import HEADERS, SampleBuffer, synthesize_time

__all__ = ["HEADERS", "ImuLog", "finish_log"]  # HEADERS: the columns' names, from .samples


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
            synthesize_time(rows, 0, 1.0 / rate_hz)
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
        return finish_log(buf, cleaner, fmt.form, name, "", fmt.source)

    @classmethod
    def from_buffer(cls, buf: SampleBuffer, cleaner: RowCleaner, form: str, path: str, digest,
                    source: str = "") -> "ImuLog":
        """A log of the buffer's rows (views), with what the cleaner knows of them; ``digest``: the file's
        SHA-256 (hex) or a Future of it."""
        t, g, a = buf.arrays()
        done = isinstance(digest, str)
        return cls(t, cleaner.dt, g, a, form, path, digest if done else "", cleaner.faults, cleaner.gaps,
                   buf.rows[:buf.n, 7] if buf.width > 7 else None, cleaner.time_base, cleaner.temps,
                   getattr(cleaner, "quanta", None), source, digest_future=None if done else digest)


def finish_log(buf: SampleBuffer, cleaner: RowCleaner, form: str, path: str, digest, source: str = "") -> ImuLog:
    """The cleaned samples of a whole log as a log: the final time base applied (the rate columns
    rescaled to it)."""
    buf.rescale(cleaner.finish(), cleaner.rate_mask)
    return ImuLog.from_buffer(buf, cleaner, form, path, digest, source)
