"""The log type: samples of a raw IMU log as increments in the sensor frame, in one growing array.

Logs come in two forms (conventions, "Files"): rates, the mean over each sample interval, and
increments, the integral over it.  In memory a log is always increments.
"""
from __future__ import annotations

import mmap
from dataclasses import dataclass, field

import numba
import numpy as np

HEADERS = {
    "rates": ("time", "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"),
    "increments": ("time", "dtheta_x", "dtheta_y", "dtheta_z", "dvel_x", "dvel_y", "dvel_z"),
}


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


@numba.njit(cache=True, nogil=True)
def doubled(a):
    """a copied into an array twice as long (the numba kernels that collect indices or runs)."""
    out = np.empty(2 * a.shape[0], a.dtype)
    out[:a.shape[0]] = a
    return out
