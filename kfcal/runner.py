"""The runner over a log: detection, matching, noise, the filter passes, the result."""
from __future__ import annotations

import threading
from dataclasses import dataclass, field, replace

import numpy as np

from kfcal.models import params
from kfcal.sequences.imulog import ImuLog
from kfcal.sequences.reader import read_log
from kfcal.sequences.spikes import repair_spikes
from kfcal.sequences.seqfile import Sequence, load_sequence
from kfcal.sequences.matching import identify_positions, match_positions
from kfcal.sequences.static import StaticConfig, detect_static

from kfcal.models.errors import KfcalError
from . import kernels
from .filter import FastEngine, RunStats, run_plan
from .plan import Noise, Plan, build_plan, estimate_noise, merge_rests

MODELS = ("hexahedron", "traditional")
WEAK_RATIO = 0.3  # posterior/prior sigma above this: the data say little (weakly observable)


@dataclass
class Options:
    model: str = "hexahedron"
    method: str = "filter"  # or "batch"
    block_s: float = 1.0
    block_samples: int = 1000
    max_passes: int = 4
    max_restarts: int = 20  # bound on reruns of the data so far during the run
    relinearize_sigma: float = 3.0  # rerun the data so far when the estimate moved this far from theta_lin
    converged_sigma: float = 1e-2  # stop relinearising when no estimate moved more than this many sigma
    static: StaticConfig = field(default_factory=StaticConfig)
    engine: str = "fast"  # or "reference" (filterpy, slow)
    auto_positions: bool = False  # identify positions from the data, given the first
    repair_spikes: bool = True  # replace isolated one-sample glitches (counted in the result)


@dataclass
class Prepared:
    log: ImuLog
    seq: Sequence
    intervals: list
    plan: object
    noise: Noise


def prior(model: str):
    """(theta_prior SI, prior sigma display, fixed mask) of a model variant."""
    if model not in MODELS:
        raise KfcalError(f"unknown model {model!r} (known: {', '.join(MODELS)})")
    fixed = np.zeros(params.N_PARAMS, bool)
    if model == "traditional":
        fixed[params.FACE_SLICE] = True
    return np.zeros(params.N_PARAMS), params.PRIOR_SIGMA.copy(), fixed


def prepare(log: ImuLog | str, seq: Sequence | str, opts: Options) -> Prepared:
    if not isinstance(seq, Sequence):
        seq = load_sequence(seq)
    if not isinstance(log, ImuLog):
        log = read_log(log)
    if opts.repair_spikes:
        n = repair_spikes(log)
        if n:
            log.faults["spike_samples_repaired"] = log.faults.get("spike_samples_repaired", 0) + n
    intervals = detect_static(log, seq.site.gravity_mps2, opts.static)
    kernels.ready("propagate")  # the moves' kernel (a first run's helper may still be compiling it)
    if opts.auto_positions:
        if not intervals:
            raise KfcalError("no rest found in the log", path=log.path)
        seq = replace(seq, positions=identify_positions(log, seq, intervals), scheme="auto")
    match_positions(log, seq, intervals)
    plan = build_plan(log, intervals, block_length(log, opts))
    return Prepared(log, seq, intervals, plan, noise_for(log, intervals, seq))


def block_length(log, opts: Options) -> float:
    """Rest blocks of at least opts.block_s and opts.block_samples: the live view's cadence at high
    rates, and a bounded number of updates a second of log at low rates."""
    return max(opts.block_s, opts.block_samples * log.dt)


def noise_for(log, intervals, seq, terms=None) -> Noise:
    """The noise levels: the sequence file's where it gives them, else estimated from the rests
    (``terms``: see :func:`kfcal.plan.estimate_noise`)."""
    gyro_psd, accel_psd = estimate_noise(log, intervals, terms=terms)
    source = "estimated from the rests"
    nz = seq.noise
    if "gyro_arw_deg_rth" in nz:
        gyro_psd = np.full(3, (nz["gyro_arw_deg_rth"] * np.pi / 180 / 60) ** 2)
        source = "given"
    if "accel_vrw_ug_rthz" in nz:
        accel_psd = np.full(3, (nz["accel_vrw_ug_rthz"] * params.UG) ** 2)
        source = "given"
    return Noise(gyro_psd, accel_psd, nz.get("placement_arcsec", 0.0), source)


def make_engine(kind: str, theta_prior, sigma, fixed, theta_lin=None):
    if kind == "fast":
        return FastEngine(theta_prior, sigma, fixed, theta_lin)
    if kind == "reference":
        from .reference import ReferenceEngine

        return ReferenceEngine(theta_prior, sigma, fixed, theta_lin)
    raise KfcalError(f"unknown engine {kind!r}")


def _replay_stats(stats: RunStats) -> RunStats:
    """Replays keep the gating decisions and counts of the run; their innovations are those of the data."""
    return RunStats(rejected=dict(stats.rejected), rejected_blocks=set(stats.rejected_blocks))


STOP = threading.Event()  # set (by a signal handler) to end a run at the next event, keeping what it has


class OnlineFilter:
    """The filter over a log position by position, relinearised as needed.

    The engine runs linearised about theta_lin (see :mod:`kfcal.filter`).
    After each position, if the estimate has moved more than
    ``opts.relinearize_sigma`` of its sigma away from theta_lin, the data so
    far are run again about the new estimate (this happens a few times at
    the start, when the estimate moves by thousands of sigma).
    :meth:`finish` then repeats full passes until no estimate moves by more
    than ``opts.converged_sigma``.  Batch runs and followed logs both go
    through here, so they give the same result on the same data.

    If :data:`STOP` is set during :meth:`add`, the run ends at the next event
    and :meth:`add` returns False; :meth:`finish` then relinearises the data
    processed so far and the last entry of ``passes`` says ``interrupted``.
    """

    def __init__(self, log, seq, noise, opts: Options, on_update=None, on_note=None):
        self.log, self.seq, self.noise, self.opts = log, seq, noise, opts
        self.on_update, self.on_note = on_update, on_note
        self.theta0, self.sigma0, self.fixed = prior(opts.model)
        # An ideal cube cannot fit data from a real one: every block would fail the gate, so the
        # traditional model runs ungated (its innovation statistics then say how badly it fits).
        self.gating = opts.model != "traditional"
        self.events: list = []
        self.lin = self.theta0.copy()
        self.passes: list = []
        self.restarts = 0
        self.interrupted = False
        self.sigma_history: list = []  # sigma (display units) after each position
        self.stats = RunStats()
        self.eng = self._engine()

    def _engine(self):
        return make_engine(self.opts.engine, self.theta0, self.sigma0, self.fixed, theta_lin=self.lin)

    def drift(self) -> float:
        e = self.eng
        return float(np.max(np.abs(params.from_si(e.theta - self.lin)) / np.where(e.sigma > 0, e.sigma, 1.0)))

    def _merged(self) -> list:
        """merge_rests of the events so far, extended as events come (a replay would redo it all)."""
        merged, upto = getattr(self, "_merged_cache", ([], 0))
        if upto < len(self.events):
            new = self.events[upto:]
            if merged and merged[-1][0] == "static":  # a rest may go on across the two parts
                new = [merged.pop()] + new
            merged += merge_rests(new, self.stats.rejected_blocks)
        self._merged_cache = (merged, len(self.events))
        return merged

    def _replay(self):
        self.eng = self._engine()
        self.stats = run_plan(self.eng, Plan(events=list(self._merged())), self.log, self.seq, self.noise,
                              stats=_replay_stats(self.stats), gating=False)

    def add(self, new_events: list, position_done: bool = True) -> bool:
        """Run events of a position (its move, anchor or contact, rest blocks); with ``position_done``
        (its last events) the relinearisation check follows."""
        st = run_plan(self.eng, Plan(events=new_events), self.log, self.seq, self.noise, self.on_update,
                      stats=self.stats, gating=self.gating, should_stop=STOP.is_set)
        self.stats = st
        if st.stopped_at is not None:
            self.events += new_events[:st.stopped_at]
            self.interrupted = True
            return False
        self.events += new_events
        if not position_done:
            return True
        d = self.drift()
        if d > self.opts.relinearize_sigma and self.restarts < self.opts.max_restarts:
            self.restarts += 1
            self.lin = self.eng.theta.copy()
            if self.on_note is not None:
                ev = self.events[-1]
                self.on_note(ev[1].t_end if ev[0] == "static" else None,
                             f"relinearised: the estimate moved {d:.3g} sigma from the linearisation point; "
                             f"data so far run again about it")
            self.passes.append({"after_event": len(self.events) - 1, "kind": "relinearize", "moved_sigma": d})
            self._replay()
        self.sigma_history.append(self.eng.sigma.copy())
        return True

    def finish(self):
        """Relinearise to convergence. Returns (engine, stats, passes)."""
        opts = self.opts
        if getattr(self, "replay_first", False):  # e.g. the noise levels changed (a followed log's end)
            self._replay()
        for _ in range(opts.max_passes):
            d = self.drift()
            if d <= opts.converged_sigma:
                break
            self.lin = self.eng.theta.copy()
            self.passes.append({"after_event": len(self.events) - 1, "kind": "final", "moved_sigma": d})
            self._replay()
        self._placement_from_contacts()
        d = self.drift()
        if d > opts.converged_sigma and not self.interrupted:
            # Gauss-Newton (what relinearising is) can fail on a model that does not fit its data
            # (large residuals, e.g. the traditional model on a real cube): take the damped batch
            # solution as the linearisation point; one pass about it stays there.
            from .batch import solve_batch

            prep = Prepared(self.log, self.seq, None, Plan(events=self.events), self.noise)
            self.lin, _, _ = solve_batch(prep, self.theta0, self.sigma0, self.fixed)
            self.passes.append({"kind": "batch_linearization_point", "moved_sigma": d})
            self._replay()
            d = self.drift()
        self.passes.append({"kind": "converged" if d <= opts.converged_sigma else "not_converged", "moved_sigma": d})
        if self.interrupted:
            self.passes.append({"kind": "interrupted", "events_done": len(self.events),
                                "t_reached": _time_of(self.log, self.events)})
        return self.eng, self.stats, self.passes


    def _placement_from_contacts(self):
        """Estimate the placement repeatability when the contact innovations say it was too small.

        The contact innovations' squares against their predicted variances: a
        ratio above PLACEMENT_RATIO (about 4 sigma for 50 positions) means the
        placement is worse than assumed.  The excess variance is split between
        the two contacts each innovation sees, the data are run again, and so on
        until the ratio is near one (at most 6 times).  Not for the traditional
        model (its misfit is the faces', not the placement's), nor when the
        sequence file gives the repeatability.
        """
        if self.opts.model == "traditional" or "placement_arcsec" in self.seq.noise or self.interrupted:
            return
        from dataclasses import replace as dc_replace

        for _ in range(6):
            c = self.stats.contacts
            if len(c) < PLACEMENT_MIN_CONTACTS:
                return
            r = np.concatenate([y * y for y, _ in c])
            v = np.concatenate([vv for _, vv in c])
            ratio = float(np.mean(r / v))  # 1 when the contact innovations are as predicted
            if ratio < (PLACEMENT_RATIO if self.noise.source != "placement estimated" else 1.1):
                return
            w = 1.0 / v**2  # var(y^2) = 2 v^2: the tight (late) contacts carry the estimate
            excess = float(np.sum(w * (r - v)) / np.sum(w))
            old = max(self.noise.placement_arcsec, 0.01)
            new = float(np.sqrt(old**2 + max(excess, 0.0) / 2.0))
            self.noise = dc_replace(self.noise, placement_arcsec=new, source="placement estimated")
            self.passes.append({"kind": "placement", "contact_ratio": float(ratio), "placement_arcsec": new})
            self._replay()
            for _ in range(self.opts.max_passes):  # relinearise about the new noise's estimate
                if self.drift() <= self.opts.converged_sigma:
                    break
                self.lin = self.eng.theta.copy()
                self._replay()


PLACEMENT_MIN_CONTACTS = 8
PLACEMENT_RATIO = 1.5


def split_by_position(events: list) -> list[list]:
    """The plan's events grouped per position (each group starts with its move or anchor)."""
    groups: list = []
    for ev in events:
        if ev[0] in ("move", "anchor") or not groups:
            groups.append([])
        groups[-1].append(ev)
    return groups


def run_filter(prep: Prepared, opts: Options, on_update=None, on_note=None):
    """The filter over a prepared log (see :class:`OnlineFilter`). Returns (engine, stats, passes)."""
    of = OnlineFilter(prep.log, prep.seq, prep.noise, opts, on_update, on_note)
    for group in split_by_position(prep.plan.events):
        if not of.add(group):
            break
    out = of.finish()
    prep.noise = of.noise  # the placement repeatability may have been estimated
    return out


def _time_of(log, events) -> float:
    """The log time reached after ``events``."""
    for ev in reversed(events):
        if ev[0] == "static":
            return float(ev[1].t_end)
        if ev[0] == "move":
            return float(log.t[ev[2] - 1])
    return float(log.t[0])
