"""Rest detection from the data: the intervals in which the cube lies still."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kfcal.models.earth import OMEGA_IE  # the resting rate differs between positions by up to twice it
from kfcal.models.jit import kernel

from .imulog import ImuLog


@dataclass
class StaticConfig:
    window_s: float = 0.2  # moving-average window of the detector
    # the thresholds below are floors: the unit's measured noise raises them (see rest_reference)
    gyro_threshold_deg_s: float = 0.05  # |mean rate - resting rate| above this is motion
    # |mean f over a window's second half - over its first half| above this is motion (the specific force
    # changing: a tumble, a lift); a change, not | |f| - g |, so that a MEMS unit's scale and bias errors
    # (its |f| at rest 8-11 m/s^2 on the Xsens recording) do not look like motion
    accel_threshold_mps2: float = 0.02
    noise_sigmas: float = 6.0  # a window's deviation beyond this many sigmas of the measured noise is motion
    noise_samples: int = 20000  # the noise is measured over the log's first samples (as the spike test's)
    min_static_s: float = 3.0  # shorter rests are not positions (left out, and said: detect_static's short)
    # a rest whose gravity is further than this from every face normal is a pause in a move (the operator
    # holding the cube mid-tumble), not a position: a position's is within the cube's face errors and the
    # accelerometers' misalignment and bias (under 0.5 deg for any navigation-grade unit)
    face_angle_deg: float = 5.0
    trim_s: float = 0.5  # cut from each end of a rest (settling); those samples still propagate
    # still runs this close are one rest when the attitude did not change between them: the gyros'
    # integral (less the runs' own mean rate) never leaves merge_angle_deg on the way, and the specific
    # force's direction differs by less.  A turn is 90 deg or more, a hand move several degrees; a real
    # unit's noise, dither bursts and the lab's vibration move it by arcseconds (PSINS' laser-gyro record:
    # under 0.3 deg in any second of its 31 minutes, its bursts of 0.1-0.8 deg/s last up to 3 s)
    merge_gap_s: float = 5.0
    merge_angle_deg: float = 1.0
    edge_run_s: float = 1.0  # a rest starts with a still run this long and ends with one
    resting_rate_s: float = 5.0  # at least these first seconds give the reference (with noise_samples)


@dataclass
class Interval:
    i0: int  # first sample index (inclusive)
    i1: int  # last sample index (exclusive)
    t0: float
    t1: float

    @property
    def n(self) -> int:
        return self.i1 - self.i0


@kernel("f8[:, :] f8[:, :] f8 i8 f8[::1] f8 f8", cache=True, nogil=True)
def _still_runs(dtheta, dvel, dt, w, rest_rate, thr_g, thr_a):
    """Runs of samples at rest, as flat [start, end, start, end, ...] (end exclusive).

    At rest: |moving mean of the gyro rate - rest_rate| < thr_g and |mean specific force over the
    window's second half - over its first half| < thr_a, over a centred window of w >= 2 samples
    (clipped at the ends).  The window sums are kept running: one pass, no N-long temporaries.
    """
    n = dtheta.shape[0]
    runs = np.empty(n + 2, np.int64)  # room for every run: pages never written cost no memory
    k = 0
    sg = np.zeros(3)
    sa1 = np.zeros(3)  # dvel over [cur_lo, cur_mid)
    sa2 = np.zeros(3)  # dvel over [cur_mid, cur_hi)
    lo_off = (w - 1) // 2
    half = w // 2
    cur_lo = 0
    cur_mid = 0
    cur_hi = 0  # sg holds samples [cur_lo, cur_hi)
    start = -1
    for i in range(n + 1):
        still = False
        if i < n and n >= w:
            hi = min(n, max(0, i - lo_off) + w)
            lo = hi - w
            mid = lo + half
            while cur_hi < hi:
                for j in range(3):
                    sg[j] += dtheta[cur_hi, j]
                    sa2[j] += dvel[cur_hi, j]
                cur_hi += 1
            while cur_mid < mid:
                for j in range(3):
                    sa2[j] -= dvel[cur_mid, j]
                    sa1[j] += dvel[cur_mid, j]
                cur_mid += 1
            while cur_lo < lo:
                for j in range(3):
                    sg[j] -= dtheta[cur_lo, j]
                    sa1[j] -= dvel[cur_lo, j]
                cur_lo += 1
            scale = 1.0 / (dt * w)
            s1 = 1.0 / (dt * half)
            s2 = 1.0 / (dt * (w - half))
            eg = 0.0
            ea = 0.0
            for j in range(3):
                d = sg[j] * scale - rest_rate[j]
                eg += d * d
                e = sa2[j] * s2 - sa1[j] * s1
                ea += e * e
            still = math.sqrt(eg) < thr_g and math.sqrt(ea) < thr_a  # math: cheaper to compile
        if still and start < 0:
            start = i
        elif not still and start >= 0:
            runs[k] = start
            runs[k + 1] = i
            k += 2
            start = -1
    return runs[:k]


@kernel("f8[:, :] f8[:, :] i8[::1] f8[::1] f8[::1]", cache=True, nogil=True)
def block_sums(dvel, dtheta, edges, med, lim):
    """Sums of [dvel, dtheta] over blocks edges[j]..edges[j+1] and their counts, leaving out samples
    off the median by more than lim on any channel (spikes).  One pass, no temporaries."""
    nb = edges.shape[0] - 1
    sums = np.zeros((nb, 6))
    counts = np.zeros(nb, np.int64)
    for b in range(nb):
        for i in range(edges[b], edges[b + 1]):
            ok = True
            for j in range(3):
                if abs(dvel[i, j] - med[j]) > lim[j] or abs(dtheta[i, j] - med[j + 3]) > lim[j + 3]:
                    ok = False
            if ok:
                for j in range(3):
                    sums[b, j] += dvel[i, j]
                    sums[b, j + 3] += dtheta[i, j]
                counts[b] += 1
    return sums, counts


CHI3_MEDIAN = 1.5382  # median of the norm of a 3-D standard normal vector
RMS3 = math.sqrt(3.0)  # rms of the norm of a 3-D standard normal vector


@dataclass
class RestReference:
    """What the detector compares with, from the log's first samples: the resting gyro output, and the
    thresholds (floors from StaticConfig, raised by the unit's measured noise)."""

    rate: np.ndarray  # rad/s
    gyro_threshold: float  # rad/s, on |windowed rate - rate|
    accel_threshold: float  # m/s^2, on |windowed f, second half - first half|
    gyro_noise: float  # rad/s: one sigma per axis of the windowed rate at rest (measured: rms)
    accel_noise: float  # m/s^2: one sigma per axis of the windowed f at rest (measured: rms)


def _windows(log: ImuLog, i0: int, i1: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Non-overlapping windows of w samples over [i0, i1): (mean gyro rate (k, 3) rad/s, mean specific
    force over each window's second half less over its first half (k, 3) m/s^2)."""
    k = (i1 - i0) // w
    h = w // 2
    g = log.dtheta[i0:i0 + k * w].reshape(k, w, 3).sum(axis=1) / (w * log.dt)
    a = log.dvel[i0:i0 + k * w].reshape(k, w, 3)
    return g, a[:, h:].sum(axis=1) / ((w - h) * log.dt) - a[:, :h].sum(axis=1) / (h * log.dt)


def rest_reference(log: ImuLog, cfg: StaticConfig | None = None) -> RestReference:
    """The detector's reference from the log's first samples (max(noise_samples, resting_rate_s) of them:
    causal, so that a followed log finds the same rests as the whole file).

    The resting rate is the median rate of the quiet windows (whose rate and specific force barely change
    from their neighbours'): a MEMS gyro's bias of several deg/s is its resting output, and the log may
    start moving.  The noise is then measured where it is, inside the rests that a first detection finds
    (still runs merged across dither bursts by the attitude, as :func:`detect_static` does): the rms of
    the windows about their rest's mean, bursts and discrete steps included; a median or a quartile read
    as Gaussian takes the quiet body of a bursty output for its spread (4.6 times too low on PSINS' laser
    gyro).  The gyro threshold adds the largest offset of a rest's mean rate from the reference (Earth
    rate, a MEMS gyro's g-sensitivity)."""
    cfg = cfg or StaticConfig()
    w = window_samples(log, cfg)
    n = min(len(log), max(cfg.noise_samples, int(round(cfg.resting_rate_s * log.rate_hz))))
    floor_g, floor_a = np.radians(cfg.gyro_threshold_deg_s), cfg.accel_threshold_mps2
    g, a = _windows(log, 0, n, w)
    if len(g) < 8:
        return RestReference(np.zeros(3), floor_g, floor_a, 0.0, 0.0)
    dg = np.linalg.norm(np.diff(g, axis=0), axis=1)
    na = np.linalg.norm(a, axis=1)
    mg, ma = np.median(dg), np.median(na)
    quiet = (na[1:-1] <= 4 * ma) & (dg[:-1] <= 4 * mg) & (dg[1:] <= 4 * mg)  # <=: a noise-free log's are 0
    rate = np.median(g[1:-1][quiet], axis=0) if quiet.any() else np.zeros(3)
    # a first detection with thresholds from the medians (3-D norms: rms = sqrt(3) / 1.538 x median)
    k = cfg.noise_sigmas
    sg0, sa0 = RMS3 / CHI3_MEDIAN * mg / math.sqrt(2.0), RMS3 / CHI3_MEDIAN * ma
    ref0 = RestReference(rate, max(floor_g, k * sg0 + 2 * OMEGA_IE), max(floor_a, k * sa0), sg0 / RMS3,
                         sa0 / (2 * RMS3))
    head = ImuLog(log.t[:n], log.dt, log.dtheta[:n], log.dvel[:n])
    rests = detect_static(head, 0.0, cfg, ref0)
    dev_g, dev_a, offset = [], [], 0.0
    for iv in rests:
        gi, ai = _windows(log, iv.i0, iv.i1, w)
        if len(gi) < 2:
            continue
        mean = log.dtheta[iv.i0:iv.i1].sum(axis=0) / (iv.n * log.dt)
        dev_g.append(gi - gi.mean(axis=0))
        dev_a.append(ai)
        offset = max(offset, float(np.linalg.norm(mean - rate)))
    if not dev_g:
        return ref0
    dev_g, dev_a = np.vstack(dev_g), np.vstack(dev_a)
    sg = float(np.sqrt(np.mean(np.sum(dev_g**2, axis=1))))  # rms of the 3-D deviation
    sa = float(np.sqrt(np.mean(np.sum(dev_a**2, axis=1))))
    return RestReference(rate, max(floor_g, k * sg + offset + 2 * OMEGA_IE), max(floor_a, k * sa), sg / RMS3,
                         sa / (2 * RMS3))


def window_samples(log: ImuLog, cfg: StaticConfig) -> int:
    """The detector's window in samples (two at least: the specific force's change needs two halves)."""
    return max(2, int(round(cfg.window_s * log.rate_hz)))


def same_attitude(log: ImuLog, a: tuple, b: tuple, cfg: StaticConfig) -> bool:
    """Did the attitude stay within cfg.merge_angle_deg from still run a = (i0, i1) to run b?  The gyros'
    integral over the samples between, less the two runs' own mean rate (bias and Earth rate, whatever
    their size), never leaves that angle on the way (a 360 deg turn that comes back does), and the
    specific force's direction over a's last second and b's first differs by less."""
    (s0, e0), (s1, e1) = a, b
    lim = np.radians(cfg.merge_angle_deg)
    fs = int(round(log.rate_hz))
    bias = (log.dtheta[s0:e0].sum(axis=0) + log.dtheta[s1:e1].sum(axis=0)) / (e0 - s0 + e1 - s1)
    if e0 < s1:
        path = np.cumsum(log.dtheta[e0:s1] - bias, axis=0)
        if np.sqrt(np.einsum("ij,ij->i", path, path).max()) >= lim:
            return False
    f0 = log.dvel[max(s0, e0 - fs):e0].sum(axis=0)
    f1 = log.dvel[s1:min(e1, s1 + fs)].sum(axis=0)
    cosang = f0 @ f1 / max(np.linalg.norm(f0) * np.linalg.norm(f1), 1e-300)
    return bool(cosang > math.cos(lim))


def detect_static(log: ImuLog, gravity: float, cfg: StaticConfig | None = None,
                  rest_rate: np.ndarray | None = None, start: int = 0, short: list | None = None) -> list[Interval]:
    """Static intervals (trimmed): still runs of the gyro rate and the specific force's change, merged
    where the attitude did not change between them (:func:`same_attitude`).

    ``start``: look only at samples from there on (following a log: after
    the last rest already found); ``rest_rate``: a :class:`RestReference`
    (:func:`rest_reference`, computed from the log when None), or a resting
    rate alone (rad/s; then the fixed thresholds of ``cfg``); ``short``: a
    list that gets (t0, t1) of each rest left out as shorter than
    ``min_static_s`` (at least 1 s still: not a move's slow instant).  The
    rule needs at most ``merge_gap_s`` + 1 s of data after a rest's end.
    ``gravity`` is not used (the rule needs no g: kept for the callers).
    """
    cfg = cfg or StaticConfig()
    fs = log.rate_hz
    if rest_rate is None:
        rest_rate = rest_reference(log, cfg)
    if isinstance(rest_rate, RestReference):
        ref, thr_g, thr_a = rest_rate.rate, rest_rate.gyro_threshold, rest_rate.accel_threshold
    else:
        ref, thr_g, thr_a = rest_rate, np.radians(cfg.gyro_threshold_deg_s), cfg.accel_threshold_mps2
    w = window_samples(log, cfg)
    # the resting rate is removed so that a MEMS gyro's bias does not look like motion
    edges = _still_runs(log.dtheta[start:], log.dvel[start:], log.dt, w, np.asarray(ref, dtype=float), thr_g, thr_a)
    runs = [[int(s) + start, int(e) + start] for s, e in zip(edges[::2], edges[1::2])]
    # still runs cut by a burst of noise, a knock, a gap of missing samples: one rest if the attitude held
    merged: list = []
    max_gap = int(round(cfg.merge_gap_s * fs))
    edge = int(round(cfg.edge_run_s * fs))
    for r in runs:
        long_run = r[1] - r[0] >= edge
        if merged and r[0] - merged[-1][1] <= max_gap and same_attitude(log, merged[-1][:2], r, cfg):
            m = merged[-1]
            m[1] = r[1]
            if long_run:
                m[2] = r[0] if m[2] is None else m[2]
                m[3] = r[1]
            continue
        merged.append([r[0], r[1], r[0] if long_run else None, r[1] if long_run else None])
    out = []
    trim = int(round(cfg.trim_s * fs))
    # a rest runs from its first long still run to its last: the short ones before and after are the
    # settling of the hand or the cube (a few tenths of a degree), not yet or no longer the rest; without
    # a long run it is none (so that a followed log's rest, once seen, keeps its start)
    for s0, e0, s, e in merged:
        has_long = s is not None
        if not has_long:
            s, e = s0, e0
        s2, e2 = s + trim, e - trim
        if not has_long or log.t[e - 1] - log.t[s] < cfg.min_static_s or e2 - s2 < max(2, int(0.5 * cfg.min_static_s * fs)):
            if short is not None and log.t[e - 1] - log.t[s] >= 1.0:
                short.append((float(log.t[s]), float(log.t[e - 1])))
            continue
        out.append(Interval(int(s2), int(e2), float(log.t[s2] - log.dt), float(log.t[e2 - 1])))
    return out


def off_face_deg(log: ImuLog, iv: Interval) -> float:
    """The angle (deg) between a rest's mean specific force and the nearest body axis (a face normal)."""
    f = log.dvel[iv.i0:iv.i1].sum(axis=0)
    return float(np.degrees(np.arccos(min(1.0, np.abs(f).max() / max(np.linalg.norm(f), 1e-300)))))


def gap_between(log: ImuLog, i0: int, i1: int) -> bool:
    """Is a gap of missing samples among samples i0..i1 (a move)?"""
    return any(i0 < k <= i1 for k, _ in log.gaps)
