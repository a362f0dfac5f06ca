"""The runner over a log: detection, matching, noise, the filter passes, the result."""
from __future__ import annotations

import threading
from dataclasses import dataclass, field, replace

import numpy as np

from kfcal.models import params
from kfcal.sequences.imulog import ImuLog
from kfcal.sequences.reader import read_log
from kfcal.sequences.spikes import repair_spikes
from kfcal.models.fixtures import FIXTURES
from kfcal.sequences.seqfile import Sequence, load_sequence, prior_sigmas
from kfcal.sequences.matching import Chain, drop_pauses, identify_positions, match_positions, match_rests
from kfcal.sequences.static import StaticConfig, detect_static

from kfcal.models.errors import KfcalError
from . import chi2, events, instability, kernels, state
from .batch import solve_batch
from .earlystop import reported_sigma
from .events import Anchor, Move, RestBlock, time_of
from .health import prior_problem
from .filter import GATE_PROBABILITY, GATES, PLACEMENT_FLOOR_ARCSEC, FastEngine, RunStats, run_plan
from .fixture import apply_prior
from .outliers import decide
from .plan import (Noise, Plan, build_plan, drift_merge_span, estimate_noise, merge_rests, noise_from_data,
                   noise_to_data)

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
    prior: object = None  # a kfcal.fixture.FixturePrior: the fixture's groups from a previous result


@dataclass
class Prepared:
    log: ImuLog
    seq: Sequence
    intervals: list
    plan: object
    noise: Noise
    sigma_history: list = field(default_factory=list)  # the filter's 1-sigma after each position (its live pass)
    noise_terms: dict = field(default_factory=dict)  # position -> its rest's kfcal.plan.noise_terms (the estimate's)

    @property
    def layout(self):
        """The state layout of the sequence's model (:func:`kfcal.state.layout`)."""
        return state.of_sequence(self.seq)


def prior(model: str, fixture=None, layout=None, seq: Sequence | None = None):
    """(theta_prior SI, prior sigma display, fixed mask) of a model variant in ``layout`` (default: the
    paper's); with ``fixture`` (a :class:`kfcal.fixture.FixturePrior`) its groups' estimates and sigmas;
    ``seq``: its [prior] table (grade, per-group sigmas) and the parameters its fixture holds."""
    if model not in MODELS:
        raise KfcalError(f"unknown model {model!r} (known: {', '.join(MODELS)})")
    ps = (layout or state.DEFAULT).params
    fixed = np.zeros(ps.n, bool)
    if model == "traditional":
        if not ps.has("faces"):
            raise KfcalError("--model traditional is the ideal cube (its faces held at zero): there is no cube in "
                             f"a sequence with fixture = \"{seq.fixture_name if seq else '?'}\"")
        fixed[ps.slices["faces"]] = True
    theta0, sigma0 = np.zeros(ps.n), ps.prior_sigma.copy()
    if seq is not None:
        for key, s in prior_sigmas(seq.prior).items():
            if ps.has(key):  # the extra terms' keys where the model has them
                sigma0[ps.slices[key]] = s
        held = FIXTURES[seq.fixture_name].held
        fixed[[ps.index[n] for n in held]] = True
    if fixture is not None:
        theta0, cov0 = apply_prior(theta0, np.diag(sigma0**2), fixed, fixture)
        sigma0 = np.sqrt(np.diag(cov0))
    return theta0, sigma0, fixed


def prior_covariance(model: str, fixture=None, layout=None, seq=None) -> np.ndarray | None:
    """The prior covariance (display units) where it is not diagonal (a fixture prior), else None."""
    if fixture is None:
        return None
    theta0, sigma0, fixed = prior(model, layout=layout, seq=seq)
    return apply_prior(theta0, np.diag(sigma0**2), fixed, fixture)[1]


def prepare(log: ImuLog | str, seq: Sequence | str, opts: Options) -> Prepared:
    if not isinstance(seq, Sequence):
        seq = load_sequence(seq)
    if not isinstance(log, ImuLog):
        log = read_log(log, fmt=seq.log_format)
    if opts.repair_spikes:
        n = repair_spikes(log)
        if n:
            log.faults["spike_samples_repaired"] = log.faults.get("spike_samples_repaired", 0) + n
    rests = detect_static(log, seq.site.gravity_mps2, opts.static, short=log.short_rests)
    if log.short_rests:
        log.faults["short_rests_left_out"] = len(log.short_rests)
    kernels.ready("propagate")  # the moves' kernel (a first run's helper may still be compiling it)
    if seq.fixture_name == "hexahedron":  # the cube's positions: pauses told apart, positions identified, checked
        chain = Chain(log, seq, rests)  # the moves' rotations, once for the pause test, identifying and matching
        kernels.ready("blocks")  # the rests' sums, the helper's next
        intervals = drop_pauses(log, seq, rests, opts.static, auto=opts.auto_positions, chain=chain)
        if opts.auto_positions:
            if not intervals:
                raise KfcalError("no rest found in the log", path=log.path)
            seq = replace(seq, positions=identify_positions(log, seq, intervals, chain=chain), scheme="auto")
        match_positions(log, seq, intervals, chain=chain)
    else:
        kernels.ready("blocks")
        intervals, seq = rests, match_rests(log, seq, rests)
    each: list = []  # each rest's noise terms: the certificate's per-rest noise (kfcal.diagnostics)
    noise = noise_for(log, intervals, seq, each=each)
    plan = build_plan(log, intervals, block_length(log, opts), seq.fixture(state.layout(seq.fixture_name).params))
    return Prepared(log, seq, intervals, plan, noise, noise_terms=dict(enumerate(each)))


# The smallest noise densities the filter uses: below the best units (0.0001 deg/rt(h) HRGs, 1 ug/rt(Hz)
# accelerometers) by a hundred, above what double precision leaves of a noise-free log (another tool's
# simulation), whose rests would otherwise give a singular covariance.
NOISE_FLOOR = {"gyro": (1e-6 * np.pi / 180 / 60) ** 2, "accel": (0.01 * params.UG) ** 2}  # rad^2/s, (m/s^2)^2/s


def _floor(noise: Noise) -> None:
    """Estimated densities below NOISE_FLOOR raised to it, their source "floor" (said in the result)."""
    for sensor in ("gyro", "accel"):
        psd = getattr(noise, f"{sensor}_psd")
        low = psd < NOISE_FLOOR[sensor]
        if low.any():
            setattr(noise, f"{sensor}_psd", np.where(low, NOISE_FLOOR[sensor], psd))
            setattr(noise, f"{sensor}_source", "floor")
            white = getattr(noise, f"{sensor}_white_psd")
            if white is not None:
                setattr(noise, f"{sensor}_white_psd", np.maximum(white, NOISE_FLOOR[sensor]))


def block_length(log, opts: Options) -> float:
    """Rest blocks of at least opts.block_s and opts.block_samples: the live view's cadence at high
    rates, and a bounded number of updates a second of log at low rates."""
    return max(opts.block_s, opts.block_samples * log.dt)


def noise_for(log, intervals, seq, terms=None, each=None) -> Noise:
    """The noise levels: the sequence file's where it gives them, else estimated from the rests
    (``terms``, ``each``: see :func:`kfcal.plan.estimate_noise`)."""
    gyro_psd, accel_psd, detail, parts = estimate_noise(log, intervals, terms=terms, each=each)
    nz = seq.noise
    out = Noise(gyro_psd, accel_psd, nz.get("placement_arcsec", 0.0),
                placement_source="given" if "placement_arcsec" in nz else "floor", detail=detail, **parts)
    _floor(out)
    if "gyro_arw_deg_rth" in nz:  # given: white, for the rests and the moves alike
        out.gyro_psd, out.gyro_source = np.full(3, (nz["gyro_arw_deg_rth"] * np.pi / 180 / 60) ** 2), "given"
        out.gyro_white_psd = out.gyro_angle_var = None
    if "accel_vrw_ug_rthz" in nz:
        out.accel_psd, out.accel_source = np.full(3, (nz["accel_vrw_ug_rthz"] * params.UG) ** 2), "given"
        out.accel_white_psd = out.accel_velocity_var = None
    return out


def make_engine(kind: str, layout, theta_prior, sigma, fixed, theta_lin, prior_cov=None):
    if kind == "fast":
        return FastEngine(layout, theta_prior, sigma, fixed, theta_lin, prior_cov)
    if kind == "reference":
        from .reference import ReferenceEngine  # filterpy (0.5 s to import): only for the reference engine

        return ReferenceEngine(layout, theta_prior, sigma, fixed, theta_lin, prior_cov)
    raise KfcalError(f"unknown engine {kind!r}")


def _replay_stats(stats: RunStats) -> RunStats:
    """Replays keep the outlier decisions of the run; their innovations are those of the data."""
    return RunStats(outliers=stats.outliers.copy())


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
        self.layout = state.of_sequence(seq)
        self.fixture = seq.fixture(self.layout.params)
        self.theta0, self.sigma0, self.fixed = prior(opts.model, opts.prior, self.layout, seq)
        self.cov0 = prior_covariance(opts.model, opts.prior, self.layout, seq)  # None: diagonal
        # An ideal cube cannot fit data from a real one: every block would fail the gate, so the
        # traditional model runs ungated (its innovation statistics then say how badly it fits).
        # Contacts are gated live only when the placement repeatability is given: otherwise it is
        # estimated at the end, and every contact would fail against the floor (the final decisions
        # are taken again then, see finish).
        self.final_gates = () if opts.model == "traditional" else GATES
        self.gates = tuple(g for g in self.final_gates if g == "rest" or "placement_arcsec" in seq.noise)
        self.events: list = []
        self.lin = self.theta0.copy()
        first = seq.fixture_options.get("first_rest") if seq.fixture_name == "none" else None
        if first is not None:  # no fixture: linearise first about the first rest's gyro output as the biases
            b = self.layout.params.triad("gyro")[3:6]  # (a MEMS unit's several deg/s; the prior is unchanged)
            self.lin[b] = np.where(self.fixed[b], self.lin[b], first[1])
        self.passes: list = []
        self.restarts = 0
        self.interrupted = False
        self.sigma_history: list = []  # sigma (display units) after each position
        self.stats = RunStats()
        self._recovering = False  # inside _recover (a second loss there is an error)
        self.eng = self._engine()

    def to_data(self) -> dict:
        """The filter's state as plain data (a checkpoint); :meth:`load_data` takes it back."""
        return {"model": self.opts.model, "events": events.to_data(self.events), "lin": self.lin.tolist(),
                "passes": self.passes, "restarts": self.restarts, "interrupted": self.interrupted,
                "sigma_history": [s.tolist() for s in self.sigma_history], "stats": self.stats.to_data(),
                "noise": noise_to_data(self.noise), "engine": self.eng.to_data()}

    def load_data(self, d: dict) -> None:
        if d["model"] != self.opts.model:
            raise ValueError(f"the checkpoint is of the {d['model']} model, not {self.opts.model}")
        self.events, self.lin = events.from_data(d["events"]), np.array(d["lin"], float)
        self.passes, self.restarts, self.interrupted = list(d["passes"]), int(d["restarts"]), bool(d["interrupted"])
        self.sigma_history = [np.array(s, float) for s in d["sigma_history"]]
        self.stats, self.noise = RunStats.from_data(d["stats"]), noise_from_data(d["noise"])
        self.eng = self._engine()
        self.eng.load_data(d["engine"])
        self._merged_cache = ([], 0)

    def _engine(self):
        return make_engine(self.opts.engine, self.layout, self.theta0, self.sigma0, self.fixed, theta_lin=self.lin,
                           prior_cov=self.cov0)

    def drift(self) -> float:
        e = self.eng
        return float(np.max(np.abs(self.layout.params.from_si(e.theta - self.lin)) / np.where(e.sigma > 0, e.sigma, 1.0)))

    def _merged(self) -> list:
        """merge_rests of the events so far, extended as events come (a replay would redo it all)."""
        merged, upto = getattr(self, "_merged_cache", ([], 0))
        if upto < len(self.events):
            new = self.events[upto:]
            if merged and isinstance(merged[-1], RestBlock):  # a rest may go on across the two parts
                new = [merged.pop()] + new
            merged += merge_rests(new, self.stats.outliers.blocks, self.stats.outliers.contacts,
                                  max_samples=drift_merge_span(self.layout, self.noise) / self.log.dt)
        self._merged_cache = (merged, len(self.events))
        return merged

    def _replay(self):
        """The data so far again, about theta_lin, with the decisions taken (merged rests, no gates)."""
        self.eng = self._engine()
        try:
            self.stats = run_plan(self.eng, Plan(events=list(self._merged())), self.log, self.seq, self.noise,
                                  stats=_replay_stats(self.stats), gates=(), fixture=self.fixture)
        except np.linalg.LinAlgError:
            self._recover()

    def _recover(self):
        """The covariance lost its positive definiteness: a model far from its data (the traditional
        model on a cube with large face errors), linearised where the early positions pulled it, far
        off.  Take the damped batch solution of the data so far as the linearisation point and run them
        again about it; if that fails too, the model cannot be fitted (an error, not a traceback)."""
        if self._recovering:
            raise KfcalError(f"the {self.opts.model} model cannot be fitted to this log: the filter's covariance "
                             "lost its positive definiteness even about the batch solution")
        self._recovering = True
        try:
            self._linearise_at_batch({"why": "the covariance lost its positive definiteness"})
        except np.linalg.LinAlgError:
            raise KfcalError(f"the {self.opts.model} model cannot be fitted to this log (the batch solver fails "
                             "too)") from None
        finally:
            self._recovering = False

    def _linearise_at_batch(self, note: dict) -> None:
        """theta_lin at the batch solver's (damped) solution of the data so far, and the data run again."""
        prep = Prepared(self.log, self.seq, None, Plan(events=self.events), self.noise)
        self.lin, _, _ = solve_batch(prep, self.theta0, self.sigma0, self.fixed, outliers=self.stats.outliers,
                                     prior_cov=self.cov0)
        self.passes.append({"after_event": len(self.events) - 1, "kind": "batch_linearization_point", **note})
        self._merged_cache = ([], 0)
        self._replay()

    def add(self, new_events: list, position_done: bool = True) -> bool:
        """Run events of a position (its move, anchor or contact, rest blocks); with ``position_done``
        (its last events) the relinearisation check follows."""
        try:
            st = run_plan(self.eng, Plan(events=new_events), self.log, self.seq, self.noise, self.on_update,
                          stats=self.stats, gates=self.gates, should_stop=STOP.is_set, fixture=self.fixture)
        except np.linalg.LinAlgError:  # the events are in the data so far: _recover runs them
            self.events += new_events
            self._recover()
            st = self.stats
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
                self.on_note(ev.t_end if isinstance(ev, RestBlock) else None,
                             f"relinearised: the estimate moved {d:.3g} sigma from the linearisation point; "
                             f"data so far run again about it")
            self.passes.append({"after_event": len(self.events) - 1, "kind": "relinearize", "moved_sigma": d})
            self._replay()
        self.sigma_history.append(reported_sigma(self.eng))
        return True

    def finish(self):
        """Relinearise to convergence, with the outliers decided again at the final linearisation.
        Returns (engine, stats, passes)."""
        opts = self.opts
        if getattr(self, "replay_first", False):  # e.g. the noise levels changed (a followed log's end)
            self._replay()
        self._converge("final")
        if not self.interrupted:
            for _ in range(OUTLIER_ROUNDS):
                self._placement_from_contacts()
                if not self._redecide_outliers():
                    break
            self._noise_from_residuals()
        d = self.drift()
        if d > opts.converged_sigma and not self.interrupted:
            # Gauss-Newton (what relinearising is) can fail on a model that does not fit its data
            # (large residuals, e.g. the traditional model on a real cube): one pass about the damped
            # batch solution stays there
            self._linearise_at_batch({"why": "relinearisation did not converge", "moved_sigma": d})
            d = self.drift()
        self.passes.append({"kind": "converged" if d <= opts.converged_sigma else "not_converged", "moved_sigma": d})
        if self.interrupted:
            self.passes.append({"kind": "interrupted", "events_done": len(self.events),
                                "t_reached": _time_of(self.log, self.events)})
        return self.eng, self.stats, self.passes

    def _converge(self, kind: str) -> None:
        """Passes about the latest estimate until no estimate moves by more than converged_sigma.  Passes
        that move it further each time (Gauss-Newton diverging: errors of MEMS size far from the
        linearisation point, no fixture to hold the attitudes) take the damped batch solution instead."""
        last = np.inf
        for _ in range(self.opts.max_passes):
            d = self.drift()
            if d <= self.opts.converged_sigma:
                return
            if d > last and d > DIVERGED_SIGMA and not self._recovering and self.opts.model != "traditional":
                self._linearise_at_batch({"why": "relinearisation diverged", "moved_sigma": d})
                last = np.inf
                continue
            last = d
            self.lin = self.eng.theta.copy()
            self.passes.append({"after_event": len(self.events) - 1, "kind": kind, "moved_sigma": d})
            self._replay()

    def _redecide_outliers(self) -> bool:
        """The outliers decided again at the final linearisation, with all the data in view
        (:mod:`kfcal.outliers`), not against the first pass's poor one.  If the decisions changed, the
        data are run again with them and relinearised.  Returns True then."""
        if not self.final_gates:
            return False
        anchors = {e.position for e in self.events if isinstance(e, Anchor)}
        prep = Prepared(self.log, self.seq, None, None, self.noise)
        new = decide(self.events, prep, self.theta0, self.sigma0, self.fixed, self.eng.theta, anchors, self.cov0)
        changed = not new.same_decisions(self.stats.outliers)
        self.stats.outliers = new
        if changed:
            self._merged_cache = ([], 0)
            self.passes.append({"kind": "outliers", "rejected_rest_blocks": len(new.blocks),
                                "rejected_contacts": len(new.contacts), "moved_sigma": self.drift()})
            self._replay()
            self._converge("final")
        return changed

    def _placement_from_contacts(self):
        """Estimate the placement repeatability when the contact innovations say it was too small.

        The contact innovations' squares against their predicted variances: a
        robust ratio (their median over chi-square's) above PLACEMENT_RATIO
        (about 4 sigma for 50 positions) means the placement is worse than
        assumed.  The excess variance (of the contacts that are not outliers) is
        split between the two contacts each innovation sees, the data are run
        again, and so on until the ratio is within 10 % of one (at most
        PLACEMENT_MAX_ROUNDS times); once estimated, it may also come down (an
        estimate made while an outlier was still in).  Not for the traditional
        model (its misfit is the faces', not the placement's), nor when the
        sequence file gives the repeatability.
        """
        if (self.opts.model == "traditional" or "placement_arcsec" in self.seq.noise or self.interrupted
                or not self.fixture.estimates_placement):
            return
        for _ in range(PLACEMENT_MAX_ROUNDS):
            c = self.stats.contacts  # of the last pass: the contacts decided to be outliers are not in it
            if len(c) < PLACEMENT_MIN_CONTACTS:
                return
            r = np.concatenate([y * y for y, _, _ in c])
            v = np.concatenate([vv for _, vv, _ in c])
            # robust (a median), so that one badly seated position does not inflate the placement of all:
            # 1 when the contact innovations are as predicted
            ratio = float(np.median(r / v) / CHI2_1_MEDIAN)
            if not _needs(ratio, self.noise.placement_source == "estimated", PLACEMENT_RATIO):
                return
            keep = r / v <= OUTLIER_SQUARE * ratio  # the estimate from the contacts that are not outliers
            w = 1.0 / v[keep] ** 2  # var(y^2) = 2 v^2: the tight (late) contacts carry the estimate
            excess = float(np.sum(w * (r[keep] - v[keep])) / np.sum(w))  # < 0: the placement was overstated
            old = max(self.noise.placement_arcsec, PLACEMENT_FLOOR_ARCSEC)
            new = float(np.sqrt(max(old**2 + excess / 2.0, PLACEMENT_FLOOR_ARCSEC**2)))
            self.noise = replace(self.noise, placement_arcsec=new, placement_source="estimated")
            self.passes.append({"kind": "placement", "contact_ratio": ratio, "placement_arcsec": new})
            self._replay()
            self._converge("placement")  # relinearise about the new noise's estimate


    def _noise_from_residuals(self):
        """Estimate what the final batch solution's residuals say the noise model lacks, for a fixture
        that ties no attitude (hand placement, a turntable's commanded attitudes: the cube's contacts
        estimate a placement instead), and run the data again with it:

        - a move noise, when the moves say the gyros carry the attitude worse than their rest noise
          predicts (a hand move's rate-dependent errors, the sampling of fast turns): an isotropic
          attitude noise per move; from the ratio of the moves' whitened residual squares to what the
          model expects of them (3 each, less its leverage); on simulated hand moves it comes out 6-19 %
          low (four seeds: part of a move's error goes into the next rest's attitude);
        - for a hand placement (``fixture.estimates_rest_floor``), a floor under each rest mean's
          variance per triad, when the rests scatter beyond their white noise (a MEMS unit's rests
          disagree by a tenth of a milli-g where a rest's white noise is tens of micro-g): without it the
          sigmas are the white noise's, and the two halves of a recording disagree by several; from the
          same ratio over the rests (the rests that fit badly are what the floor is: those that fit too
          badly to be data were decided outliers before).

        A ratio of FLOOR_RATIO or more scales its variance so that the ratio becomes one (ratio v - (v -
        s^2), v the predicted variance, s^2 the part estimated); rounds (the data run again, the
        outliers decided again) until every ratio is within 10 % of one, at most PLACEMENT_MAX_ROUNDS.
        Not for the traditional model, nor an interrupted run, nor while an estimate is beyond its prior
        (health's ``prior_too_narrow``: a noise estimated then would hide it).  The result's noise says
        what was estimated (``move_arcsec``, ``rest_floor_ug``, ``rest_floor_deg_h``).
        """
        if self.opts.model == "traditional" or self.interrupted or self.fixture.estimates_placement:
            return
        ps = self.layout.params
        for _ in range(PLACEMENT_MAX_ROUNDS):
            if prior_problem(ps, ps.from_si(self.eng.theta), ps.from_si(self.theta0), self.sigma0, self.fixed):
                return  # the data pull an estimate beyond its prior: that, not the noise, is what they say
            out, new = self.stats.outliers, {}
            m = out.moves
            if m is not None and len(m.sq) >= FLOOR_MIN:
                ratio = float(np.sum(m.sq) / max(np.sum(m.expected), 1.0))
                if _needs(ratio, self.noise.move_source == "estimated"):
                    q = float(np.median(m.var_arcsec2))  # the moves' predicted variance per axis, arcsec^2
                    new.update(move_arcsec=float(np.sqrt(_rescaled(ratio, q, self.noise.move_arcsec**2))),
                               move_source="estimated")
                    self.passes.append({"kind": "move_noise", "ratio": ratio, "move_arcsec": new["move_arcsec"]})
            rs = out.rests
            if self.fixture.estimates_rest_floor and rs is not None and len(rs.r) >= FLOOR_MIN:
                floor = np.zeros(6) if self.noise.rest_floor_var is None else self.noise.rest_floor_var.copy()
                for tr, c in (("accel", slice(0, 3)), ("gyro", slice(3, 6))):
                    expect = sum(float(np.trace(rs.cov[k])) for k in range(c.start, c.stop))
                    ratio = float(np.sum(rs.r[:, c] ** 2) / max(expect, 1.0))
                    if _needs(ratio, bool(floor[c].any())):
                        v = float(np.mean(rs.sigma[:, c] ** 2))  # a rest mean's variance, its floor included
                        floor[c] = _rescaled(ratio, v, floor[c][0])
                        new["rest_floor_var"] = floor
                        self.passes.append({"kind": "rest_floor", "triad": tr, "ratio": ratio,
                                            "floor": float(np.sqrt(floor[c][0]) / (params.UG if tr == "accel"
                                                                                   else params.DEG_PER_H)),
                                            "unit": "ug" if tr == "accel" else "deg/h"})
            if not new:
                return
            self.noise = replace(self.noise, **new)
            self._replay()
            self._converge("noise")  # relinearise about the new noise's estimate
            self._redecide_outliers()  # and the residuals at the new solution


def _rescaled(ratio: float, predicted: float, part: float) -> float:
    """The estimated ``part`` of a ``predicted`` variance that makes the residuals' ratio one."""
    return max(ratio * predicted - (predicted - part), 0.0)


def _needs(ratio: float, estimated: bool, threshold: float = None) -> bool:
    """A noise part to estimate (its residuals' ratio at ``threshold``, default FLOOR_RATIO, or above) or,
    once estimated, to estimate again (the ratio not yet within 10 % of one)."""
    return ratio >= (FLOOR_RATIO if threshold is None else threshold) if not estimated \
        else abs(ratio - 1) >= PLACEMENT_RATIO_DONE - 1


FLOOR_MIN = 8  # fewer moves or rests say too little about their noise
FLOOR_RATIO = 1.5  # residual squares over their expectation above this: 3.7 sigma for 18 moves' 54 components
DIVERGED_SIGMA = 10.0  # passes moving the estimate by more than this, and more each time, are diverging
PLACEMENT_MIN_CONTACTS = 8  # fewer contact innovations say too little about the placement
PLACEMENT_RATIO = 1.5  # contact innovations' mean normalised square above this: about 4 sigma for 50 positions
PLACEMENT_RATIO_DONE = 1.1  # once estimated, rounds go on until the ratio is within 10 % of one
PLACEMENT_MAX_ROUNDS = 6  # the estimate converges in two or three rounds; this bounds a misbehaving log
CHI2_1_MEDIAN = 0.454936423119572  # the median of chi-square with one degree of freedom
OUTLIER_SQUARE = chi2.isf(GATE_PROBABILITY, 1)  # a normalised square beyond this is an outlier
OUTLIER_ROUNDS = 3  # placement estimate and outlier decisions alternate until stable (twice at most, seen)


def split_by_position(events: list) -> list[list]:
    """The plan's events grouped per position (each group starts with its move or anchor)."""
    groups: list = []
    for ev in events:
        if isinstance(ev, (Move, Anchor)) or not groups:
            groups.append([])
        groups[-1].append(ev)
    return groups


def run_filter(prep: Prepared, opts: Options, on_update=None, on_note=None, on_position=None):
    """The filter over a prepared log (see :class:`OnlineFilter`). Returns (engine, stats, passes).
    ``on_position(of, p)`` is called after each position p (0-based) with the filter."""
    of = OnlineFilter(prep.log, prep.seq, prep.noise, opts, on_update, on_note)
    for p, group in enumerate(split_by_position(prep.plan.events)):
        if not of.add(group):
            break
        if on_position is not None:
            on_position(of, p)
    out = of.finish()
    prep.noise = of.noise  # the placement repeatability may have been estimated
    prep.sigma_history = of.sigma_history
    return out


def with_instability(prep: Prepared, opts: Options, out: tuple, noise0: Noise) -> tuple:
    """The bias instability of the triads [noise] leaves open, estimated from the run's rests
    (:mod:`kfcal.instability`); where the log shows one, the calibration run again with those drift
    states (from the noise levels it started with, ``noise0``: its placement estimate is redone).
    ``out``: the run's (engine, stats, passes), returned as they are when nothing changes (bitwise).
    The finding goes to ``prep.noise.instability`` (the result's noise section)."""
    eng, stats, passes = out
    why = ""
    if opts.model == "traditional":  # the ideal cube's misfit follows the faces down, slow in time: a drift
        why = "the traditional model's misfit (its ideal cube) would be read as a drift"
    elif passes and passes[-1].get("kind") == "interrupted":
        why = "the run was interrupted"
    rests = None if why or stats is None else stats.outliers.rests
    found = instability.estimate(rests, prep.seq.noise, why_none=why or "no rests' residuals at the final linearisation")
    keys = instability.noise_keys(found)
    if keys:
        prep.seq = replace(prep.seq, noise={**prep.seq.noise, **keys})
        prep.noise = noise0
        out = run_filter(prep, opts)
    prep.noise.instability = found
    return out


def _time_of(log, events) -> float:
    """The log time reached after ``events``."""
    for ev in reversed(events):
        if isinstance(ev, (RestBlock, Move)):
            return time_of(ev, log.t)
    return float(log.t[0])
