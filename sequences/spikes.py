"""Isolated one-sample glitches of the outputs: found and replaced by the cubic through their neighbours."""
from __future__ import annotations

import numpy as np

from kfcal.models.jit import helper, kernel

from .imulog import ImuLog

SPIKE_K = 20.0  # a sample this many robust sigmas off its neighbours' fit is a glitch
SPIKE_STAT_SAMPLES = 20000  # the robust sigma of the spike test comes from the log's first samples


QUANTUM_TOL = 1e-3  # every value within 0.1 % of the quantum of a whole number of quanta
QUANTUM_MAX_COUNT = 1e7  # a "quantum" under 1e-7 of the largest value is float rounding, not pulses


def output_quanta(dtheta: np.ndarray, dvel: np.ndarray) -> np.ndarray:
    """The quantum of each output channel [gyro x, y, z, accel x, y, z] (increments; 0: not quantized), from
    the first SPIKE_STAT_SAMPLES samples: the smallest step between distinct values, when every value is a
    whole number of it (pulse counts times their weight)."""
    q = np.zeros(6)
    for j, x in enumerate(list(dtheta[:SPIKE_STAT_SAMPLES].T) + list(dvel[:SPIKE_STAT_SAMPLES].T)):
        u = np.unique(x[np.isfinite(x)])
        if len(u) < 2:
            continue
        cand = float(np.diff(u).min())
        top = float(np.abs(u).max())
        if cand <= 0 or top / cand > QUANTUM_MAX_COUNT:
            continue
        k = np.rint(u / cand)  # right while cand is within 1 / (2 max k) of the quantum
        qq = float(k @ u / (k @ k))  # the quantum refined over all values (the smallest step is the least exact)
        if qq > 0 and np.all(np.abs(u - k * qq) < QUANTUM_TOL * qq):
            q[j] = qq
    return q


def spike_limits(log: ImuLog) -> tuple[np.ndarray, np.ndarray]:
    """The spike test's limits (gyro, accel increments): SPIKE_K robust sigmas of the cubic-fit residual,
    from the first SPIKE_STAT_SAMPLES samples (so a followed log gets the same as the whole file).

    A channel's robust sigma is at least its quantum: a pulse log's channel that is mostly zeros (a
    horizontal gyro seeing Earth rate as a pulse every few samples) has a median residual of zero, and
    its isolated single pulses are the signal, not glitches."""
    q = log.quanta if log.quanta is not None else output_quanta(log.dtheta, log.dvel)
    out = []
    for x, qq in ((log.dtheta[:SPIKE_STAT_SAMPLES], q[:3]), (log.dvel[:SPIKE_STAT_SAMPLES], q[3:])):
        r = x[2:-2] - (-x[:-4] + 4 * x[1:-3] + 4 * x[3:-1] - x[4:]) / 6.0
        sig = np.median(np.abs(r), axis=0) * 1.4826 if len(r) else np.zeros(3)
        sig = np.maximum(sig, qq)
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


@kernel("f8[:, :] f8[:, :] f8[::1] f8[::1] i8 i8", cache=True, nogil=True)
def _flag(g, a, lim_g, lim_a, lo, hi):
    """Indices in [lo, hi) of samples that are glitches on some channel of g or a (see repair_spikes).
    Both triads in one pass: the samples are read once (this is memory-bound)."""
    hit = np.empty(max(hi - lo, 0), np.int64)  # room for every sample: pages never written cost no memory
    nh = 0
    for k in range(lo, hi):
        glitch = False
        for t in range(2):  # one call site: the inlined test compiles once, not twice
            x, lim = (g, lim_g) if t == 0 else (a, lim_a)
            for j in range(3):
                glitch = _glitch(x, k, j, lim[j]) or glitch
        if glitch:
            hit[nh] = k
            nh += 1
    return hit[:nh]


@helper(cache=True, nogil=True, inline="always")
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
