"""What the filter does with a log: anchors, contact updates, static blocks, moving blocks.

The plan is computed once from the matched static intervals, so that the
fast engine, the filterpy reference engine and the batch solver all use the
same data in the same way.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from kfcal.models import params
from kfcal.sequences.imulog import ImuLog
from kfcal.sequences.spikes import rest_spike_limits, spike_bounds
from kfcal.sequences.static import Interval, block_sums, gap_between

from .events import Anchor, Contact, Move, RestBlock, merged


@dataclass
class Plan:
    events: list = field(default_factory=list)  # kfcal.events: Anchor, Move, Contact, RestBlock
    spikes: int = 0
    reanchored: list = field(default_factory=list)  # positions where the attitude chain was restarted
    unused_samples: int = 0


def position_events(log: ImuLog, intervals: list[Interval], p: int, block_n: int, blocks_from: int | None = None,
                    fold: bool = True, fixture=None) -> tuple[list, int, bool]:
    """The events of position p: its move from p-1 (or an anchor), contact, rest blocks of block_n samples.

    ``blocks_from``: the blocks start there (a rest followed while it goes on:
    its first blocks were used already); ``fold``: a tail shorter than block_n/2
    joins the last block (off while the rest goes on, so that a complete
    block is never taken back); ``fixture``: whether it ties the position
    (a contact; default: it does, as the cube).  Returns (events, spike
    samples dropped, re-anchored).
    """
    iv = intervals[p]
    events = []
    reanchored = False
    if p == 0:
        events.append(Anchor(0, iv.t0))
    else:
        prev = intervals[p - 1]
        if gap_between(log, prev.i1, iv.i0):  # a gap while moving breaks the chain
            reanchored = True
            events.append(Anchor(p, iv.t0))
        else:
            events.append(Move(prev.i1, iv.i0, p))
    if not isinstance(events[-1], Anchor) and (fixture is None or fixture.ties(p)):  # an anchor is its contact
        events.append(Contact(p, iv.t0))
    dvel, dtheta = log.dvel[iv.i0:iv.i1], log.dtheta[iv.i0:iv.i1]
    # the spike statistics come from the whole rest, so a rest followed while it goes on gets the same
    med, lim = rest_spike_limits(dvel, dtheta, log.quanta)
    # block edges: blocks of block_n samples, a short tail folded into the last block
    b0 = 0 if blocks_from is None else blocks_from - iv.i0
    edges = list(range(b0, iv.n, block_n))
    if fold and len(edges) > 1 and iv.n - edges[-1] < block_n // 2:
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
            events.append(RestBlock(p, iv.i0 + int(e[j]), b1, float(log.t[b1 - 1]), int(counts[j]), r[:3], r[3:]))
    return events, spikes, reanchored


def build_plan(log: ImuLog, intervals: list[Interval], block_s: float = 1.0, fixture=None) -> Plan:
    plan = Plan()
    block_n = max(1, int(round(block_s / log.dt)))
    for p in range(len(intervals)):
        ev, spikes, re = position_events(log, intervals, p, block_n, fixture=fixture)
        plan.events += ev
        plan.spikes += spikes
        if re:
            plan.reanchored.append(p)
    plan.unused_samples = unused_samples(log, intervals)
    return plan


def unused_samples(log: ImuLog, intervals: list[Interval]) -> int:
    """Samples before the first rest and after the last: they do not enter the calibration."""
    return intervals[0].i0 + (len(log) - intervals[-1].i1)


def merge_rests(events: list, rejected_blocks=frozenset(), rejected_contacts=frozenset(), merge: bool = True,
                max_samples: float = np.inf) -> list:
    """The same events without the rejected rest blocks (by first sample) and contacts (by position),
    and with each position's accepted rest blocks merged into one block (``merge``), or into blocks of
    at most ``max_samples`` samples.

    For a filter linearised about a fixed point the rest blocks of a position
    share one H, so one update with their mean (weighted by length) carries
    exactly the information of all of them.  Where the biases drift a block
    measures the drift at its end while its mean holds the drift's mean over
    it: merged only up to the span where that difference stays a small part of
    the block's white noise (:func:`drift_merge_span`).
    """
    out = []
    for ev in events:
        if isinstance(ev, Contact) and ev.position in rejected_contacts:
            continue
        if not isinstance(ev, RestBlock):
            out.append(ev)
            continue
        if ev.i0 in rejected_blocks:
            continue
        last = out[-1] if merge and out and isinstance(out[-1], RestBlock) else None
        if last is not None and last.position == ev.position and ev.i1 - last.i0 <= max_samples:
            out[-1] = merged(last, ev)
        else:
            out.append(ev)
    return out


DRIFT_MERGE_FRACTION = 0.01  # the drift's mean against its end value over a merged block: this part of its noise


def drift_merge_span(layout, noise: "Noise") -> float:
    """The longest rest block (s) the filter may merge where the biases drift: over a block of T seconds
    the drift's end value and its mean differ by a variance of about q T / 3 (q the drift's rate
    density: a walk's, 2 sigma^2 / tau for a Gauss-Markov bias), against the block's white noise psd / T;
    T = sqrt(3 DRIFT_MERGE_FRACTION psd / q) keeps that below DRIFT_MERGE_FRACTION of it, for every
    channel (inf without drift)."""
    out = np.inf
    for sensor, axis, ch, _ in layout.channels:
        unit = params.UG if sensor == "accel" else params.DEG_PER_H
        psd = (noise.accel_psd if sensor == "accel" else noise.gyro_psd)[axis] / unit**2  # display units^2 s
        q = ch.q + (2.0 * ch.sigma**2 / ch.tau if ch.sigma > 0 else 0.0)
        if q > 0:
            out = min(out, float(np.sqrt(3.0 * DRIFT_MERGE_FRACTION * psd / q)))
    return out


@dataclass
class Noise:
    """White-noise densities per axis: gyro rad^2/s, accel (m/s^2)^2/s, as the filter uses them (R = density
    / block length); placement arcsec; where each came from: "given" (the sequence file's [noise]),
    "estimated" (gyro and accel: from the rests; placement: from the contact innovations) or, for the
    placement, "floor" (neither: the filter's smallest, PLACEMENT_FLOOR_ARCSEC); ``detail``: how the
    densities were found (:func:`estimate_noise`)."""

    gyro_psd: np.ndarray
    accel_psd: np.ndarray
    placement_arcsec: float
    gyro_source: str = "estimated"
    accel_source: str = "estimated"
    placement_source: str = "floor"
    detail: dict = field(default_factory=dict)
    # the gyros' bounded angle noise (a dithered laser gyro's residual, quantization), rad^2 per axis, and
    # their white density alone, rad^2/s: a move of any length integrates the white part over its
    # duration and adds the bounded part at its two ends (2 s^2), which gyro_psd (the rests' density,
    # N^2 + 2 s^2 / T for rests of T seconds) would get wrong for moves shorter or longer than the rests
    gyro_white_psd: np.ndarray | None = None
    gyro_angle_var: np.ndarray | None = None
    accel_white_psd: np.ndarray | None = None  # the same for the accelerometers ((m/s^2)^2/s; (m/s)^2)
    accel_velocity_var: np.ndarray | None = None
    # a move's attitude noise beyond the gyros' (1 sigma per axis, arcsec, isotropic): what the gyros do
    # in a hand move that their rest noise does not say (rate-dependent errors, the sampling of fast
    # turns); "none", or "estimated" from the moves' residuals where no fixture ties the attitudes
    # (kfcal.runner.OnlineFilter._noise_from_residuals)
    move_arcsec: float = 0.0
    move_source: str = "none"
    # a floor under each rest mean's variance (accel x, y, z (m/s^2)^2, gyro x, y, z (rad/s)^2) that does
    # not average down with the rest's length: a hand-placed unit's rests scatter beyond their white
    # noise (hysteresis, the placement's own errors); None, or estimated from the rests' residuals
    rest_floor_var: np.ndarray | None = None
    # per triad the bias instability: given in [noise], or estimated from the log (kfcal.instability.estimate)
    instability: dict = field(default_factory=dict)

    def rest_var(self, T: float, floor: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The variances of a T-second rest's mean outputs per axis (accel (m/s^2)^2, gyro (rad/s)^2):
        N^2 / T + 2 s^2 / T^2 where the white and bounded parts are known, else density / T; plus the
        rests' floor where one was estimated (``floor``: for a whole rest's mean; the parts of one rest
        share it, and their comparison leaves it out)."""
        out = []
        for psd, white, var in ((self.accel_psd, self.accel_white_psd, self.accel_velocity_var),
                                (self.gyro_psd, self.gyro_white_psd, self.gyro_angle_var)):
            out.append(psd / T if white is None else white / T + 2.0 * var / T**2)
        if floor and self.rest_floor_var is not None:
            out = [out[0] + self.rest_floor_var[:3], out[1] + self.rest_floor_var[3:]]
        return out[0], out[1]

    @property
    def move_end_var(self) -> np.ndarray | None:
        """The bounded angle variance a move gets at each of its two ends (rad^2 per axis,
        :func:`kfcal.models.attitude.end_angle_noise`): the gyros' bounded noise, and half the move
        noise's (isotropic: the two ends' sum is its variance)."""
        extra = 0.5 * (self.move_arcsec * params.ARCSEC) ** 2
        if self.gyro_angle_var is None:
            return None if extra == 0 else np.full(3, extra)
        return self.gyro_angle_var + extra

    @property
    def move_psd(self) -> np.ndarray:
        """The gyro density a move integrates (the white part)."""
        return self.gyro_psd if self.gyro_white_psd is None else self.gyro_white_psd



# The noise model of the rests: white rate noise of density N^2 (angle and velocity random walk) plus a
# bounded angle (velocity) noise of variance s^2 on the integrated output: quantization with carried
# residue (s^2 = q^2 / 12 for pulses of q), a dithered laser gyro's residual.  Summed over blocks of m
# samples the increments are W_j + e_j - e_(j-1): spectrum N^2 m dt + 2 s^2 (1 - cos 2 pi u) at block
# frequency u, and a rest of T seconds averages to N^2 / T + 2 s^2 / T^2: the bounded part dominates
# short blocks and fades over a rest.  (The Allan variance at 0.1 s alone, as before, read 0.1" pulses of
# a navigation-grade gyro at 100 Hz as several times its random walk.)  The two are fitted to the rests'
# periodograms (Whittle's approximation), binned in frequency so that a rest's share is a fixed-size sum:
# the white part is seen at the low frequencies where it dominates, however strong the quantization.
NOISE_BLOCK_S = 0.05  # s: the rests are summed over blocks of this (the bounded part's model holds exactly)
NOISE_BINS = np.geomspace(1e-4, 0.5, 25)  # edges of the periodogram's bins in block frequency (cycles/block)
NOISE_CLIP = 8.0  # block sums this many robust sigmas off the rest's median (spikes) are set to it
_TERMS_SHAPE = (len(NOISE_BINS), 8)  # per bin: periodogram sums of the 6 channels, sum of x, count; + totals


def _block(dt: float) -> int:
    return max(1, int(round(NOISE_BLOCK_S / dt)))


def noise_terms(log: ImuLog, iv: Interval) -> np.ndarray:
    """One rest's share of :func:`estimate_noise` (a followed log keeps these, not the rest's samples):
    per frequency bin, the periodogram sums of its block increments per channel [accel (3), gyro (3)],
    the sum of x = 2 (1 - cos 2 pi u) and the count; the last row holds [rest seconds, 1]."""
    out = np.zeros(_TERMS_SHAPE)
    out[-1, :2] = iv.n * log.dt, 1.0
    m = _block(log.dt)
    nb = iv.n // m
    if nb < 8:
        return out
    x = block_sums(log.dvel[iv.i0:iv.i1], log.dtheta[iv.i0:iv.i1], np.arange(0, nb * m + 1, m),
                   np.zeros(6), np.full(6, np.inf))[0]
    med, lim = spike_bounds(x, log.quanta, NOISE_CLIP)
    x = np.where(np.abs(x - med) > lim, med, x)
    # a Hann taper: the bounded part's spectrum rises as u^2, and a plain window's sidelobes would leak it
    # into the low frequencies that tell the white part; the two lowest bins (the mean's) are left out
    w = np.sin(np.pi * (np.arange(nb) + 0.5) / nb) ** 2
    spec = np.abs(np.fft.rfft((x - x.mean(axis=0)) * w[:, None], axis=0)[2:nb // 2 + 1]) ** 2 / (w @ w)
    u = np.arange(2, nb // 2 + 1) / nb
    b = np.clip(np.searchsorted(NOISE_BINS, u, side="right") - 1, 0, len(NOISE_BINS) - 2)
    for c in range(6):
        out[:-1, c] = np.bincount(b, weights=spec[:, c], minlength=len(NOISE_BINS) - 1)
    out[:-1, 6] = np.bincount(b, weights=2.0 * (1.0 - np.cos(2 * np.pi * u)), minlength=len(NOISE_BINS) - 1)
    out[:-1, 7] = np.bincount(b, minlength=len(NOISE_BINS) - 1)
    return out


def _fit_channel(i_mean, x_mean, count):
    """Whittle's fit of the binned periodogram: E[I] = a + b x, each bin's mean with variance S^2 / count
    (iteratively reweighted least squares), a, b >= 0 (a: the white block variance, b: s^2)."""
    w = count.astype(float)
    a = b = 0.0
    for _ in range(30):
        W, Wx, Wxx, Wy, Wxy = w.sum(), w @ x_mean, w @ (x_mean * x_mean), w @ i_mean, w @ (x_mean * i_mean)
        det = W * Wxx - Wx * Wx
        a_new, b_new = (Wy * Wxx - Wx * Wxy) / det, (W * Wxy - Wx * Wy) / det
        if b_new < 0:
            a_new, b_new = Wy / W, 0.0
        elif a_new < 0:
            a_new, b_new = 0.0, Wxy / Wxx
        if abs(a_new - a) <= 1e-9 * (a_new + 1e-300) and abs(b_new - b) <= 1e-9 * (b_new + 1e-300):
            break
        a, b = a_new, b_new
        S = np.maximum(a + b * x_mean, 1e-300)
        w = count / (S * S)
    return a_new, b_new


def fit_terms(t: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(white density N^2 per channel, (unit)^2/s; bounded part s^2) fitted to summed :func:`noise_terms`
    ``t`` of rests sampled at ``dt``; channels [accel (3), gyro (3)]."""
    cnt = t[:-1, 7]
    ok = cnt > 0
    block = _block(dt) * dt
    white, s_e2 = np.zeros(6), np.zeros(6)
    for c in range(6):
        a, b = _fit_channel(t[:-1, c][ok] / cnt[ok], t[:-1, 6][ok] / cnt[ok], cnt[ok])
        white[c], s_e2[c] = a / block, b
    return white, s_e2


def estimate_noise(log: ImuLog, intervals: list[Interval], terms: list | None = None, each: list | None = None):
    """The rests' noise (see NOISE_BLOCK_S): per channel the white density N^2 and the bounded part s^2,
    fitted to the rests' periodograms, robust to spikes.  Returns (gyro density rad^2/s, accel density
    (m/s^2)^2/s, detail): the densities the filter uses are N^2 + 2 s^2 / T for the mean rest length T
    (its rest updates have R = density / T, which then holds for a whole rest; the quantization's and
    dither's share is reported in ``detail``; ``parts``: the white densities and bounded variances per
    channel, SI, as the filter takes them).  ``terms``: :func:`noise_terms` of rests no longer in memory.
    ``each``: a list given to receive the :func:`noise_terms` of each of ``intervals``.  A rest with no
    noise at all gives zeros (the runner's floor raises them)."""
    mine = [noise_terms(log, iv) for iv in intervals]
    if each is not None:
        each.extend(mine)
    t = sum(mine, np.zeros(_TERMS_SHAPE))
    t = t + sum(terms or [], np.zeros(_TERMS_SHAPE))
    rests, t_ref = t[-1, 1], t[-1, 0] / max(t[-1, 1], 1.0)
    cnt = t[:-1, 7]
    ok = cnt > 0
    if not ok.any():
        raise ValueError("no rest long enough to estimate noise")
    white, s_e2 = fit_terms(t, log.dt)
    psd = white + 2.0 * s_e2 / t_ref
    detail = {
        "model": "white noise N plus bounded angle/velocity noise s (quantization, dither), fitted to the rests' "
                 "periodograms; the filter's density is N^2 + 2 s^2 / T for rests of T seconds",
        "rests": int(rests), "mean_rest_s": float(t_ref), "periodogram_values": int(cnt.sum()),
        "gyro_white_arw_deg_rth": (np.sqrt(white[3:]) * 180 / np.pi * 60).tolist(),
        "gyro_angle_noise_arcsec": (np.sqrt(s_e2[3:]) / params.ARCSEC).tolist(),
        "accel_white_vrw_ug_rthz": (np.sqrt(white[:3]) / params.UG).tolist(),
        "accel_velocity_noise_ug_s": (np.sqrt(s_e2[:3]) / params.UG).tolist(),
    }
    parts = {"gyro_white_psd": white[3:], "gyro_angle_var": s_e2[3:], "accel_white_psd": white[:3],
             "accel_velocity_var": s_e2[:3]}
    return psd[3:], psd[:3], detail, parts


def rescale_for_time_base(events: list, terms: dict, rho: float, rate_mask) -> list:
    """A followed log's final time base (its interval times ``rho``) applied to what its given-back rests
    left.  Rate channels were made increments with the preliminary interval: their samples are rescaled
    by rho (:meth:`~kfcal.sequences.imulog.SampleBuffer.rescale`), their noise terms (squared increments)
    by rho^2, their rest means (sum / (n dt)) do not change; increment channels keep their samples and
    noise terms, their rest means change by 1/rho.  ``rate_mask``: [gyro (3), accel (3)] hold rates.
    Returns the events (``terms`` is changed in place)."""
    rate = np.asarray(rate_mask, bool)
    f_g = np.where(rate[:3], 1.0, 1.0 / rho)
    f_a = np.where(rate[3:], 1.0, 1.0 / rho)
    f2 = np.where(np.concatenate([rate[3:], rate[:3]]), rho * rho, 1.0)  # terms' channels: [accel, gyro]
    for k, v in terms.items():
        v = v.copy()
        v[:-1, :6] *= f2
        terms[k] = v
    return [replace(ev, accel_mean=ev.accel_mean * f_a, gyro_mean=ev.gyro_mean * f_g)
            if isinstance(ev, RestBlock) else ev for ev in events]


# -- as data (checkpoints): plain lists, numbers and strings, no code (the events': kfcal.events) ----

_BOUNDED_PARTS = ("gyro_white_psd", "gyro_angle_var", "accel_white_psd", "accel_velocity_var")  # optional arrays


def noise_to_data(n: Noise) -> dict:
    return {"gyro_psd": [float(v) for v in n.gyro_psd], "accel_psd": [float(v) for v in n.accel_psd],
            "placement_arcsec": float(n.placement_arcsec), "gyro_source": n.gyro_source,
            "accel_source": n.accel_source, "placement_source": n.placement_source, "detail": n.detail,
            "move_arcsec": float(n.move_arcsec), "move_source": n.move_source,
            "rest_floor_var": None if n.rest_floor_var is None else [float(v) for v in n.rest_floor_var],
            "instability": n.instability,
            **{k: None if getattr(n, k) is None else [float(v) for v in getattr(n, k)] for k in _BOUNDED_PARTS}}


def noise_from_data(d: dict) -> Noise:
    return Noise(np.array(d["gyro_psd"], float), np.array(d["accel_psd"], float), float(d["placement_arcsec"]),
                 str(d["gyro_source"]), str(d["accel_source"]), str(d["placement_source"]), dict(d["detail"]),
                 **{k: None if d[k] is None else np.array(d[k], float) for k in _BOUNDED_PARTS},
                 move_arcsec=float(d.get("move_arcsec", 0.0)), move_source=str(d.get("move_source", "none")),
                 rest_floor_var=None if d.get("rest_floor_var") is None else np.array(d["rest_floor_var"], float),
                 instability=dict(d.get("instability", {})))  # a checkpoint of before: none
