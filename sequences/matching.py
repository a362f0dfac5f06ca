"""Matching of the detected rests to the sequence's positions, checked (or identified) by the data:
the face on the slab from gravity, the rotation between rests from the integrated gyros."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from kfcal.models import params
from kfcal.models.attitude import compose, move_sums, prefetch
from kfcal.models.cube import face_on_slab_from_gravity
from kfcal.models.earth import omega_ie_n
from kfcal.models.errors import KfcalError
from kfcal.models.rotations import exp_so3, log_so3

from .imulog import ImuLog
from .schemes import position_problem, turn_quarters
from .seqfile import Sequence, prior_sigmas
from .static import Interval, StaticConfig, block_sums, gap_between, off_face_deg

_RAW = (np.zeros(params.N_PARAMS), np.zeros(3))  # no compensation, no noise: (theta, gyro psd)


def _integrate_gyro(log: ImuLog, i0: int, i1: int, sums=None) -> np.ndarray:
    """Body rotation over samples [i0, i1) from raw gyro increments (uncompensated); ``sums``: their
    kernel sums (:func:`kfcal.models.attitude.move_sums` with _RAW), if computed ahead."""
    if sums is None:
        sums = move_sums(log.dtheta[i0:i1], log.dt, *_RAW)
    return compose(sums, i1 - i0, log.dt, np.eye(3), np.zeros(3))[0]


class Chain:
    """What matching, identifying and the pause test share: the body rotation of each move between rests
    from the raw gyros (the moves between ``intervals`` computed once, ahead on two threads: the kernel
    releases the GIL; others on demand), and the nominal attitude C_b^n of every position of the cube."""

    def __init__(self, log: ImuLog, seq: Sequence, intervals=()):
        self.log = log
        cube = seq.fixture()  # the ideal cube (theta = 0) at the slab's heading
        theta0 = np.zeros(cube.n)
        self.positions = [(a, b) for a in range(1, 7) for b in range(1, 7) if position_problem(a, b) is None]
        self.C = np.array([cube.attitude(theta0, p) for p in self.positions])  # (K, 3, 3)
        self.index = {p: k for k, p in enumerate(self.positions)}
        self.w_ie = omega_ie_n(seq.site.latitude_rad)
        moves = [(a.i1, b.i0) for a, b in zip(intervals, intervals[1:])]
        self._ahead = prefetch([(a, b, log.dtheta[a:b]) for a, b in moves], log.dt, *_RAW) if moves else {}

    def rotation(self, i0: int, i1: int) -> np.ndarray:
        """The body rotation over samples [i0, i1)."""
        f = self._ahead.get((i0, i1))
        return _integrate_gyro(self.log, i0, i1, None if f is None else f.result())

    def attitude_after(self, prev: Interval, pos, iv: Interval) -> np.ndarray:
        """C_b^n at rest ``iv`` that the gyros give after rest ``prev`` at position ``pos`` (nominal)."""
        T = self.log.t[iv.i0 - 1] - self.log.t[prev.i1 - 1]
        return exp_so3(-self.w_ie * T) @ self.C[self.index[tuple(pos)]] @ self.rotation(prev.i1, iv.i0)

    def nearest(self, C_b_n: np.ndarray, face: int | None = None) -> tuple[tuple, float]:
        """The position of the cube nearest to an attitude (with ``face`` on the slab, if given), and how
        far (deg)."""
        cos = np.clip((np.einsum("kij,ij->k", self.C, C_b_n) - 1.0) / 2.0, -1.0, 1.0)  # of C_k^T C's angle
        if face is not None:
            cos = np.where([p[0] == face for p in self.positions], cos, -2.0)
        k = int(np.argmax(cos))
        return self.positions[k], float(np.degrees(np.arccos(cos[k])))


def match_positions(log: ImuLog, seq: Sequence, intervals: list[Interval],
                    max_angle_deg: float = 10.0, chain: Chain | None = None) -> None:
    """Check detected rests against the sequence; raise KfcalError naming the position on mismatch.

    Checks: the count; then each rest (:func:`check_position`).
    """
    P = len(seq.positions)
    if len(intervals) != P:
        detail = ", ".join(f"{iv.t0:.1f}-{iv.t1:.1f} s" for iv in intervals[:60])
        raise KfcalError(f"found {len(intervals)} static intervals in the log but the sequence has {P} positions"
                         f" (static at: {detail}); --auto-positions identifies them from the data", path=log.path)
    chain = chain or Chain(log, seq, intervals)
    for i in range(P):
        check_position(log, seq, intervals, i, max_angle_deg, chain)


def check_position(log: ImuLog, seq: Sequence, intervals: list[Interval], i: int, max_angle_deg: float = 10.0,
                   chain: Chain | None = None):
    """Rest i against position i of the sequence: the face on the slab from the gravity direction, and
    the attitude the gyros carry from rest i-1 (:meth:`Chain.attitude_after`) against the position's
    nominal (ideal cube) one."""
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
    chain = chain or Chain(log, seq)
    C_prev = chain.C[chain.index[tuple(seq.positions[i - 1])]]
    C_gyro = chain.attitude_after(prev, seq.positions[i - 1], iv)
    err = np.degrees(np.linalg.norm(log_so3(chain.C[chain.index[(a, b)]].T @ C_gyro)))
    if err > max_angle_deg:
        rv = log_so3(C_gyro @ C_prev.T)  # the rotation since the previous position, in n
        q = turn_quarters(seq.positions[i - 1], seq.positions[i])
        what = (f"a turn of {np.degrees(rv[2]):+.1f} deg about up" if abs(rv[2]) > 0.9 * np.linalg.norm(rv)
                else f"a rotation of {np.degrees(np.linalg.norm(rv)):.1f} deg about "
                     f"[{', '.join(f'{c:.2f}' for c in rv / np.linalg.norm(rv))}] (ENU)")
        expect = (f"a turn of {(q if q != 3 else -1) * 90:+d} deg" if q is not None
                  else f"the tumble from {seq.positions[i - 1]} to {seq.positions[i]}")
        raise KfcalError(f"position {i + 1} ({a}, {b}): the gyros show {what} since the previous position,"
                         f" the sequence expects {expect} (mismatch {err:.1f} deg)", path=log.path, time=iv.t0)


PAUSE_ANGLE_DEG = 10.0  # a rest further than this from every position of the cube is a pause in a move


def pause_angle(log: ImuLog, seq: Sequence, iv: Interval, prev: Interval | None = None, prev_pos=None,
                cfg: StaticConfig | None = None, chain: Chain | None = None) -> float | None:
    """Is rest ``iv`` a pause in a move rather than a position?  The angle (deg) to the nearest position
    of the cube if it is further than a position can be, else None.  Gravity alone says it when it is
    off every face (``cfg.face_angle_deg``); after rest ``prev`` at position ``prev_pos`` (no gap
    between), the gyros' rotation since then says it when no position is within PAUSE_ANGLE_DEG (an
    operator holding the cube half-way through a turn is on a face, 45 deg from the next heading)."""
    if seq.fixture_name != "hexahedron":
        return None  # a pause is a rest at no position of the cube; other fixtures have no such test
    cfg = cfg or StaticConfig()
    off = off_face_deg(log, iv)
    if off > cfg.face_angle_deg:
        return off
    if prev is None or prev_pos is None or gap_between(log, prev.i1, iv.i0):
        return None
    chain = chain or Chain(log, seq)
    _, err = chain.nearest(chain.attitude_after(prev, prev_pos, iv))
    return err if err > PAUSE_ANGLE_DEG else None


def record_pause(pauses: list, faults: dict, iv: Interval, angle_deg: float) -> None:
    """A pause: its times and how far from a position in ``pauses`` (a log's), counted in ``faults``."""
    pauses.append((float(iv.t0), float(iv.t1), float(angle_deg)))
    faults["pauses_in_moves"] = faults.get("pauses_in_moves", 0) + 1


def drop_pauses(log: ImuLog, seq: Sequence, intervals: list[Interval], cfg: StaticConfig | None = None,
                auto: bool = False, chain: Chain | None = None) -> list[Interval]:
    """The rests that are positions (:func:`pause_angle`); the pauses are recorded (:func:`record_pause`)
    and their samples left to their moves.  The previous position is the sequence's (``auto``: the
    nearest position to the gyros' attitude, as :func:`identify_positions` finds it)."""
    if chain is None:
        chain = Chain(log, seq, intervals)
    kept: list = []
    pos = None  # the position of the last rest kept
    for iv in intervals:
        prev = kept[-1] if kept else None
        ang = pause_angle(log, seq, iv, prev, pos, cfg, chain)
        if ang is not None:
            record_pause(log.pauses, log.faults, iv, ang)
            continue
        kept.append(iv)
        k = len(kept) - 1
        if k == 0 or (not auto and k < len(seq.positions)):
            pos = tuple(seq.positions[min(k, len(seq.positions) - 1)])
        elif gap_between(log, prev.i1, iv.i0):
            pos = None  # the chain is broken: the next rest is checked by gravity alone
        else:
            pos = chain.nearest(chain.attitude_after(prev, pos, iv))[0]
    return kept


def identify_positions(log: ImuLog, seq: Sequence, intervals: list[Interval],
                       max_angle_deg: float = 10.0, chain: Chain | None = None) -> list[tuple[int, int]]:
    """Each rest's position from the data, given the first: the face on the slab from gravity,
    the face on the block from the rotation the gyros show since the previous rest."""
    chain = chain or Chain(log, seq, intervals)
    out = [tuple(seq.positions[0])]
    for i in range(1, len(intervals)):
        prev, iv = intervals[i - 1], intervals[i]
        if gap_between(log, prev.i1, iv.i0):
            raise KfcalError(f"rest {i + 1}: samples are missing while the cube moved before it, so its position "
                             "cannot be identified from the data: list the positions", path=log.path, time=iv.t0)
        f = block_sums(log.dvel[iv.i0:iv.i1], log.dtheta[iv.i0:iv.i1], np.array([0, iv.n]), np.zeros(6),
                       np.full(6, np.inf))[0][0, :3] / (iv.n * log.dt)
        a = face_on_slab_from_gravity(f)
        best, err = chain.nearest(chain.attitude_after(prev, out[-1], iv), face=a)
        if err > max_angle_deg:
            raise KfcalError(f"rest {i + 1}: no position of the cube fits the data (gravity says face {a} is on the "
                             f"slab; the nearest position, {best}, is {err:.1f} deg off)", path=log.path, time=iv.t0)
        out.append(best)
    return out


# -- other fixtures: the rests against the sequence (no cube positions to identify) -------------------

def rest_means(log: ImuLog, iv: Interval) -> tuple[np.ndarray, np.ndarray]:
    """A rest's mean outputs: specific force (m/s^2) and angular rate (rad/s), raw, in the sensor frame."""
    s = block_sums(log.dvel[iv.i0:iv.i1], log.dtheta[iv.i0:iv.i1], np.array([0, iv.n]), np.zeros(6),
                   np.full(6, np.inf))[0][0] / (iv.n * log.dt)
    return s[:3], s[3:]


def match_commanded(log: ImuLog, seq: Sequence, intervals: list[Interval], max_angle_deg: float = 10.0) -> None:
    """A turntable's rests against its program: one rest per commanded attitude, and each move's rotation
    (the raw gyros) against the commanded step; KfcalError naming the step and the time otherwise."""
    P = len(seq.positions)
    if len(intervals) != P:
        detail = ", ".join(f"{iv.t0:.1f}-{iv.t1:.1f} s" for iv in intervals[:60])
        raise KfcalError(f"found {len(intervals)} rests in the log but the turntable's program has {P} attitudes "
                         f"(initial_attitude_deg and {P - 1} steps; rests at: {detail})", path=log.path)
    for i in range(1, P):
        check_step(log, seq, intervals, i, max_angle_deg)


def check_step(log: ImuLog, seq: Sequence, intervals: list[Interval], i: int, max_angle_deg: float = 10.0,
               table=None) -> None:
    """A turntable's rest i against its program: the rotation the raw gyros show since rest i-1 against
    the commanded step (KfcalError naming the step and the time), within ``max_angle_deg`` plus what the
    gyros' errors may turn it by (3 sigma of their [prior]: a bias over the move, scale factor and
    misalignment over the step's angle)."""
    if i >= len(seq.positions):
        raise KfcalError(f"rest {i + 1} found but the turntable's program has only {len(seq.positions)} attitudes",
                         path=log.path, time=intervals[i].t0)
    prev, iv = intervals[i - 1], intervals[i]
    if i == 0 or gap_between(log, prev.i1, iv.i0):
        return  # the chain (re)starts there (the table's attitude is known): nothing to check
    table = table or seq.fixture()
    T = log.t[iv.i0 - 1] - log.t[prev.i1 - 1]
    C_gyro = exp_so3(-omega_ie_n(seq.site.latitude_rad) * T) @ table.C[i - 1] @ _integrate_gyro(log, prev.i1, iv.i0)
    err = np.degrees(np.linalg.norm(log_so3(table.C[i].T @ C_gyro)))
    axis, ang = seq.fixture_options["steps"][i - 1]
    pr = prior_sigmas(seq.prior)
    slack = 3.0 * (pr["gyro_bias"] / 3600.0 * T + (pr["gyro_scale"] * 1e-6 + pr["gyro_misalignment"] / 206264.8) * abs(ang))
    if err > max_angle_deg + slack:
        turned = np.degrees(np.linalg.norm(log_so3(table.C[i - 1].T @ C_gyro)))
        raise KfcalError(f"step {i} ({ang:+g} deg about {axis}): the gyros show a rotation of {turned:.1f} deg "
                         f"between rests {i} and {i + 1}, {err:.1f} deg from the commanded attitude (more than "
                         f"{max_angle_deg + slack:.1f} deg, what the gyros' [prior] allows)",
                         path=log.path, time=iv.t0)


def match_named(log: ImuLog, seq: Sequence, intervals: list[Interval]) -> None:
    """No fixture: every rest is a position; named rests must be as many as the rests found."""
    names = seq.fixture_options.get("names")
    if len(intervals) < 2:
        raise KfcalError(f"found {len(intervals)} rest(s) in the log: a calibration without a fixture needs rests in "
                         "several attitudes", path=log.path)
    if names is not None and len(names) != len(intervals):
        detail = ", ".join(f"{iv.t0:.1f}-{iv.t1:.1f} s" for iv in intervals[:60])
        raise KfcalError(f"[sequence] positions names {len(names)} rests but {len(intervals)} were found "
                         f"(at {detail})", path=log.path)
    for i in range(1, len(intervals)):
        _chain_holds(log, intervals, i)


def _chain_holds(log: ImuLog, intervals: list[Interval], i: int) -> None:
    """No fixture: the gyros alone carry the attitude to rest i, so no samples may be missing before it."""
    if gap_between(log, intervals[i - 1].i1, intervals[i].i0):
        raise KfcalError(f"samples are missing while the unit moved before rest {i + 1}: with no fixture the "
                         "gyros alone carry the attitude, so the rests after a gap cannot be placed",
                         path=log.path, time=intervals[i].t0)


EARTH_RATE_SEEN = 0.1  # the gyros see the Earth rate when their bias prior and a rest's noise are below this share of it


def rests_as_positions(log: ImuLog, seq: Sequence, intervals: list[Interval]) -> Sequence:
    """No fixture: the sequence with every rest found a position (0, 1, ...), the first rest's mean raw
    outputs (which level it at any parameters) and whether the gyros see the Earth rate there (its
    heading: when the prior of the gyro biases and the first rest's noise are below EARTH_RATE_SEEN of the
    Earth rate's horizontal part; else free)."""
    f_b, w_b = rest_means(log, intervals[0])
    w_h = 7.2921151467e-5 * np.cos(seq.site.latitude_rad)  # rad/s
    bias = prior_sigmas(seq.prior)["gyro_bias"] * params.DEG_PER_H
    iv = intervals[0]
    sd = np.std(log.dtheta[iv.i0:iv.i1], axis=0).max() / log.dt / np.sqrt(iv.n)  # the mean's white noise, rad/s
    seen = bool(max(bias, sd) < EARTH_RATE_SEEN * w_h)
    return replace(seq, positions=list(range(len(intervals))),
                   fixture_options={**seq.fixture_options, "first_rest": (f_b, w_b), "heading_known": seen,
                                    "rests": len(intervals)})


def check_hand_placed(log: ImuLog, seq: Sequence, intervals: list[Interval], i: int) -> Sequence:
    """No fixture, rest i (a followed log's newest): a position if the names allow one more and no gap
    broke the chain before it; the sequence with it (:func:`rests_as_positions`)."""
    n = seq.expected_positions
    if n is not None and i >= n:
        raise KfcalError(f"rest {i + 1} found but [sequence] positions names {n} rests", path=log.path,
                         time=intervals[i].t0)
    if i > 0:
        _chain_holds(log, intervals, i)
    return rests_as_positions(log, seq, intervals[:i + 1])


def check_rest(log: ImuLog, seq: Sequence, intervals: list[Interval], i: int) -> Sequence:
    """Rest i of a followed log against the sequence, as its fixture has it (the cube's position, a
    turntable's step, a hand placement); returns the sequence (with no fixture: grown by that rest)."""
    if seq.fixture_name == "hexahedron":
        check_position(log, seq, intervals, i)
    elif seq.fixture_name == "turntable":
        check_step(log, seq, intervals, i)
    else:
        return check_hand_placed(log, seq, intervals, i)
    return seq


def match_rests(log: ImuLog, seq: Sequence, intervals: list[Interval]) -> Sequence:
    """A whole log's rests against a sequence without a cube (every rest a position): a turntable's
    program checked step by step; no fixture's names and chain (:func:`rests_as_positions`)."""
    if seq.fixture_name == "turntable":
        match_commanded(log, seq, intervals)
        return seq
    match_named(log, seq, intervals)
    return rests_as_positions(log, seq, intervals)
