"""Static detection from the data, and matching of static intervals to positions."""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from kfcal.errors import KfcalError
from models import params
from models.contact import position_attitude
from models.cube import face_on_slab_from_gravity
from models.earth import omega_ie_n
from models.rotations import exp_so3, log_so3

from .logs import ImuLog, doubled
from .schemes import turn_quarters
from .seqfile import Sequence


@dataclass
class StaticConfig:
    window_s: float = 0.2  # moving-average window of the detector
    gyro_threshold_deg_s: float = 0.05  # |mean rate| above this is motion
    accel_threshold_mps2: float = 0.2  # | |mean f| - g | above this is motion (20 mg: above any bias)
    min_static_s: float = 3.0  # shorter rests are not positions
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


@numba.njit(cache=True, nogil=True)
def _still_runs(dtheta, dvel, dt, w, rest_rate, thr_g, gravity, thr_a):
    """Runs of samples at rest, as flat [start, end, start, end, ...] (end exclusive).

    At rest: |moving mean of the gyro rate - rest_rate| < thr_g and | |moving mean of the specific
    force| - g | < thr_a, over a centred window of w samples (clipped at the ends).  The window sums
    are kept running: one pass, no N-long temporaries.
    """
    n = dtheta.shape[0]
    runs = np.empty(64, np.int64)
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
            still = np.sqrt(eg) < thr_g and abs(np.sqrt(ea) - gravity) < thr_a
        if still and start < 0:
            start = i
        elif not still and start >= 0:
            if k + 2 > runs.shape[0]:
                runs = doubled(runs)
            runs[k] = start
            runs[k + 1] = i
            k += 2
            start = -1
    return runs[:k]


@numba.njit(cache=True, nogil=True)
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


def detect_static(log: ImuLog, gravity: float, cfg: StaticConfig | None = None,
                  rest_rate: np.ndarray | None = None, start: int = 0) -> list[Interval]:
    """Static intervals (trimmed) from the gyro rate and the accelerometer norm.

    ``start``: look only at samples from there on (following a log: after
    the last rest already found); ``rest_rate``: see :func:`resting_rate`.
    The rule needs at most ``merge_gap_s`` + 1 s of data after a rest's end.
    """
    cfg = cfg or StaticConfig()
    fs = log.rate_hz
    if rest_rate is None:
        rest_rate = resting_rate(log, cfg)
    w = max(1, int(round(cfg.window_s * fs)))
    # the resting rate is removed so that a tactical-grade bias does not look like motion
    edges = _still_runs(log.dtheta[start:], log.dvel[start:], log.dt, w, np.asarray(rest_rate, dtype=float),
                        np.radians(cfg.gyro_threshold_deg_s), gravity, cfg.accel_threshold_mps2)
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


def gap_between(log: ImuLog, i0: int, i1: int) -> bool:
    """Is a gap of missing samples among samples i0..i1 (a move)?"""
    return any(i0 < k <= i1 for k, _ in log.gaps)


_RAW = (np.zeros(params.N_PARAMS), np.zeros(3))  # no compensation, no noise: (theta, gyro psd)


def _integrate_gyro(log: ImuLog, i0: int, i1: int, sums=None) -> np.ndarray:
    """Body rotation over samples [i0, i1) from raw gyro increments (uncompensated); ``sums``: their
    kernel sums (:func:`kfcal.propagate.move_sums` with _RAW), if computed ahead."""
    from kfcal.propagate import compose, move_sums

    if sums is None:
        sums = move_sums(log.dtheta[i0:i1], log.dt, *_RAW)
    return compose(sums, i1 - i0, log.dt, np.eye(3), np.zeros(3))[0]


def match_positions(log: ImuLog, seq: Sequence, intervals: list[Interval],
                    max_angle_deg: float = 10.0) -> None:
    """Check detected rests against the sequence; raise KfcalError naming the position on mismatch.

    Checks: the count; then each rest (:func:`check_position`).
    """
    P = len(seq.positions)
    if len(intervals) != P:
        detail = ", ".join(f"{iv.t0:.1f}-{iv.t1:.1f} s" for iv in intervals[:60])
        raise KfcalError(f"found {len(intervals)} static intervals in the log but the sequence has {P} positions"
                         f" (static at: {detail}); --auto-positions identifies them from the data", path=log.path)
    from kfcal.propagate import prefetch

    # the moves' gyro integrals, ahead on two threads (the kernel releases the GIL)
    moves = [(intervals[i - 1].i1, intervals[i].i0) for i in range(1, P)]
    ahead = prefetch([(a, b, log.dtheta[a:b]) for a, b in moves], log.dt, *_RAW)
    for i in range(P):
        dC = None
        if i:
            a, b = moves[i - 1]
            dC = _integrate_gyro(log, a, b, ahead[a, b].result())
        check_position(log, seq, intervals, i, max_angle_deg, dC)


def check_position(log: ImuLog, seq: Sequence, intervals: list[Interval], i: int, max_angle_deg: float = 10.0,
                   dC_b: np.ndarray | None = None):
    """Rest i against position i of the sequence: the face on the slab from the gravity direction, and
    the rotation since rest i-1, from the integrated gyro, against the nominal (ideal cube) one.
    ``dC_b``: the body rotation of the move (:func:`_integrate_gyro`), if computed already."""
    theta0 = np.zeros(params.N_PARAMS)
    w_ie = omega_ie_n(seq.site.latitude_rad)
    iv = intervals[i]
    if i >= len(seq.positions):
        raise KfcalError(f"rest {i + 1} found but the sequence has only {len(seq.positions)} positions",
                         path=log.path, time=iv.t0)
    f = block_sums(log.dvel[iv.i0:iv.i1], log.dtheta[iv.i0:iv.i1], np.array([0, iv.n]), np.zeros(6),
                   np.full(6, np.inf))[0][0, :3] / (iv.n * log.dt)
    face = face_on_slab_from_gravity(f)
    a, b = seq.positions[i]
    if face != a:
        raise KfcalError(f"position {i + 1} ({a}, {b}): gravity says face {face} is on the slab, "
                         f"the sequence says face {a}", path=log.path, time=iv.t0)
    if i == 0:
        return
    prev = intervals[i - 1]
    if gap_between(log, prev.i1, iv.i0):
        return  # the attitude chain is broken: the filter re-anchors here, nothing to check
    C_prev = position_attitude(theta0, seq.site.heading_rad, *seq.positions[i - 1])
    C_this = position_attitude(theta0, seq.site.heading_rad, a, b)
    if dC_b is None:
        dC_b = _integrate_gyro(log, prev.i1, iv.i0)
    T = log.t[iv.i0 - 1] - log.t[prev.i1 - 1]
    R_meas = exp_so3(-w_ie * T) @ C_prev @ dC_b @ C_prev.T  # measured rotation in n
    R_nom = C_this @ C_prev.T
    err = np.degrees(np.linalg.norm(log_so3(R_nom.T @ R_meas)))
    if err > max_angle_deg:
        rv = log_so3(R_meas)
        q = turn_quarters(seq.positions[i - 1], seq.positions[i])
        what = (f"a turn of {np.degrees(rv[2]):+.1f} deg about up" if abs(rv[2]) > 0.9 * np.linalg.norm(rv)
                else f"a rotation of {np.degrees(np.linalg.norm(rv)):.1f} deg about "
                     f"[{', '.join(f'{c:.2f}' for c in rv / np.linalg.norm(rv))}] (ENU)")
        expect = (f"a turn of {(q if q != 3 else -1) * 90:+d} deg" if q is not None
                  else f"the tumble from {seq.positions[i - 1]} to {seq.positions[i]}")
        raise KfcalError(f"position {i + 1} ({a}, {b}): the gyros show {what} since the previous position,"
                         f" the sequence expects {expect} (mismatch {err:.1f} deg)", path=log.path, time=iv.t0)


def identify_positions(log: ImuLog, seq: Sequence, intervals: list[Interval],
                       max_angle_deg: float = 10.0) -> list[tuple[int, int]]:
    """Each rest's position from the data, given the first: the face on the slab from gravity,
    the face on the block from the rotation the gyros show since the previous rest."""
    from .schemes import position_problem

    theta0 = np.zeros(params.N_PARAMS)
    h = seq.site.heading_rad
    w_ie = omega_ie_n(seq.site.latitude_rad)
    candidates = [(a, b) for a in range(1, 7) for b in range(1, 7) if position_problem(a, b) is None]
    C_of = {p: position_attitude(theta0, h, *p) for p in candidates}
    out = [tuple(seq.positions[0])]
    for i in range(1, len(intervals)):
        prev, iv = intervals[i - 1], intervals[i]
        if gap_between(log, prev.i1, iv.i0):
            raise KfcalError(f"rest {i + 1}: samples are missing while the cube moved before it, so its position "
                             "cannot be identified from the data: list the positions", path=log.path, time=iv.t0)
        T = log.t[iv.i0 - 1] - log.t[prev.i1 - 1]
        C_meas = exp_so3(-w_ie * T) @ C_of[out[-1]] @ _integrate_gyro(log, prev.i1, iv.i0)
        f = block_sums(log.dvel[iv.i0:iv.i1], log.dtheta[iv.i0:iv.i1], np.array([0, iv.n]), np.zeros(6),
                   np.full(6, np.inf))[0][0, :3] / (iv.n * log.dt)
        a = face_on_slab_from_gravity(f)
        best = min((p for p in candidates if p[0] == a), key=lambda p: np.linalg.norm(log_so3(C_of[p].T @ C_meas)))
        err = np.degrees(np.linalg.norm(log_so3(C_of[best].T @ C_meas)))
        if err > max_angle_deg:
            raise KfcalError(f"rest {i + 1}: no position of the cube fits the data (gravity says face {a} is on the "
                             f"slab; the nearest position, {best}, is {err:.1f} deg off)", path=log.path, time=iv.t0)
        out.append(best)
    return out
