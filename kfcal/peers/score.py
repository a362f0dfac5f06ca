"""Held-out scores of a calibration on a recording without a fixture, whoever made the calibration.

A calibration is a :class:`Compensation`: for each triad a function from raw counts (N, 3) to the
compensated input in the frame b (rad/s for the gyros, m/s^2 for the accelerometers).  A recording is
a :class:`RawLog` (stamps and counts, with what a user knows before calibrating: the offset, the
nominal scale factors, the local gravity) and its rests, half-open index ranges ``(start, stop)``;
the moves are the spans between consecutive rests.  Two figures, each a residual the calibration must
explain without knowing the attitudes:

- the rests' gravity norm: ``|mean f_b| - g`` over each rest (m/s^2), rms over the rests;
- the moves' gravity direction: rest k's specific-force direction carried to rest k+1 by the
  compensated gyros (integrated from rest k's last sample to rest k+1's first), against rest k+1's
  own direction: the angle between them (deg), rms over the moves.

:func:`split` cuts a recording into two halves by its rests, :func:`held_out` calibrates on one half
with any :data:`Calibrator` and scores on the other.  Nothing here knows which method calibrated.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from kfcal.models.errors import KfcalError
from kfcal.models.rotations import exp_so3_batch

Rests = Sequence[tuple[int, int]]  # half-open sample ranges (start, stop), in time order


@dataclass(frozen=True)
class RawLog:
    """A raw recording: ``t`` (N,) s, ``gyro`` and ``accel`` (N, 3) counts in the sensor axes, and
    the nominal values a user has before calibrating: ``offset`` (counts, subtracted first),
    ``gyro_scale`` (rad/s per count), ``accel_scale`` (m/s^2 per count), ``gravity`` (m/s^2)."""
    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    offset: float
    gyro_scale: float
    accel_scale: float
    gravity: float
    source: str = ""

    def cut(self, i0: int, i1: int) -> "RawLog":
        """Samples ``i0:i1`` only (the nominal values kept)."""
        return RawLog(self.t[i0:i1], self.gyro[i0:i1], self.accel[i0:i1], self.offset, self.gyro_scale,
                      self.accel_scale, self.gravity, f"{self.source}[{i0}:{i1}]")


@dataclass(frozen=True)
class TriadCompensation:
    """``input = T @ (K * (raw - b))``: ``b`` (3,) counts, ``K`` (3,) SI units per count, ``T`` (3, 3)
    the misalignment (identity: none).  Any linear compensation of a triad has this form."""
    T: np.ndarray
    K: np.ndarray
    b: np.ndarray

    def __call__(self, raw: np.ndarray) -> np.ndarray:
        """(N, 3) counts -> (N, 3) compensated input (SI) in b."""
        return ((np.asarray(raw, dtype=float) - self.b) * self.K) @ np.asarray(self.T).T

    @classmethod
    def from_si(cls, M: np.ndarray, B: np.ndarray, offset: float, scale: float) -> "TriadCompensation":
        """From a compensation of the nominal SI values, ``input = M (y - B)`` with ``y = (raw - offset)
        * scale`` (as kfcal.compensate.matrices gives M and B for a result): B in SI."""
        return cls(np.asarray(M, float), np.full(3, float(scale)), offset + np.asarray(B, float) / scale)


@dataclass(frozen=True)
class Compensation:
    """A calibration of both triads as functions raw counts (N, 3) -> SI (N, 3) in b; ``joint``, where
    a triad's compensation needs the other's outputs (a gyro g-sensitivity: the specific force), takes
    both: (gyro counts, accel counts) -> (omega_b, f_b), and is what :func:`score` uses."""
    gyro: Callable[[np.ndarray], np.ndarray] | None
    accel: Callable[[np.ndarray], np.ndarray] | None
    name: str = ""
    info: dict = field(default_factory=dict)  # whatever the method reports (estimates, rests used, ...)
    joint: Callable[[np.ndarray, np.ndarray], tuple] | None = None

    def both(self, gyro: np.ndarray, accel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(omega_b rad/s, f_b m/s^2) of raw counts (N, 3) each."""
        return self.joint(gyro, accel) if self.joint is not None else (self.gyro(gyro), self.accel(accel))


# The plug point: a calibration method is any callable (log of one half, that half's rests) ->
# Compensation.  The log it gets holds that half's samples only (from its first rest's first sample to
# its last rest's last), its rests indexed into it; the method may use or ignore the rests (and find
# its own).  imu_tk's is kfcal.peers.imutk.calibrator; kfcal's filter is plugged in the same way.
Calibrator = Callable[[RawLog, Rests], Compensation]


def nominal(log: RawLog, rests: Rests = ()) -> Compensation:
    """The datasheet's compensation: offset and nominal scale factors, nothing else (a Calibrator
    that ignores the rests)."""
    one = np.full(3, float(log.offset))
    return Compensation(TriadCompensation(np.eye(3), np.full(3, log.gyro_scale), one),
                        TriadCompensation(np.eye(3), np.full(3, log.accel_scale), one), "nominal")


def carried(t: np.ndarray, omega_b: np.ndarray, moves: Sequence[tuple[int, int]]) -> np.ndarray:
    """The rotations C_b0_b1 (n, 3, 3) over each move ``(i0, i1)``: the angular rate omega_b (N, 3)
    rad/s integrated from sample i0 to sample i1 (inclusive), one exact rotation per sample interval
    (the trapezoid of the two rates), composed in order.  A vector fixed in space, x0 in b at i0
    (b0), is ``C_b0_b1 @ x0`` in b at i1 (b1)."""
    if not moves:
        return np.zeros((0, 3, 3))
    L = int(max(i1 - i0 for i0, i1 in moves))
    size = 1 << max(L - 1, 0).bit_length()  # a power of two: the product is taken pairwise
    phi = np.zeros((len(moves), size, 3))  # zero increments (identity) pad the shorter moves
    for m, (i0, i1) in enumerate(moves):
        dt = np.diff(t[i0:i1 + 1])
        phi[m, :i1 - i0] = 0.5 * (omega_b[i0:i1] + omega_b[i0 + 1:i1 + 1]) * dt[:, None]
    C = exp_so3_batch(phi.reshape(-1, 3)).reshape(len(moves), size, 3, 3)  # C_bk+1_bk of each step
    while C.shape[1] > 1:  # C_b2_b0 = C_b1_b0 C_b2_b1, pairwise
        C = C[:, 0::2] @ C[:, 1::2]
    return np.swapaxes(C[:, 0], 1, 2)  # C_bn_b0 -> C_b0_bn


def moves_of(rests: Rests) -> list[tuple[int, int]]:
    """The moves between consecutive rests: (last sample of rest k, first sample of rest k+1)."""
    return [(a[1] - 1, b[0]) for a, b in zip(rests[:-1], rests[1:])]


def rest_means(f_b: np.ndarray, rests: Rests) -> np.ndarray:
    """Mean of f_b (N, 3) over each rest -> (n, 3)."""
    return np.array([f_b[i0:i1].mean(axis=0) for i0, i1 in rests])


@dataclass(frozen=True)
class Scores:
    """Held-out residuals: per rest |f| - g (m/s^2), per move the carried-gravity angle (deg), rms."""
    norm_mps2: np.ndarray
    angle_deg: np.ndarray

    @property
    def norm_rms(self) -> float:
        return float(np.sqrt(np.mean(self.norm_mps2 ** 2)))

    @property
    def angle_rms(self) -> float:
        return float(np.sqrt(np.mean(self.angle_deg ** 2)))


def score(log: RawLog, comp: Compensation, rests: Rests) -> Scores:
    """The two residuals of ``comp`` on ``rests`` of ``log`` (and the moves between them)."""
    if len(rests) < 2:
        raise KfcalError(f"{log.source}: scoring needs at least two rests, got {len(rests)}")
    omega_b, f_b = comp.both(log.gyro, log.accel)
    f_mean = rest_means(f_b, rests)
    norm = np.linalg.norm(f_mean, axis=1)
    u = f_mean / norm[:, None]
    C = carried(log.t, omega_b, moves_of(rests))
    u_carried = np.einsum("nij,nj->ni", C, u[:-1])
    cross = np.linalg.norm(np.cross(u_carried, u[1:]), axis=1)
    angle = np.degrees(np.arctan2(cross, np.einsum("ni,ni->n", u_carried, u[1:])))
    return Scores(norm - log.gravity, angle)


@dataclass(frozen=True)
class Half:
    """One half of a recording: its samples (``log``, cut from the whole) and its rests indexed into
    them; ``start`` is the first sample's index in the whole recording."""
    log: RawLog
    rests: list[tuple[int, int]]
    start: int


def split(log: RawLog, rests: Rests) -> tuple[Half, Half]:
    """Two halves by rests: the first holds the first rest and every rest that begins before the
    middle of the record (in time), the second the rest.  Each half's log runs from its first rest's
    first sample to its last rest's last; the move between the halves belongs to neither."""
    rests = [(int(a), int(b)) for a, b in rests]
    mid = 0.5 * (log.t[0] + log.t[-1])
    first = [r for r in rests if log.t[r[0]] < mid]
    second = rests[len(first):]
    if len(first) < 2 or len(second) < 2:
        raise KfcalError(f"{log.source}: {len(first)} and {len(second)} rests before and after the middle "
                         f"({mid:.1f} s): each half needs at least two")

    def half(rs):
        i0, i1 = rs[0][0], rs[-1][1]
        return Half(log.cut(i0, i1), [(a - i0, b - i0) for a, b in rs], i0)
    return half(first), half(second)


@dataclass(frozen=True)
class HeldOut:
    """A method calibrated on half ``fit`` (0 or 1) and scored on the other half."""
    fit: int
    comp: Compensation
    scores: Scores


def held_out(log: RawLog, rests: Rests, calibrate: Calibrator) -> list[HeldOut]:
    """Calibrate on each half in turn and score on the other; [fit on the first, fit on the second]."""
    halves = split(log, rests)
    out = []
    for fit in (0, 1):
        comp = calibrate(halves[fit].log, halves[fit].rests)
        test = halves[1 - fit]
        out.append(HeldOut(fit, comp, score(test.log, comp, test.rests)))
    return out
