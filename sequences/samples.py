"""The sample array of a log: its columns (the headers of kfcal's CSV, conventions "Files") and the
growing buffer the readers parse and clean the rows into."""
from __future__ import annotations

import mmap

import numpy as np

HEADERS = {
    "rates": ("time", "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"),
    "increments": ("time", "dtheta_x", "dtheta_y", "dtheta_z", "dvel_x", "dvel_y", "dvel_z"),
}


def synthesize_time(rows: np.ndarray, row0: int, dt: float) -> None:
    """A log without a time column: the samples' times are their count over the rate (rows counted
    before the NaN ones are dropped, so that a dropped row leaves a lost sample)."""
    rows[:, 0] = (row0 + np.arange(1, len(rows) + 1)) * dt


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
