"""The runner over a log: detection, matching, noise, the filter passes, the result."""
from __future__ import annotations

import threading
from dataclasses import dataclass, field, replace

import numpy as np

from models import params
from sequences.logs import ImuLog, read_log, repair_spikes
from sequences.seqfile import Sequence, load_sequence
from sequences.static import StaticConfig, detect_static, identify_positions, match_positions

from .errors import KfcalError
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
    if opts.auto_positions:
        if not intervals:
            raise KfcalError("no rest found in the log", path=log.path)
        seq = replace(seq, positions=identify_positions(log, seq, intervals), scheme="auto")
    match_positions(log, seq, intervals)
    # rest blocks of at least opts.block_s and opts.block_samples: the live view's cadence at
    # high rates, and a bounded number of updates a second of log at low rates
    plan = build_plan(log, intervals, max(opts.block_s, opts.block_samples * log.dt))
    gyro_psd, accel_psd = estimate_noise(log, intervals)
    source = "estimated from the rests"
    nz = seq.noise
    if "gyro_arw_deg_rth" in nz:
        gyro_psd = np.full(3, (nz["gyro_arw_deg_rth"] * np.pi / 180 / 60) ** 2)
        source = "given"
    if "accel_vrw_ug_rthz" in nz:
        accel_psd = np.full(3, (nz["accel_vrw_ug_rthz"] * params.UG) ** 2)
        source = "given"
    noise = Noise(gyro_psd, accel_psd, nz.get("placement_arcsec", 0.0), source)
    return Prepared(log, seq, intervals, plan, noise)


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


def _position_ends(events) -> list[int]:
    """Indices of the last event of each position (before the next move or anchor, and the last)."""
    ends = [i - 1 for i, ev in enumerate(events) if ev[0] in ("move", "anchor") and i > 0]
    return ends + [len(events) - 1]


STOP = threading.Event()  # set (by a signal handler) to end a run at the next event, keeping what it has


def run_filter(prep: Prepared, opts: Options, on_update=None, on_note=None):
    """The filter over the log, relinearised as needed.

    The engine runs linearised about theta_lin (see :mod:`kfcal.filter`).
    After each position, if the estimate has moved more than
    ``opts.relinearize_sigma`` of its sigma away from theta_lin, the data so
    far are run again about the new estimate (this happens a few times at
    the start, when the estimate moves by thousands of sigma).  At the end,
    full passes are repeated until no estimate moves by more than
    ``opts.converged_sigma``.  Returns (engine, stats, passes).

    If :data:`STOP` is set during the run, the run ends at the next event;
    the data processed so far are then relinearised as above and the last
    entry of ``passes`` says ``interrupted`` with the time reached.
    """
    theta0, sigma0, fixed = prior(opts.model)
    # An ideal cube cannot fit data from a real one: every block would fail the gate, so the
    # traditional model runs ungated (its innovation statistics then say how badly it fits).
    gating = opts.model != "traditional"
    events = prep.plan.events
    lin = theta0.copy()
    passes = []

    def drift(eng):
        return float(np.max(np.abs(params.from_si(eng.theta - lin)) / np.where(eng.sigma > 0, eng.sigma, 1.0)))

    def final_plan():
        return Plan(events=merge_rests(events, stats.rejected_blocks))

    eng = make_engine(opts.engine, theta0, sigma0, fixed, theta_lin=lin)
    done = 0
    restarts = 0
    interrupted = False
    for end in _position_ends(events):
        sub = Plan(events=events[done:end + 1])
        stats = run_plan(eng, sub, prep.log, prep.seq, prep.noise, on_update, stats=None if done == 0 else stats,
                         gating=gating, should_stop=STOP.is_set)
        if stats.stopped_at is not None:
            done += stats.stopped_at
            interrupted = True
            events = events[:done]
            break
        done = end + 1
        d = drift(eng)
        if d > opts.relinearize_sigma and restarts < opts.max_restarts:
            restarts += 1
            lin = eng.theta.copy()
            if on_note is not None:
                ev = events[end]
                on_note(ev[1].t_end if ev[0] == "static" else None,
                        f"relinearised: the estimate moved {d:.3g} sigma from the linearisation point; "
                        f"data so far run again about it")
            passes.append({"after_event": end, "kind": "relinearize", "moved_sigma": d})
            eng = make_engine(opts.engine, theta0, sigma0, fixed, theta_lin=lin)
            stats = run_plan(eng, Plan(events=merge_rests(events[:done], stats.rejected_blocks)), prep.log,
                             prep.seq, prep.noise, stats=_replay_stats(stats), gating=False)
    for _ in range(opts.max_passes):
        d = drift(eng)
        if d <= opts.converged_sigma:
            break
        lin = eng.theta.copy()
        passes.append({"after_event": len(events) - 1, "kind": "final", "moved_sigma": d})
        eng = make_engine(opts.engine, theta0, sigma0, fixed, theta_lin=lin)
        stats = run_plan(eng, final_plan(), prep.log, prep.seq, prep.noise, stats=_replay_stats(stats), gating=False)
    d = drift(eng)
    if d > opts.converged_sigma:
        # Gauss-Newton (what relinearising is) can fail on a model that does not fit its data
        # (large residuals, e.g. the traditional model on a real cube): take the damped batch
        # solution as the linearisation point; one pass about it stays there.
        from .batch import solve_batch

        lin, _, _ = solve_batch(prep, theta0, sigma0, fixed)
        passes.append({"kind": "batch_linearization_point", "moved_sigma": d})
        eng = make_engine(opts.engine, theta0, sigma0, fixed, theta_lin=lin)
        stats = run_plan(eng, final_plan(), prep.log, prep.seq, prep.noise, stats=_replay_stats(stats), gating=False)
        d = drift(eng)
    passes.append({"kind": "converged" if d <= opts.converged_sigma else "not_converged", "moved_sigma": d})
    if interrupted:
        passes.append({"kind": "interrupted", "events_done": done, "events_total": len(prep.plan.events),
                       "t_reached": _time_of(prep, events)})
    return eng, stats, passes


def _time_of(prep: Prepared, events) -> float:
    """The log time reached after ``events``."""
    for ev in reversed(events):
        if ev[0] == "static":
            return float(ev[1].t_end)
        if ev[0] == "move":
            return float(prep.log.t[ev[2] - 1])
    return float(prep.log.t[0])
