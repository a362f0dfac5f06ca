"""Isolated one-sample glitches of the outputs: found and replaced by the cubic through their neighbours."""
from __future__ import annotations

import numpy as np

from kfcal.models.jit import helper, kernel

from .imulog import ImuLog

SPIKE_K = 20.0  # a sample this many robust sigmas off its neighbours' fit is a glitch
SPIKE_STAT_SAMPLES = 20000  # the robust sigma of the spike test comes from the log's first samples
REST_SPIKE_SIGMAS = 8.0  # a sample this far from its rest's median (robust sigma) is a spike

# The robust sigma of every spike rule: the largest of 1.4826 median absolute deviations, the channel's
# quantum and the spread of its 1 % tails read as Gaussian ((Q99 - Q1) / 4.65).  The median deviation
# alone collapses on a discrete output: PSINS' laser-gyro unit puts 84 % of an accelerometer's samples on
# one value (the rest 1-4 quanta away, unevenly above and below), a median deviation of 0; the tails then
# hold the output's real spread, which no spike rarer than 1 % of the samples moves.  A limit of several
# of these sigmas lies beyond all such a distribution's samples, so what is cut is outside it on either
# side alike (removed symmetrically about the median): the rests' means stay unbiased.
TAIL_P = 0.01
TAIL_Z = 2.3263  # the standard normal's 99 % point


QUANTUM_TOL = 1e-3  # every value within 0.1 % of the quantum of a whole number of quanta
QUANTUM_MAX_COUNT = 1e7  # a "quantum" under 1e-7 of the largest value is float rounding, not pulses


def robust_sigma(x: np.ndarray, quanta=None) -> np.ndarray:
    """The spike rules' robust sigma per column of x (m, c) (see TAIL_P); ``quanta`` (c,): at least these."""
    med = np.median(x, axis=0)
    sig = np.median(np.abs(x - med), axis=0) * 1.4826
    if len(x) >= 2:
        lo, hi = np.percentile(x, [100 * TAIL_P, 100 * (1 - TAIL_P)], axis=0)
        sig = np.maximum(sig, (hi - lo) / (2 * TAIL_Z))
    return sig if quanta is None else np.maximum(sig, quanta)


def spike_bounds(x: np.ndarray, quanta=None, k: float = REST_SPIKE_SIGMAS) -> tuple[np.ndarray, np.ndarray]:
    """(median, k robust sigmas) per column of x (m, 6) [accel, gyro]; inf where the sigma is zero.
    ``quanta``: the outputs' quanta [gyro, accel] (:func:`output_quanta`), the sigmas' floor."""
    sigma = robust_sigma(x, None if quanta is None else np.concatenate([quanta[3:], quanta[:3]]))
    return np.median(x, axis=0), k * np.where(sigma > 0, sigma, np.inf)


def rest_spike_limits(dvel: np.ndarray, dtheta: np.ndarray, quanta=None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`spike_bounds` of a rest's samples [dvel, dtheta] (statistics on <= 1000 samples: the limit
    to within about 5 %)."""
    k = max(1, len(dvel) // 1000)
    return spike_bounds(np.hstack([dvel[::k], dtheta[::k]]), quanta)


def _lattice(v: np.ndarray, cand: float) -> tuple[float, np.ndarray]:
    """The quantum cand refined over the values v that are whole multiples of it (within QUANTUM_TOL),
    and which those are."""
    k = np.rint(v / cand)  # right while cand is within 1 / (2 max k) of the quantum
    on = (k != 0) & (np.abs(v - k * cand) < QUANTUM_TOL * cand)
    qq = float(k[on] @ v[on] / (k[on] @ k[on])) if on.any() else 0.0
    return qq, on


def _step_quantum(x: np.ndarray) -> float:
    """A channel's quantum from its steps between consecutive samples (0: none): the smallest step that
    is at least 1 % of them (and 3), when a tenth of the steps are whole multiples of it (50 times what
    chance gives).  This holds where the values are not multiples of one quantum (a quantized output
    plus a constant that changes from rest to rest: pulses written as rates after a bias removed, another
    tool's simulation); the moves' steps are off the lattice, and a continuous output's steps almost
    never repeat."""
    d = np.abs(np.diff(x[np.isfinite(x)]))
    top = float(np.abs(x[np.isfinite(x)]).max(initial=0.0))
    d = np.sort(d[d > top / QUANTUM_MAX_COUNT])  # steps of float rounding are no quantum
    if len(d) < 10:
        return 0.0
    # groups of equal steps (within QUANTUM_TOL): the first that is common is the candidate (a move's
    # thousands of distinct small steps make groups of a few by chance)
    new = np.flatnonzero(np.diff(d) > QUANTUM_TOL * d[1:]) + 1
    starts = np.concatenate([[0], new])
    sizes = np.diff(np.concatenate([starts, [len(d)]]))
    big = np.flatnonzero(sizes >= max(3, 0.01 * len(d)))
    if not big.size:
        return 0.0
    g = big[0]
    qq, on = _lattice(d, float(d[starts[g]:starts[g] + sizes[g]].mean()))
    return qq if on.mean() >= 0.1 else 0.0


def output_quanta(dtheta: np.ndarray, dvel: np.ndarray) -> np.ndarray:
    """The quantum of each output channel [gyro x, y, z, accel x, y, z] (increments; 0: not quantized), from
    the first SPIKE_STAT_SAMPLES samples: the smallest step between distinct values, when every value is a
    whole number of it (pulse counts times their weight); else from the steps between samples
    (:func:`_step_quantum`)."""
    q = np.zeros(6)
    for j, x in enumerate(list(dtheta[:SPIKE_STAT_SAMPLES].T) + list(dvel[:SPIKE_STAT_SAMPLES].T)):
        u = np.unique(x[np.isfinite(x)])
        if len(u) < 2:
            continue
        cand = float(np.diff(u).min())
        top = float(np.abs(u).max())
        if cand > 0 and top / cand <= QUANTUM_MAX_COUNT:
            qq, on = _lattice(u, cand)
            if qq > 0 and np.all(on | (u == 0)):
                q[j] = qq
                continue
        q[j] = _step_quantum(x)
    return q


def spike_limits(log: ImuLog) -> tuple[np.ndarray, np.ndarray]:
    """The spike test's limits (gyro, accel increments): SPIKE_K robust sigmas of the cubic-fit residual,
    from the first SPIKE_STAT_SAMPLES samples (so a followed log gets the same as the whole file).

    A channel's robust sigma (:func:`robust_sigma` of the residual) is at least its quantum: a pulse log's
    channel that is mostly zeros (a horizontal gyro seeing Earth rate as a pulse every few samples) has a
    median residual of zero, and its isolated single pulses are the signal, not glitches."""
    q = log.quanta if log.quanta is not None else output_quanta(log.dtheta, log.dvel)
    out = []
    for x, qq in ((log.dtheta[:SPIKE_STAT_SAMPLES], q[:3]), (log.dvel[:SPIKE_STAT_SAMPLES], q[3:])):
        r = x[2:-2] - (-x[:-4] + 4 * x[1:-3] + 4 * x[3:-1] - x[4:]) / 6.0
        sig = robust_sigma(r, qq) if len(r) else qq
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
