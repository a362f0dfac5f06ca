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


def _spike_limits(dvel: np.ndarray, dtheta: np.ndarray, quanta=None) -> tuple[np.ndarray, np.ndarray]:
    """(median, SPIKE_SIGMAS robust sigmas) of a rest's samples, per channel [dvel, dtheta]
    (statistics on <= 1000 samples: the 8-sigma limit to within about 5 %).  ``quanta``: the outputs'
    quanta [gyro, accel] (:func:`kfcal.sequences.spikes.output_quanta`): a channel's robust sigma is at
    least its quantum (a pulse channel that is mostly one value has a median deviation of zero)."""
    k = max(1, len(dvel) // 1000)
    sub = np.vstack([dvel[::k].T, dtheta[::k].T])  # one (6, m) array: two medians for the six channels
    med = np.median(sub, axis=1)
    mad = np.median(np.abs(sub - med[:, None]), axis=1) * 1.4826
    if quanta is not None:
        mad = np.maximum(mad, np.concatenate([quanta[3:], quanta[:3]]))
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
    med, lim = _spike_limits(dvel, dtheta, log.quanta)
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
    plan.unused_samples = intervals[0].i0 + (len(log) - intervals[-1].i1)
    return plan


def merge_rests(events: list, rejected_blocks=frozenset()) -> list:
    """The same events with each position's accepted rest blocks merged into one block.

    For a filter linearised about a fixed point the rest blocks of a position
    share one H, so one update with their mean (weighted by length) carries
    exactly the information of all of them.
    """
    out = []
    for ev in events:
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
    """White-noise densities per axis: gyro rad^2/s, accel (m/s^2)^2/s, as the filter uses them (R = density
    / block length); placement arcsec; ``detail``: how the densities were found (:func:`estimate_noise`)."""

    gyro_psd: np.ndarray
    accel_psd: np.ndarray
    placement_arcsec: float
    source: str = "estimated"
    detail: dict = field(default_factory=dict)


# The noise model of the rests: white rate noise of density N^2 (angle and velocity random walk) plus a
# bounded angle (velocity) noise of variance s_e^2 on the integrated output: quantization with carried
# residue (s_e^2 = q^2 / 12 for pulses of q), a dithered laser gyro's residual.  Its Allan variance is
# N^2 / tau + 3 s_e^2 / tau^2, and a rest of T seconds averages to N^2 / T + 2 s_e^2 / T^2: the bounded
# part matters at short blocks and fades over a rest.  At tau = 0.1 s alone (as before) 0.1" pulses of a
# navigation-grade gyro at 100 Hz would read as several times its random walk.
NOISE_TAUS = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)  # s: the Allan variance's cluster times
NOISE_CLIP = 79.0  # squared differences above 79 times their median (6 sigma for Gaussian noise) are spikes
_TERMS_SHAPE = (len(NOISE_TAUS) + 1, 12)


def _taus(dt: float):
    """[(block multiple f of the base block, base block samples m1)] per cluster time (f = 0: a duplicate)."""
    m1 = max(1, int(round(NOISE_TAUS[0] / dt)))
    out, seen = [], set()
    for tau in NOISE_TAUS:
        f = max(1, int(round(tau / (m1 * dt))))
        out.append(0 if f in seen else f)
        seen.add(f)
    return out, m1


def noise_terms(log: ImuLog, iv: Interval) -> np.ndarray:
    """One rest's share of :func:`estimate_noise` (a followed log keeps these, not the rest's samples):
    per cluster time, the sums of squared differences of consecutive block-mean rates and their counts,
    per channel [accel (3), gyro (3)]; the last row holds [rest seconds, 1]."""
    out = np.zeros(_TERMS_SHAPE)
    out[-1, :2] = iv.n * log.dt, 1.0
    fs, m1 = _taus(log.dt)
    nb = iv.n // m1
    if nb < 3:
        return out
    sums = block_sums(log.dvel[iv.i0:iv.i1], log.dtheta[iv.i0:iv.i1], np.arange(0, nb * m1 + 1, m1),
                      np.zeros(6), np.full(6, np.inf))[0]
    for j, f in enumerate(fs):
        k = nb // f if f else 0
        if k < 3:
            continue
        d = np.diff(sums[:k * f].reshape(k, f, 6).sum(axis=1), axis=0) / (f * m1 * log.dt)
        d2 = d * d
        med = np.median(d2, axis=0)
        ok = (d2 <= NOISE_CLIP * med) | (med == 0)  # spikes left out
        out[j, :6] = np.where(ok, d2, 0.0).sum(axis=0)
        out[j, 6:] = ok.sum(axis=0)
    return out


def _fit_channel(y, w, x):
    """Weighted least squares y = a + b x with a, b >= 0 (a: the white density, b: 3 s_e^2)."""
    W, Wx, Wxx, Wy, Wxy = w.sum(), w @ x, w @ (x * x), w @ y, w @ (x * y)
    det = W * Wxx - Wx * Wx
    a, b = (Wy * Wxx - Wx * Wxy) / det, (W * Wxy - Wx * Wy) / det
    if b < 0 or not np.isfinite(b):
        return Wy / W, 0.0
    if a < 0:
        return 0.0, Wxy / Wxx
    return a, b


def estimate_noise(log: ImuLog, intervals: list[Interval], terms: list | None = None):
    """The rests' noise (see NOISE_TAUS): per channel the white density N^2 and the bounded part s_e^2,
    fitted to the Allan variance at the cluster times the rests allow, robust to spikes.  Returns
    (gyro density rad^2/s, accel density (m/s^2)^2/s, detail): the densities the filter uses are
    N^2 + 2 s_e^2 / T for the mean rest length T (its rest updates have R = density / T, which then holds
    for a whole rest; the quantization's share is reported in ``detail``).  ``terms``:
    :func:`noise_terms` of rests no longer in memory."""
    t = sum((noise_terms(log, iv) for iv in intervals), np.zeros(_TERMS_SHAPE))
    t = t + sum(terms or [], np.zeros(_TERMS_SHAPE))
    fs, m1 = _taus(log.dt)
    tau = np.array([f * m1 * log.dt for f in fs])
    rests, t_ref = t[-1, 1], t[-1, 0] / max(t[-1, 1], 1.0)
    white, bounded = np.zeros(6), np.zeros(6)
    used = []
    for c in range(6):
        cnt, s = t[:-1, 6 + c], t[:-1, c]
        ok = (cnt >= 2) & (np.array(fs) > 0) & (s > 0)
        if not ok.any():
            if cnt.sum() == 0:
                raise ValueError("no rest long enough to estimate noise")
            continue
        y = s[ok] / (2 * cnt[ok]) * tau[ok]  # Allan variance times tau
        white[c], bounded[c] = _fit_channel(y, cnt[ok] / (2 * y * y), 3.0 / tau[ok])
        used = tau[ok]
    s_e2 = bounded / 3.0
    psd = white + 2.0 * s_e2 / t_ref
    if np.any(psd <= 0):
        raise ValueError("the rests show no noise")
    detail = {
        "model": "white noise plus bounded angle/velocity noise (quantization, dither): Allan variance "
                 "N^2/tau + 3 s^2/tau^2 over the rests; the filter's density is N^2 + 2 s^2 / T",
        "rests": int(rests), "mean_rest_s": float(t_ref),
        "cluster_times_s": [float(x) for x in used],
        "gyro_white_arw_deg_rth": (np.sqrt(white[3:]) * 180 / np.pi * 60).tolist(),
        "gyro_angle_noise_arcsec": (np.sqrt(s_e2[3:]) * 180 / np.pi * 3600).tolist(),
        "accel_white_vrw_ug_rthz": (np.sqrt(white[:3]) / 9.80665e-6).tolist(),
        "accel_velocity_noise_ug_s": (np.sqrt(s_e2[:3]) / 9.80665e-6).tolist(),
    }
    return psd[3:], psd[:3], detail


def rescale_for_time_base(events: list, terms: dict, rho: float, rate_mask) -> list:
    """A followed log's final time base (its interval times ``rho``) applied to what its given-back rests
    left: rest block means of the increment channels (mean = sum / (n dt)) by 1/rho, and their noise
    terms (squared mean rates) by 1/rho^2; rate channels were made increments with dt, so their means
    do not change.  ``rate_mask``: [gyro (3), accel (3)] hold rates.  Returns the events (``terms`` is
    changed in place)."""
    from dataclasses import replace

    inc = ~np.asarray(rate_mask, bool)
    f_g = np.where(inc[:3], 1.0 / rho, 1.0)
    f_a = np.where(inc[3:], 1.0 / rho, 1.0)
    f2 = np.concatenate([f_a, f_g]) ** 2
    for k, v in terms.items():
        v = v.copy()
        v[:-1, :6] *= f2
        terms[k] = v
    return [("static", replace(ev[1], accel_mean=ev[1].accel_mean * f_a, gyro_mean=ev[1].gyro_mean * f_g))
            if ev[0] == "static" else ev for ev in events]
