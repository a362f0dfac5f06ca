"""What the filter does with a log: anchors, contact updates, static blocks, moving blocks.

The plan is computed once from the matched static intervals, so that the
fast engine, the filterpy reference engine and the batch solver all use the
same data in the same way.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kfcal.sequences.imulog import ImuLog
from kfcal.sequences.static import Interval, block_sums, gap_between

SPIKE_SIGMAS = 8.0  # a sample this far from its rest's median (robust sigma) is a spike


@dataclass
class StaticBlock:
    position: int
    i0: int
    i1: int
    t_end: float
    n: int  # samples used (spikes removed)
    accel_mean: np.ndarray  # m/s^2, mean output
    gyro_mean: np.ndarray  # rad/s, mean output


@dataclass
class Plan:
    events: list = field(default_factory=list)  # ("anchor", p) ("contact", p, t) ("static", blk) ("move", i0, i1, p_to)
    spikes: int = 0
    reanchored: list = field(default_factory=list)  # positions where the attitude chain was restarted
    unused_samples: int = 0


def _spike_limits(dvel: np.ndarray, dtheta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(median, SPIKE_SIGMAS robust sigmas) of a rest's samples, per channel [dvel, dtheta]
    (statistics on <= 1000 samples: the 8-sigma limit to within about 5 %)."""
    k = max(1, len(dvel) // 1000)
    sub = np.vstack([dvel[::k].T, dtheta[::k].T])  # one (6, m) array: two medians for the six channels
    med = np.median(sub, axis=1)
    mad = np.median(np.abs(sub - med[:, None]), axis=1) * 1.4826
    return med, SPIKE_SIGMAS * np.where(mad > 0, mad, np.inf)


def position_events(log: ImuLog, intervals: list[Interval], p: int, nb: int, blocks_from: int | None = None,
                    fold: bool = True) -> tuple[list, int, bool]:
    """The events of position p: its move from p-1 (or an anchor), contact, rest blocks of nb samples.

    ``blocks_from``: the blocks start there (a rest followed while it goes on:
    its first blocks were used already); ``fold``: a tail shorter than nb/2
    joins the last block (off while the rest goes on, so that a complete
    block is never taken back).  Returns (events, spike samples dropped,
    re-anchored).
    """
    iv = intervals[p]
    events = []
    reanchored = False
    if p == 0:
        events.append(("anchor", 0))
    else:
        prev = intervals[p - 1]
        if gap_between(log, prev.i1, iv.i0):  # a gap while moving breaks the chain
            reanchored = True
            events.append(("anchor", p))
        else:
            events.append(("move", prev.i1, iv.i0, p))
    if events[-1][0] != "anchor":  # an anchor is its position's contact update
        events.append(("contact", p, iv.t0))
    dvel, dtheta = log.dvel[iv.i0:iv.i1], log.dtheta[iv.i0:iv.i1]
    # the spike statistics come from the whole rest, so a rest followed while it goes on gets the same
    med, lim = _spike_limits(dvel, dtheta)
    # block edges: blocks of nb samples, a short tail folded into the last block
    b0 = 0 if blocks_from is None else blocks_from - iv.i0
    edges = list(range(b0, iv.n, nb))
    if fold and len(edges) > 1 and iv.n - edges[-1] < nb // 2:
        edges.pop()
    edges.append(iv.n)
    # with the part before b0 as a first block, one pass also counts the spikes of the whole rest
    sums, counts = block_sums(dvel, dtheta, np.array([0] + edges, dtype=np.int64), med, lim)
    spikes = int(iv.n - counts.sum())
    sums, counts, e = sums[1:], counts[1:], np.array(edges)
    for j in range(len(e) - 1):
        if counts[j]:
            r = sums[j] / (counts[j] * log.dt)
            b1 = iv.i0 + int(e[j + 1])
            events.append(("static", StaticBlock(p, iv.i0 + int(e[j]), b1, float(log.t[b1 - 1]),
                                                 int(counts[j]), r[:3], r[3:])))
    return events, spikes, reanchored


def build_plan(log: ImuLog, intervals: list[Interval], block_s: float = 1.0) -> Plan:
    plan = Plan()
    nb = max(1, int(round(block_s / log.dt)))
    for p in range(len(intervals)):
        ev, spikes, re = position_events(log, intervals, p, nb)
        plan.events += ev
        plan.spikes += spikes
        if re:
            plan.reanchored.append(p)
    plan.unused_samples = unused_samples(log, intervals)
    return plan


def unused_samples(log: ImuLog, intervals: list[Interval]) -> int:
    """Samples before the first rest and after the last: they do not enter the calibration."""
    return intervals[0].i0 + (len(log) - intervals[-1].i1)


def merge_rests(events: list, rejected_blocks=frozenset(), rejected_contacts=frozenset()) -> list:
    """The same events without the rejected rest blocks (by first sample) and contacts (by position),
    and with each position's accepted rest blocks merged into one block.

    For a filter linearised about a fixed point the rest blocks of a position
    share one H, so one update with their mean (weighted by length) carries
    exactly the information of all of them.
    """
    out = []
    for ev in events:
        if ev[0] == "contact" and ev[1] in rejected_contacts:
            continue
        if ev[0] != "static":
            out.append(ev)
            continue
        b = ev[1]
        if b.i0 in rejected_blocks:
            continue
        last = out[-1][1] if out and out[-1][0] == "static" else None
        if last is not None and last.position == b.position:
            n = last.n + b.n
            out[-1] = ("static", StaticBlock(b.position, last.i0, b.i1, b.t_end, n,
                                             (last.accel_mean * last.n + b.accel_mean * b.n) / n,
                                             (last.gyro_mean * last.n + b.gyro_mean * b.n) / n))
        else:
            out.append(ev)
    return out


@dataclass
class Noise:
    """White-noise densities per axis: gyro rad^2/s, accel (m/s^2)^2/s; placement arcsec; where each
    came from: "given" (the sequence file's [noise]), "estimated" (gyro and accel: from the rests;
    placement: from the contact innovations) or, for the placement, "floor" (neither: the filter's
    smallest, PLACEMENT_FLOOR_ARCSEC)."""

    gyro_psd: np.ndarray
    accel_psd: np.ndarray
    placement_arcsec: float
    gyro_source: str = "estimated"
    accel_source: str = "estimated"
    placement_source: str = "floor"


def noise_terms(log: ImuLog, iv: Interval, tau_s: float = 0.1) -> np.ndarray:
    """One rest's share of :func:`estimate_noise`: [accel (3), gyro (3), count] (a followed log keeps
    these, not the rest's samples)."""
    m = max(1, int(round(tau_s / log.dt)))
    n = (iv.n // m) * m
    out = np.zeros(7)
    if n < 3 * m:
        return out
    sums = block_sums(log.dvel[iv.i0:iv.i1], log.dtheta[iv.i0:iv.i1], np.arange(0, n + 1, m),
                      np.zeros(6), np.full(6, np.inf))[0]
    d = np.diff(sums / (m * log.dt), axis=0)
    # median of squared differences, scaled to the mean for Gaussian noise: robust to spikes
    out[:6] = np.median(d * d, axis=0) / 0.4549364231195728 * 0.5 * len(d)
    out[6] = n // m - 1
    return out


def estimate_noise(log: ImuLog, intervals: list[Interval], tau_s: float = 0.1,
                   terms: list | None = None) -> tuple[np.ndarray, np.ndarray]:
    """White-noise densities (gyro rad^2/s, accel (m/s^2)^2/s) from the rests: the Allan variance at
    tau_s, robust to quantization.  ``terms``: :func:`noise_terms` of rests no longer in memory."""
    t = sum((noise_terms(log, iv, tau_s) for iv in intervals), np.zeros(7)) + sum(terms or [], np.zeros(7))
    if t[6] == 0:
        raise ValueError("no rest long enough to estimate noise")
    tau = max(1, int(round(tau_s / log.dt))) * log.dt
    return t[3:6] / t[6] * tau, t[:3] / t[6] * tau


# -- as data (checkpoints): plain lists, numbers and strings, no code -----------------------------------

def events_to_data(events: list) -> list:
    out = []
    for ev in events:
        if ev[0] == "static":
            b = ev[1]
            out.append(["static", int(b.position), int(b.i0), int(b.i1), float(b.t_end), int(b.n),
                        [float(v) for v in b.accel_mean], [float(v) for v in b.gyro_mean]])
        elif ev[0] == "contact":
            out.append(["contact", int(ev[1]), float(ev[2])])
        else:  # anchor, move: integers
            out.append([ev[0], *(int(v) for v in ev[1:])])
    return out


def events_from_data(data: list) -> list:
    out = []
    for ev in data:
        if ev[0] == "static":
            p, i0, i1, t, n, a, g = ev[1:]
            out.append(("static", StaticBlock(int(p), int(i0), int(i1), float(t), int(n), np.array(a, float),
                                              np.array(g, float))))
        elif ev[0] == "contact":
            out.append(("contact", int(ev[1]), float(ev[2])))
        elif ev[0] in ("anchor", "move"):
            out.append((ev[0], *(int(v) for v in ev[1:])))
        else:
            raise ValueError(f"unknown event {ev[0]!r}")
    return out


def noise_to_data(n: Noise) -> dict:
    return {"gyro_psd": [float(v) for v in n.gyro_psd], "accel_psd": [float(v) for v in n.accel_psd],
            "placement_arcsec": float(n.placement_arcsec), "gyro_source": n.gyro_source,
            "accel_source": n.accel_source, "placement_source": n.placement_source}


def noise_from_data(d: dict) -> Noise:
    return Noise(np.array(d["gyro_psd"], float), np.array(d["accel_psd"], float), float(d["placement_arcsec"]),
                 str(d["gyro_source"]), str(d["accel_source"]), str(d["placement_source"]))
