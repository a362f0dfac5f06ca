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
    accel_threshold_mps2: float = 0.2  # | |mean f| - g | above this is motion (20 mg: above any bias)
    noise_sigmas: float = 6.0  # a window's deviation beyond this many sigmas of the measured noise is motion
    noise_samples: int = 20000  # the noise is measured over the log's first samples (as the spike test's)
    min_static_s: float = 3.0  # shorter rests are not positions
    # a rest whose gravity is further than this from every face normal is a pause in a move (the operator
    # holding the cube mid-tumble), not a position: a position's is within the cube's face errors and the
    # accelerometers' misalignment and bias (under 0.5 deg for any navigation-grade unit)
    face_angle_deg: float = 5.0
    trim_s: float = 0.5  # cut from each end of a rest (settling); those samples still propagate
    merge_gap_s: float = 1.0  # rests this close are one if the cube did not turn between them
    merge_angle_deg: float = 0.1
    resting_rate_s: float = 5.0  # the first seconds of the log give the gyro output at rest


@dataclass
class Interval:
    i0: int  # first sample index (inclusive)
    i1: int  # last sample index (exclusive)
    t0: float
    t1: float

    @property
    def n(self) -> int:
        return self.i1 - self.i0


@kernel("f8[:, :] f8[:, :] f8 i8 f8[::1] f8 f8 f8", cache=True, nogil=True)
def _still_runs(dtheta, dvel, dt, w, rest_rate, thr_g, gravity, thr_a):
    """Runs of samples at rest, as flat [start, end, start, end, ...] (end exclusive).

    At rest: |moving mean of the gyro rate - rest_rate| < thr_g and | |moving mean of the specific
    force| - g | < thr_a, over a centred window of w samples (clipped at the ends).  The window sums
    are kept running: one pass, no N-long temporaries.
    """
    n = dtheta.shape[0]
    runs = np.empty(n + 2, np.int64)  # room for every run: pages never written cost no memory
    k = 0
    sg = np.zeros(3)
    sa = np.zeros(3)
    lo_off = (w - 1) // 2
    cur_lo = 0
    cur_hi = 0  # the sums hold samples [cur_lo, cur_hi)
    start = -1
    for i in range(n + 1):
        still = False
        if i < n:
            hi = min(n, max(0, i - lo_off) + w)
            lo = max(0, hi - w)
            while cur_hi < hi:
                for j in range(3):
                    sg[j] += dtheta[cur_hi, j]
                    sa[j] += dvel[cur_hi, j]
                cur_hi += 1
            while cur_lo < lo:
                for j in range(3):
                    sg[j] -= dtheta[cur_lo, j]
                    sa[j] -= dvel[cur_lo, j]
                cur_lo += 1
            scale = 1.0 / (dt * (hi - lo))
            eg = 0.0
            ea = 0.0
            for j in range(3):
                d = sg[j] * scale - rest_rate[j]
                eg += d * d
                ea += (sa[j] * scale) ** 2
            still = math.sqrt(eg) < thr_g and abs(math.sqrt(ea) - gravity) < thr_a  # math: cheaper to compile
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


def resting_rate(log: ImuLog, cfg: StaticConfig | None = None) -> np.ndarray:
    """The gyro output at rest (bias plus Earth rate), rad/s: the median over the log's first seconds.

    A log starts at rest in its first position; taking the start (not the
    whole log) keeps the detection causal, so that following a growing log
    finds the same rests as reading the whole file.
    """
    cfg = cfg or StaticConfig()
    n = max(1, int(round(cfg.resting_rate_s * log.rate_hz)))
    r = np.median(log.dtheta[:n] / log.dt, axis=0)
    # a log that starts moving gives no resting rate: then assume a small bias (navigation grade)
    return r if np.linalg.norm(r) < 0.5 * np.radians(cfg.gyro_threshold_deg_s) else np.zeros(3)


CHI3_Q25 = 1.1011  # 25th percentile of the norm of a 3-D standard normal vector (sqrt of chi2(3)'s)
NORMAL_ABS_Q25 = 0.3186  # 25th percentile of |N(0, 1)|


@dataclass
class RestReference:
    """What the detector compares with, from the log's first samples: the resting gyro output, and the
    thresholds (floors from StaticConfig, raised by the unit's measured noise)."""

    rate: np.ndarray  # rad/s
    gyro_threshold: float  # rad/s, on |windowed rate - rate|
    accel_threshold: float  # m/s^2, on | |windowed f| - g |
    gyro_noise: float  # rad/s: one sigma per axis of the windowed rate at rest (measured)
    accel_noise: float  # m/s^2: of the windowed |f| at rest


def window_noise(log: ImuLog, w: int, n: int) -> tuple[float, float]:
    """The noise of the detector's windows at rest: (gyro rad/s per axis, accel m/s^2 of |f|) from the
    differences of consecutive windows of w samples over the first n samples.  Differences cancel the
    resting output; rests are most of a tumbling log, so the lower quartile of the differences is rest
    noise whatever the moves (a dithered laser gyro's sample-to-sample jumps, an HRG's white noise)."""
    k = min(n, len(log)) // w
    if k < 8:
        return 0.0, 0.0
    g = log.dtheta[:k * w].reshape(k, w, 3).sum(axis=1) / (w * log.dt)
    f = np.linalg.norm(log.dvel[:k * w].reshape(k, w, 3).sum(axis=1), axis=1) / (w * log.dt)
    sg = float(np.percentile(np.linalg.norm(np.diff(g, axis=0), axis=1), 25)) / (np.sqrt(2) * CHI3_Q25)
    sa = float(np.percentile(np.abs(np.diff(f)), 25)) / (np.sqrt(2) * NORMAL_ABS_Q25)
    return sg, sa


def rest_reference(log: ImuLog, cfg: StaticConfig | None = None) -> RestReference:
    """The detector's reference from the log's first samples (max(noise_samples, resting_rate_s) of them:
    causal, so that a followed log finds the same rests as the whole file)."""
    cfg = cfg or StaticConfig()
    w = max(1, int(round(cfg.window_s * log.rate_hz)))
    n = max(cfg.noise_samples, int(round(cfg.resting_rate_s * log.rate_hz)))
    sg, sa = window_noise(log, w, n)
    k = cfg.noise_sigmas
    return RestReference(resting_rate(log, cfg), max(np.radians(cfg.gyro_threshold_deg_s), k * sg + 2 * OMEGA_IE),
                         max(cfg.accel_threshold_mps2, k * sa), sg, sa)


def detect_static(log: ImuLog, gravity: float, cfg: StaticConfig | None = None,
                  rest_rate: np.ndarray | None = None, start: int = 0) -> list[Interval]:
    """Static intervals (trimmed) from the gyro rate and the accelerometer norm.

    ``start``: look only at samples from there on (following a log: after
    the last rest already found); ``rest_rate``: a :class:`RestReference`
    (:func:`rest_reference`, computed from the log when None), or a resting
    rate alone (rad/s; then the fixed thresholds of ``cfg``).  The rule needs
    at most ``merge_gap_s`` + 1 s of data after a rest's end.
    """
    cfg = cfg or StaticConfig()
    fs = log.rate_hz
    if rest_rate is None:
        rest_rate = rest_reference(log, cfg)
    if isinstance(rest_rate, RestReference):
        ref, thr_g, thr_a = rest_rate.rate, rest_rate.gyro_threshold, rest_rate.accel_threshold
    else:
        ref, thr_g, thr_a = rest_rate, np.radians(cfg.gyro_threshold_deg_s), cfg.accel_threshold_mps2
    w = max(1, int(round(cfg.window_s * fs)))
    # the resting rate is removed so that a tactical-grade bias does not look like motion
    edges = _still_runs(log.dtheta[start:], log.dvel[start:], log.dt, w, np.asarray(ref, dtype=float),
                        thr_g, gravity, thr_a)
    # a gap of missing samples ends a static run only if the cube moved across it
    runs = [[int(s) + start, int(e) + start] for s, e in zip(edges[::2], edges[1::2])]
    # a short blip (a spike, a knock) between two rests of the same attitude does not end the rest
    merged: list = []
    max_gap = int(round(cfg.merge_gap_s * fs))
    for r in runs:
        if merged and r[0] - merged[-1][1] <= max_gap:
            s0, e0 = merged[-1]
            turned = np.linalg.norm(log.dtheta[e0:r[0]].sum(axis=0))
            a0 = log.dvel[max(s0, e0 - int(fs)):e0].mean(axis=0)
            a1 = log.dvel[r[0]:min(r[1], r[0] + int(fs))].mean(axis=0)
            cosang = a0 @ a1 / (np.linalg.norm(a0) * np.linalg.norm(a1))
            if turned < np.radians(cfg.merge_angle_deg) and cosang > np.cos(np.radians(cfg.merge_angle_deg)):
                merged[-1][1] = r[1]
                continue
        merged.append(r)
    out = []
    trim = int(round(cfg.trim_s * fs))
    for s, e in merged:
        if (log.t[e - 1] - log.t[s]) < cfg.min_static_s:
            continue
        s2, e2 = s + trim, e - trim
        if e2 - s2 < max(2, int(0.5 * cfg.min_static_s * fs)):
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
